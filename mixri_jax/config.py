"""Configs in Python code (tests, the demo, sweeps): what `ml_collections.config_flags` does on a command line.

Entry points take `--config configs/NAME.py[:arg]` and `--config.a.b=value` through config_flags; a library
caller or a test gets the same locked ConfigDict from `load_config('configs/NAME.py[:arg]', {'a.b': value})`.
Trained params run only under the model config they were trained with (`check_trained_model`).
"""
import importlib.util
import json
import os
import sys

import ml_collections
from absl import logging

from mixri_jax import schema

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# Fields that were renamed, old dotted name (or section) -> new. The names say what the fields are for: the
# validation loss on held-out batches during training, the BOP evaluation during training, the settings of test
# time; S and N of the training samples beside the rest of their recipe (data.*), as test.num_refs and
# test.num_points are at test time; and how each stage selects its references.
RENAMED = {'eval_every': 'validate_every', 'eval_batches': 'validation_batches', 'evals': 'bop_evals',
           'eval': 'test', 'num_refs': 'data.num_refs', 'num_points': 'data.num_points',
           'data.references': 'data.reference_selection', 'test.references': 'test.reference_selection'}


def _rename_once(field: str) -> tuple[str, str] | None:
  """(old, new) of the rename that applies to the dotted `field` (the field itself or a section above it)."""
  for old, new in RENAMED.items():
    if field == old or field.startswith(old + '.'):
      return old, new + field[len(old):]
  return None


def current_name(field: str) -> str:
  """The dotted name `field` has now, through every rename since ('eval.references' -> 'test.reference_selection')."""
  while (step := _rename_once(field)) is not None:
    field = step[1]
  return field


def renamed(field: str) -> str | None:
  """The one-line hint for a dotted field under a name it no longer has ('eval.num_refs' -> 'config.eval is now
  config.test: use test.num_refs'); None for any other field."""
  step = _rename_once(field)
  if step is None:
    return None
  return f'config.{step[0]} is now config.{RENAMED[step[0]]}: use {current_name(field)}'


def renamed_in_argv(argv) -> str | None:
  """The hint for the first command-line argument that sets a renamed field (--config.FIELD=..., --config.FIELD
  VALUE, --sweep FIELD=... or --sweep=FIELD=...), as '--config.FIELD: <hint>'; None where there is none."""
  for i, arg in enumerate(argv):
    if arg.startswith('--config.'):
      field = arg[len('--config.'):].partition('=')[0]
      flag = f'--config.{field}'
    elif arg.startswith('--sweep=') or (arg == '--sweep' and i + 1 < len(argv)):
      spec = arg[len('--sweep='):] if arg.startswith('--sweep=') else argv[i + 1]
      field, flag = spec.partition('=')[0], f'--sweep {spec}'
    else:
      continue
    hint = renamed(field)
    if hint:
      return f'{flag}: {hint}'
  return None


def upgrade_flat(recorded: dict) -> dict:
  """{dotted name: value} as recorded (a prepared split's meta.json) with every renamed field under its name
  now; other keys as they are."""
  return {current_name(name): value for name, value in recorded.items()}


def upgrade_recorded(recorded: dict) -> dict:
  """A config as a run recorded it (its config.json, nested dicts) with every renamed field under its name now."""
  return _nested({current_name(name): value for name, value in flat_fields(recorded).items()})


def _nested(fields: dict) -> dict:
  """{dotted name: value} as nested dicts."""
  nested = {}
  for name, value in fields.items():
    *parents, leaf = name.split('.')
    node = nested
    for parent in parents:
      node = node.setdefault(parent, {})
    node[leaf] = value
  return nested


def load_config(path: str, overrides: dict | None = None) -> ml_collections.ConfigDict:
  """Returns the locked config of `path` ('configs/tiny.py' or 'configs/tiny.py:arg'), with overrides applied.

  Overrides are {'model.dim': 64, ...}; a key that does not exist raises (the config is locked), a renamed one
  (RENAMED) is a ValueError with the new name.
  """
  for key in overrides or {}:
    if renamed(key):
      raise ValueError(f'{key}: {renamed(key)}')
  path, _, arg = path.partition(':')
  if not os.path.exists(path):
    raise FileNotFoundError(f'{path}: no such config file')
  if _ROOT not in sys.path:  # configs import each other as `configs.paper`
    sys.path.insert(0, _ROOT)
  spec = importlib.util.spec_from_file_location(f'_config_{os.path.basename(path)[:-3]}', path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config(arg or None)
  config.lock()
  for key, value in (overrides or {}).items():
    node = config
    *parents, leaf = key.split('.')
    for name in parents:
      node = node[name]
    node[leaf] = value
  return config


ABSENT = '(absent)'  # the value `differences` gives a field one side does not have


def differences(recorded: dict, config: ml_collections.ConfigDict) -> dict:
  """{dotted field name: (value in `recorded`, value in `config`)} for every field where `recorded` (a config
  as its JSON decodes) and `config` differ, ABSENT standing for a field one of them lacks (a missing field
  and one set to None do not differ)."""
  there, here = flat_fields(recorded), flat_fields(json.loads(config.to_json_best_effort()))
  return {name: (there.get(name, ABSENT), here.get(name, ABSENT)) for name in sorted(set(there) | set(here))
          if there.get(name) != here.get(name)}


def check_trained_config(trained: dict, config: ml_collections.ConfigDict, source: str) -> None:
  """Compares the config params were trained with (`trained`, as JSON, recorded in `source`: a run's
  WORKDIR/config.json, or a params file's provenance JSON, which records its 'model' and 'image_size' the same
  way) with `config`, the one they are about to run under: check_trained_model on the model section, and a
  logged warning where `source` records another image_size (the network runs at any crop size, but does worse
  at one it did not learn)."""
  check_trained_model(trained.get('model', {}), config.model, source)
  if trained.get('image_size', config.image_size) != config.image_size:
    logging.warning('%s: the params were trained at image_size %d, config.image_size is %d here', source,
                    trained['image_size'], config.image_size)


def check_trained_model(trained: dict, model: ml_collections.ConfigDict, source: str) -> None:
  """Compares the model section the params were trained with (`trained`, as JSON, recorded in `source`) with
  `model`, the one they are about to run under. ValueError naming `source` and the fields where they differ
  in what the network computes; a logged warning for test-time choices that differ and for fields `source`
  does not record (written before the field existed: its default is assumed)."""
  found = {name: values for name, values in differences(trained, model).items()
           if name not in schema.MODEL_HOW_COMPUTED
           and values[1] is not ABSENT}  # a field since removed: nothing to run
  absent = [name for name, (there, _) in found.items() if there is ABSENT]
  differing = [name for name in found if name not in absent]
  describe = lambda names: ', '.join(f'model.{n}={found[n][0]!r} there, {found[n][1]!r} here' for n in names)
  refused = [name for name in differing if name not in schema.MODEL_TEST_TIME]
  if refused:
    raise ValueError(f'{source}: the params were trained with another config.model ({describe(refused)}); '
                     'evaluate them with the config they were trained with')
  if differing:
    logging.warning('%s: test-time model settings differ from training: %s', source, describe(differing))
  if absent:
    logging.warning('%s does not record model.%s (trained before the field existed): assumed %s', source,
                    ', model.'.join(absent), ', '.join(repr(found[n][1]) for n in absent))


def frozen_fields(config: ml_collections.ConfigDict, names) -> ml_collections.FrozenConfigDict:
  """The fields `names` of `config` (dotted; a section's name takes it whole) alone, frozen: hashable, so that
  what they make is cached by them, and a reader of any other field fails at once rather than reading a value
  the cache did not key."""
  return ml_collections.FrozenConfigDict(_nested({name: _value(config, name) for name in names}))


def _value(config, name: str):
  """The value (a section: the ConfigDict) of the dotted field `name` of `config`."""
  for key in name.split('.'):
    config = config[key]
  return config


def flat_fields(config) -> dict:
  """{dotted name: value} of every leaf of a ConfigDict (or dict)."""
  found = {}
  for key, value in config.items():
    if isinstance(value, (dict, ml_collections.ConfigDict)):
      found.update({f'{key}.{name}': leaf for name, leaf in flat_fields(value).items()})
    else:
      found[key] = value
  return found


def broken_rule(fields: dict) -> tuple[tuple, str] | None:
  """(the dotted names, what they must be) of the first rule the values `fields` ({dotted name: value}) break:
  a field's own (schema.RULES), then one between fields (schema.CROSS_RULES, where `fields` holds all it names);
  None where they break none."""
  for name, value in fields.items():
    what, ok = schema.RULES[name]
    if not ok(value):
      return (name,), what
  for names, what, ok in schema.CROSS_RULES:
    if all(name in fields for name in names) and not ok(fields):
      return names, what
  return None


def check_value(name: str, value) -> None:
  """ValueError, one line naming the field, its value and its rule, where `value` breaks the rule of the dotted
  field `name` (schema.RULES): for a library function that takes one field's value directly."""
  if broken_rule({name: value}):
    raise ValueError(f'config.{name}: {value!r} is not {schema.RULES[name][0]}')


def check_values(config) -> None:
  """Raises ValueError, one line naming the field, its value and its rule, for the first field of `config` that
  breaks its rule (schema.RULES), then for the first rule between fields it breaks (schema.CROSS_RULES); a field
  the schema does not have is a ValueError too, with the new name where it was renamed. Called before anything
  is built: by train_and_validate, the evaluators, the demo, aot and the refiner's trainer."""
  fields = flat_fields(config)
  for name in fields:
    if name not in schema.RULES:
      raise ValueError(f'config.{name}: ' + (renamed(name) or 'no such field (mixri_jax/schema.py lists them)'))
  broken = broken_rule(fields)
  if broken is None:
    return
  names, what = broken
  if len(names) == 1:
    raise ValueError(f'config.{names[0]}: {fields[names[0]]!r} is not {what}')
  raise ValueError(f'{", ".join(f"config.{name}={fields[name]!r}" for name in names)}: {what}')

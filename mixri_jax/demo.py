"""The main job on the embedded default data, end to end: `make demo` (python -m mixri_jax.demo).

Evaluates the parameters shipped for the config (pretrained/NAME.msgpack, mixri_jax/pretrained.py) on a BOP
test set of novel objects it generates: the network, the retrieval baseline and the oracle-correspondence upper
bound with the same evaluation code, and MixRI refined by the refiner shipped for the config
(pretrained/refiner-NAME.msgpack, or --config.test.refiner) where there is one; prints the AR table and writes
pictures; then writes one test image as an
example folder of MegaPose's layout (WORKDIR/example) and prints the `mixri_jax.predict` command for it. With --train or
--config.train_minutes, or where no parameters are shipped for the config, it first generates the synthetic
training set and trains the config for a bounded time, then evaluates the trained network instead.

  python -m mixri_jax.demo [--config configs/cpu.py] [--train] [--config.train_minutes=20] [--workdir DIR]

Each config has its own training directory, runs/demo-NAME, NAME the config file's name followed by a hash of
the overrides a resumed run may not change (schema.may_change_on_resume), so demos of different models never
share checkpoints; running the same command again continues its training. The training budget is
config.train_minutes, 20 minutes unless the command line sets it; 60 minutes is the whole cpu recipe
(docs/RESULTS.md), and 0 trains config.total_steps.
"""
import hashlib
import json
import os
import shutil

import ml_collections

from mixri_jax import checkpoint_format, predict, pretrained, schema
from mixri_jax.config import check_values
from mixri_jax.datasets.preparation import embedded
from mixri_jax.evaluate.network import load_params
from mixri_jax.evaluate import sweep, tables
from mixri_jax.train.loop import train_and_validate

DEFAULT_MINUTES = 20.0  # config.train_minutes of the demo where --config.train_minutes does not set it
METHODS = (  # (row label, CSV method name, eval overrides)
    ('MixRI', 'mixri', {'method': 'network', 'refiner': ''}),
    ('retrieval baseline', 'retrieval', {'method': 'retrieval', 'refiner': ''}),
    ('oracle correspondences', 'oracle', {'method': 'oracle', 'refiner': ''}),
)


def refiner_row(refiner: str, iterations: int) -> tuple:
  """The METHODS row of MixRI refined by the refiner params file `refiner` (evaluate/refining.py)."""
  return (f'MixRI + refiner ({iterations} it.)', 'mixrirefined', {'method': 'network', 'refiner': refiner})


def shipped_refiner(config: ml_collections.ConfigDict, name: str) -> str:
  """config.test.refiner, else the refiner shipped for the config (pretrained/refiner-NAME.msgpack) where one
  is, else ''."""
  path = os.path.join(pretrained.DIRECTORY, f'refiner-{name}.msgpack')
  return config.test.refiner or (path if os.path.exists(path) else '')


def demo_name(config_file: str, overrides: dict) -> str:
  """'cpu' for configs/cpu.py; 'cpu-HASH' where overrides change a field a resumed run may not change."""
  fixed = sorted((key, repr(value)) for key, value in overrides.items()
                 if not schema.may_change_on_resume(key))
  name = pretrained.config_name(config_file)
  if not fixed:
    return name
  return f'{name}-{hashlib.sha1(json.dumps(fixed).encode()).hexdigest()[:8]}'


def evaluate_methods(config: ml_collections.ConfigDict, params, dataset_dir: str, detections: str, out: str,
                     progress: bool = True, refiner: str = '') -> list:
  """[(row label, scores)] of METHODS on the BOP set with `params` (and MixRI refined by the refiner params
  file `refiner`, where given); CSVs in `out`, MixRI's pictures in out/vis-mixri. The evaluators share their
  checked inputs and compiled network (sweep.evaluate_settings)."""
  settings = []
  methods = METHODS + ((refiner_row(refiner, config.test.refiner_iterations),) if refiner else ())
  for label, name, overrides in methods:
    run_config = config.copy_and_resolve_references()
    run_config.unlock()
    run_config.test.update(overrides)
    if run_config.test.reference_selection != 'fps':  # MixRI+: its references come from the bank, the baseline's too
      label = {'mixri': 'MixRI+', 'retrieval': 'retrieval among the bank'}.get(name, label)
      if name == 'retrieval':
        run_config.test.retrieval_among = 'bank'
    settings.append(sweep.Setting(label, run_config, os.path.join(out, f'{name}_synth-test.csv'), params,
                                  vis_dir=os.path.join(out, f'vis-{name}') if name == 'mixri' else None))
  return [(done.setting.name, done.scores) for done in sweep.evaluate_settings(settings, dataset_dir, detections,
                                                                              progress=progress, keep_going=False)]


COLUMNS = (('AR', 'AR', 3), ('VSD', 'AR_VSD', 3), ('MSSD', 'AR_MSSD', 3), ('MSPD', 'AR_MSPD', 3),
           ('s/image', 'seconds_per_image', 2))


def format_table(rows: list, num_refs: int, source: str, out: str) -> str:
  return '\n'.join([f'\nNovel objects (embedded synthetic BOP test set, CNOS-format detections, S = {num_refs})',
                    f'params: {source}', tables.format_table(rows, COLUMNS, 'method'), f'\nCSVs and pictures: {out}'])


def _shown(path: str) -> str:
  """`path` relative to the working directory where it lies below it, else absolute."""
  relative = os.path.relpath(path)
  return os.path.abspath(path) if relative.startswith('..') else relative


def _shipped_source(path: str) -> str:
  info = checkpoint_format.info_path(path)
  if not os.path.exists(info):
    return _shown(path)
  with open(info) as f:
    record = json.load(f)
  return f'{_shown(path)} (step {record.get("step")}, commit {record.get("commit")})'


def run(config: ml_collections.ConfigDict, config_file: str, overrides: dict, train: bool = False,
        workdir: str | None = None, out: str | None = None, params_path: str | None = None,
        progress: bool = True) -> list:
  """The demo: evaluates the shipped params of the config, or trains first (`train`, train_minutes among the
  overrides, or no params file at `params_path`, by default pretrained/NAME.msgpack). Prints the table and
  returns evaluate_methods' rows. `config` is changed only in train_minutes (DEFAULT_MINUTES when unset)."""
  check_values(config)  # before the test set is made or anything is trained
  name = demo_name(config_file, overrides)
  workdir = workdir or os.path.join('runs', f'demo-{name}')
  out = out or os.path.join(workdir, 'results')
  params_path = params_path or os.path.join(pretrained.DIRECTORY, f'{name}.msgpack')
  train = train or 'train_minutes' in overrides
  if not train and not os.path.exists(params_path):
    print(f'no shipped parameters found at {_shown(params_path)}: training {config_file} in {workdir} '
          'instead', flush=True)
    train = True
  dataset_dir, detections = embedded.ensure_bop_test_set(config, progress)
  if train:
    if 'train_minutes' not in overrides:
      config.train_minutes = DEFAULT_MINUTES
    train_and_validate(config, workdir, embedded.training_data(config, progress))
    params, step = load_params(workdir, config)
    source = f'trained in {workdir} (step {step})'
  else:
    params, _ = load_params(params_path, config)
    source = _shipped_source(params_path)
  os.makedirs(out, exist_ok=True)
  rows = evaluate_methods(config, params, dataset_dir, detections, out, progress, shipped_refiner(config, name))
  print(format_table(rows, config.test.num_refs, source, out))
  example = write_example(dataset_dir, detections, os.path.join(workdir, 'example'))
  params_flag = f'--workdir {workdir}' if train else f'--params {_shown(params_path)}'
  print(f'\nAn example folder in MegaPose\'s layout (image, camera, boxes, meshes): {_shown(example)}\n'
        f'Its poses and pictures: python -m mixri_jax.predict {_shown(example)} --config {config_file} {params_flag}')
  return rows


def write_example(dataset_dir: str, detections: str, out: str) -> str:
  """The first image of the test set with the CNOS detections of its objects, as an example folder of
  MegaPose's layout for `python -m mixri_jax.predict` (rewritten each time, its outputs removed)."""
  if os.path.exists(out):
    shutil.rmtree(out)
  return predict.write_bop_example(dataset_dir, detections, 0, 0, out)


if __name__ == '__main__':
  from absl import app, flags
  from ml_collections import config_flags

  from mixri_jax import compilation, user_errors

  _CONFIG = config_flags.DEFINE_config_file('config', 'configs/cpu.py', 'Experiment config file.', lock_config=True)
  _TRAIN = flags.DEFINE_bool('train', False, 'Train (or continue training) instead of evaluating the shipped '
                             'params; --config.train_minutes implies it.')
  _WORKDIR = flags.DEFINE_string('workdir', None, 'Training directory (resumed when it exists); default '
                                 'runs/demo-NAME.')
  _OUT = flags.DEFINE_string('out', None, 'Folder for result CSVs and pictures; default WORKDIR/results.')
  _PRETRAINED = flags.DEFINE_string('pretrained', None, 'Shipped params file; default pretrained/NAME.msgpack.')

  def _main(argv):
    if len(argv) > 1:
      raise app.UsageError(f'unexpected arguments: {argv[1:]}')
    compilation.use_persistent_cache()
    flag = flags.FLAGS['config']
    run(_CONFIG.value, config_flags.get_config_filename(flag), config_flags.get_override_values(flag),
        train=_TRAIN.value, workdir=_WORKDIR.value, out=_OUT.value, params_path=_PRETRAINED.value)

  user_errors.run(_main, 'mixri_jax.demo')

"""Configs load, are locked, and take overrides; every command line takes them the same way."""
import ast
import glob
import os

import pytest

from mixri_jax import schema
from mixri_jax.config import check_values, flat_fields, load_config
from mixri_jax.schema import CROSS_RULES, RULES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


ARGUMENTS = {'configs/cpu_mix.py': 'a/folder/of/meshes'}  # configs that need their ':ARG'


@pytest.mark.parametrize('path', sorted(p for p in glob.glob('configs/*.py') if not p.endswith('__init__.py')))
def test_every_config_loads_locked(path):
  config = load_config(f'{path}:{ARGUMENTS[path]}' if path in ARGUMENTS else path)
  with pytest.raises((AttributeError, KeyError)):  # a misspelt field must fail, not be added silently
    config.modell = 1


def test_a_config_that_needs_a_folder_says_so():
  with pytest.raises(ValueError, match='configs/cpu_mix.py:FOLDER'):
    load_config('configs/cpu_mix.py')
  with pytest.raises(ValueError, match='configs/cpu_mix.py:FOLDER'):
    load_config('configs/mixri_plus.py:cpu_mix')


def test_mixri_plus_takes_each_scale_and_the_mixed_recipe_with_its_folder():
  plus, mix = load_config('configs/mixri_plus.py:cpu_mix:a/folder'), load_config('configs/cpu_mix.py:a/folder')
  assert (plus.data.num_refs, plus.test.num_refs, plus.data.reference_selection,
          plus.test.reference_selection) == (4, 4, 'nearest', 'retrieval')
  assert plus.data.scan_dir == 'a/folder'
  assert plus.data.to_dict() == {**mix.data.to_dict(), 'num_refs': 4, 'reference_selection': 'nearest'}
  assert load_config('configs/mixri_plus.py:cpu').image_size == load_config('configs/cpu.py').image_size
  with pytest.raises(ValueError, match='unknown scale'):
    load_config('configs/mixri_plus.py:huge')


def test_override_and_misspelt_override():
  config = load_config('configs/tiny.py', {'model.dim': 16, 'test.tau_occ': 1.0})
  assert config.model.dim == 16 and config.test.tau_occ == 1.0
  with pytest.raises(KeyError):
    load_config('configs/tiny.py', {'model.dimm': 16})


def test_paper_values():
  """The paper's training recipe (supplementary, training details; docs/PROTOCOL.md, "Training")."""
  c = load_config('configs/paper.py')
  assert (c.image_size, c.data.num_refs, c.data.num_points, c.model.dim) == (224, 12, 240, 256)
  assert (c.model.mixer_iters, c.model.sap_iters, c.model.saf_iters, c.model.marq_iters) == (4, 2, 2, 2)
  assert (c.optim.learning_rate, c.optim.b1, c.optim.b2, c.optim.weight_decay) == (1e-4, 0.9, 0.999, 5e-4)
  assert (c.optim.warmup_steps, c.total_steps, c.batch_size) == (200, 600_000, 32)
  assert (c.loss.loc_weight, c.loss.huber_delta, c.test.tau_occ, c.data.occlusion_tau) == (100.0, 0.0357, 0.8, 0.004)


def test_missing_config_file_names_it():
  with pytest.raises(FileNotFoundError, match='configs/nope.py'):
    load_config('configs/nope.py')


def _entry_points():
  """Every Python file of the repository (outside tests/) that runs as a program."""
  paths = glob.glob(os.path.join(ROOT, '*.py')) + glob.glob(os.path.join(ROOT, '*', '*.py')) + \
      glob.glob(os.path.join(ROOT, 'mixri_jax', '**', '*.py'), recursive=True)
  return sorted(os.path.relpath(p, ROOT) for p in paths
                if not p.startswith(os.path.join(ROOT, 'tests')) and "__name__ == '__main__'" in open(p).read())


# A flag that names a config field the command line could set with --config.FIELD=v instead, and why it stays.
KEPT_DUPLICATES = {}


def test_every_command_line_uses_absl_flags_and_takes_its_config_through_config_flags():
  """One CLI style: absl flags everywhere, `--config FILE[:arg]` and `--config.a.b=v` from config_flags, and in
  a command that takes a config no flag of its own for a top-level or eval field (as eval.py's former
  --num_refs was). A list flag is a sweep over a field (bench_eval.py's S values), not a duplicate."""
  entry_points = _entry_points()
  assert {'train.py', 'eval.py', 'data/prepare.py', 'mixri_jax/summary.py', 'mixri_jax/bop/score.py',
          'bench/bench_model.py', 'bench/bench_layers.py'} <= set(entry_points)
  paper = load_config('configs/paper.py')
  fields = set(paper.keys()) | set(paper.test.keys())
  for path in entry_points:
    tree = ast.parse(open(os.path.join(ROOT, path)).read(), path)
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert 'argparse' not in imported, f'{path}: parses its command line with argparse, not absl flags'
    defines = {node.args[0].value: node.func.attr for node in ast.walk(tree)
               if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
               and node.func.attr.startswith('DEFINE') and node.args and isinstance(node.args[0], ast.Constant)}
    if 'config' not in defines:
      continue
    assert defines['config'] == 'DEFINE_config_file', f'{path}: --config is not a config_flags config file'
    for name, kind in defines.items():
      if name in fields and kind != 'DEFINE_list' and (path, name) not in KEPT_DUPLICATES:
        raise AssertionError(f'{path}: --{name} duplicates --config.{name} (or --config.test.{name})')


def test_cpu_mix_leaves_the_realism_switches_off_and_photoreal_turns_them_on():
  from configs.cpu_mix import PHOTOREAL
  plain = load_config('configs/cpu_mix.py:a/folder')
  photoreal = load_config('configs/cpu_mix.py:a/folder', {f'data.{k}': v for k, v in PHOTOREAL.items()})
  for key, value in PHOTOREAL.items():
    assert not plain.data[key] and photoreal.data[key] == value, key


# ------------------------------------------------------------------------------------------------ values

@pytest.mark.parametrize('path', sorted(p for p in glob.glob('configs/*.py') if not p.endswith('__init__.py')))
def test_every_field_of_every_config_has_a_rule_and_keeps_it(path):
  config = load_config(f'{path}:{ARGUMENTS[path]}' if path in ARGUMENTS else path)
  check_values(config)  # raises for a field without a rule, too
  assert set(flat_fields(config)) <= set(RULES)


def test_every_rule_names_a_field_of_the_paper_config():
  """A renamed or removed field takes its rule with it (RULES and CROSS_RULES are keyed by dotted name)."""
  fields = set(flat_fields(load_config('configs/paper.py')))
  assert set(RULES) == fields
  assert {name for names, _, _ in CROSS_RULES for name in names} <= fields


def test_every_field_has_a_doc_a_default_that_keeps_its_rule_and_a_section():
  for name, field in schema.FIELDS.items():
    assert field.doc and field.rule[1](field.default), name
    assert name.rpartition('.')[0] in schema.SECTIONS, name


def test_the_roles_are_read_off_the_table():
  """What the resume rule, the prepared data's recipe and the trained-model check use (examples of each)."""
  assert schema.may_change_on_resume('test.num_refs') and schema.may_change_on_resume('model.kernels')
  assert not schema.may_change_on_resume('model.dim') and not schema.may_change_on_resume('data.num_refs')
  assert schema.may_change_on_resume('test.a_field_since_removed')  # its section's role
  assert not schema.may_change_on_resume('model.a_field_since_removed')
  assert {'seed', 'image_size', 'data.num_refs', 'data.num_points', 'data.reference_selection'} <= set(
      schema.RECIPE_FIELDS)
  assert 'dtype' in schema.MODEL_HOW_COMPUTED and 'mixer_iters' in schema.MODEL_TEST_TIME
  assert 'dim' not in schema.MODEL_HOW_COMPUTED + schema.MODEL_TEST_TIME


def test_the_config_page_is_the_table():
  with open(os.path.join(ROOT, 'docs', 'CONFIG.md')) as f:
    assert f.read() == schema.markdown(), 'regenerate it: python -m mixri_jax.schema > docs/CONFIG.md'


def test_the_choices_are_those_the_code_accepts():
  from mixri_jax import pose
  from mixri_jax.datasets.input import augment
  from mixri_jax.evaluate import grouping, methods
  from mixri_jax.model import kernels
  choices = {name: RULES[name][0] for name in RULES}
  for name, accepted in (('model.kernels', kernels.KERNELS), ('model.attention', kernels.ATTENTION),
                         ('model.iterations', kernels.ITERATIONS), ('data.augment_ranges', augment.CHAINS),
                         ('test.method', tuple(grouping.METHODS)), ('test.pnp_refine', pose.REFINEMENTS),
                         ('test.pose_fallback', methods.FALLBACKS)):
    assert choices[name] == f'one of {tuple(accepted)}', name


@pytest.mark.parametrize('field, value, message', [
    ('keep_checkpoints', 0, 'config.keep_checkpoints: 0 is not an integer >= 1'),
    ('batch_size', -4, 'config.batch_size: -4 is not an integer >= 1'),
    ('checkpoint_every', 0, 'config.checkpoint_every: 0 is not an integer >= 1'),
    ('validate_every', 0, 'config.validate_every: 0 is not an integer >= 1'),
    ('log_every', -1, 'config.log_every: -1 is not an integer >= 1'),
    ('optim.learning_rate', -1e-3, r'config.optim.learning_rate: -0.001 is not a number in \(0, inf\)'),
    ('optim.learning_rate', float('nan'), 'config.optim.learning_rate: nan is not a number'),
    ('test.batch_sizes', (4, 0), r'config.test.batch_sizes: \(4, 0\) is not a non-empty sequence'),
    ('model.rotations', 6, 'config.model.rotations: 6 is not one of'),
    ('model.kernels', 'gpu', "config.model.kernels: 'gpu' is not one of"),
    ('data.augment_p', 1.5, r'config.data.augment_p: 1.5 is not a number in \[0, 1\]'),
    ('image_size', 60, r"config.image_size=60, config.model.stage_strides=\(2, 2, 1\): image_size must be a "
                       'multiple'),
    ('data.synthetic_objects_per_image', (4, 2), 'fewest <= most'),
])
def test_a_bad_value_is_one_line_naming_the_field(field, value, message):
  config = load_config('configs/tiny.py')
  config.unlock()
  node, *_ = [config]
  *parents, leaf = field.split('.')
  for name in parents:
    node = node[name]
  node[leaf] = value
  with pytest.raises(ValueError, match=message):
    check_values(config)

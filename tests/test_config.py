"""Configs load, are locked, and take overrides."""
import glob

import pytest

from mixri_jax.config import load_config


@pytest.mark.parametrize('path', sorted(glob.glob('configs/*.py')))
def test_every_config_loads_locked(path):
  if path.endswith('__init__.py'):
    pytest.skip('package marker')
  config = load_config(path)
  with pytest.raises((AttributeError, KeyError)):  # a misspelt field must fail, not be added silently
    config.modell = 1


def test_override_and_misspelt_override():
  config = load_config('configs/tiny.py', {'model.dim': 16, 'eval.tau_occ': 1.0})
  assert config.model.dim == 16 and config.eval.tau_occ == 1.0
  with pytest.raises(KeyError):
    load_config('configs/tiny.py', {'model.dimm': 16})


def test_paper_values():
  """SPEC section 8: the paper's training recipe."""
  c = load_config('configs/paper.py')
  assert (c.image_size, c.num_refs, c.num_points, c.model.dim) == (224, 12, 240, 256)
  assert (c.model.mixer_iters, c.model.sap_iters, c.model.saf_iters, c.model.marq_iters) == (4, 2, 2, 2)
  assert (c.optim.learning_rate, c.optim.b1, c.optim.b2, c.optim.weight_decay) == (1e-4, 0.9, 0.999, 5e-4)
  assert (c.optim.warmup_steps, c.total_steps, c.batch_size) == (200, 600_000, 32)
  assert (c.loss.loc_weight, c.loss.huber_delta, c.eval.tau_occ, c.data.occlusion_tau) == (100.0, 0.0357, 0.8, 0.004)


def test_missing_config_file_names_it():
  with pytest.raises(FileNotFoundError, match='configs/nope.py'):
    load_config('configs/nope.py')


def test_parse_overrides_reads_literals_and_strings():
  from mixri_jax.config import parse_overrides
  assert parse_overrides(['model.dim=64', 'eval.method=oracle', 'model.stage_fields=(2, 4)']) == {
      'model.dim': 64, 'eval.method': 'oracle', 'model.stage_fields': (2, 4)}

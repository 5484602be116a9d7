"""The NaN/Inf guard of the training loop: a non-finite loss stops the run, names the step, and leaves the
last good checkpoint as the newest one. A stand-in model and loader keep this to a few seconds of compiling;
the loop, the step, the optimiser and the checkpoints are the real ones."""
import itertools
import os
from typing import Any

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from mixri_jax.config import load_config
from mixri_jax.train import loop, step
from mixri_jax.run_store import RunStore
from random_batch import random_batch

POISONED_FROM = 3  # index of the first global batch whose ground truth is infinite: step 4 fails


class _PointModel(nn.Module):
  """Model contract in miniature: per-point uv and occlusion logits from the reference coordinates alone."""
  config: Any

  @nn.compact
  def __call__(self, query, refs, ref_uv, ref_occ):
    mean_uv = ref_uv.mean(axis=1)
    side = query.shape[1] // 8
    return {'uv': mean_uv + nn.Dense(2)(mean_uv / query.shape[1]), 'occ_logit': nn.Dense(1)(mean_uv)[..., 0],
            'heatmap': jnp.zeros(mean_uv.shape[:2] + (side, side))}


class _PoisonedLoader:
  """Loader contract over random batches; from POISONED_FROM on, the training batches' query_uv is +inf."""

  def __init__(self, config, split='train', process_index=0, process_count=1, dataset_dir=None):
    self.config, self.split = config, split

  def batch(self, step):
    batch = random_batch(self.config, self.config.batch_size, seed=step)
    if self.split == 'train' and step >= POISONED_FROM:
      batch['query_uv'][:] = np.inf
    return batch

  def iterate(self, start_step=0, state=None):
    return _Batches(self, start_step)


class _Batches:
  """The loader iterator's contract: batches in order; state_at(step) of a stand-in has nothing to save."""

  def __init__(self, loader, start):
    self._steps, self._loader = itertools.count(start), loader

  def __next__(self):
    return self._loader.batch(next(self._steps))

  def state_at(self, step):
    return None

  def close(self):
    pass


def test_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
  monkeypatch.setattr(step, 'MixRI', _PointModel)  # the model of step.recipe, which the loop builds on
  monkeypatch.setattr(loop, 'Loader', _PoisonedLoader)
  config = load_config(os.path.join(os.path.dirname(__file__), '..', 'configs', 'tiny.py'),
                       {'data.dataset_dir': str(tmp_path / 'unused'), 'total_steps': 8, 'checkpoint_every': 2,
                        'validate_every': 100, 'log_every': 1})
  workdir = str(tmp_path / 'run')
  with pytest.raises(loop.NonFiniteError, match=r'step 4: loss inf.*last good checkpoint is step 2'):
    loop.train_and_validate(config, workdir, config.data.dataset_dir)
  assert sorted(os.listdir(os.path.join(workdir, 'checkpoints'))) == ['2']
  assert [r['step'] for r in RunStore(workdir).read_metrics()] == [1, 2, 3]
  assert not os.path.exists(os.path.join(workdir, 'lock'))  # the stopped run released its workdir

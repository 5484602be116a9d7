"""The train step the loop runs learns: it fits one fixed batch of the tiny sizes in-process."""
import os

import jax
import pytest

from mixri_jax.config import load_config
from mixri_jax.datasets.input.loader import DEVICE_KEYS
from mixri_jax.train import distributed
from mixri_jax.train.step import recipe
from random_batch import random_batch

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures('fast_compiles')]  # 60 train steps
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_train_step_fits_one_batch():
  """The train step the loop runs (the project's loss, AdamW and schedule, jitted over the data mesh), 60
  times on one fixed batch of the tiny sizes: L_loc falls at least 4-fold. Over init seeds 0-3 it fell 13- to
  18-fold (AMD EPYC, 2 cores, XLA's optimisations off as here), so the bound is 3.3 times below the worst seed:
  a change of CPU, which changes the rounding and so, in effect, the trajectory as a seed does, cannot cross it;
  a step that did not learn (gradients dropped, a wrong sign, a frozen module) cannot pass it. D = 64 rather
  than the tiny config's 32: at 32 a few points keep a wrong heatmap mode for more than 100 steps."""
  config = load_config(os.path.join(ROOT, 'configs', 'tiny.py'), {'model.dim': 64, 'model.num_heads': 4,
                                                                  'optim.schedule': 'constant'})
  parts, mesh = recipe(config), distributed.data_mesh()
  step = parts.jit_step(mesh)
  batch = {key: value for key, value in random_batch(config, config.batch_size, occluded_fraction=0.1).items()
           if key in DEVICE_KEYS}
  state = parts.jit_init(mesh)(jax.random.PRNGKey(config.seed))
  history = []
  for _ in range(60):
    state, metrics = step(state, batch)
    history.append(float(metrics['loss_loc']))
  assert history[-1] <= history[0] / 4, history[::10]

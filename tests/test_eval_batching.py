"""Batches across images, several devices, PnP on a thread pool: the same poses as one image at a time on one
device, and nothing compiles after the warm-up."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval_bop_dataset import small_bop_dataset
from mixri_jax.bop import csv_io
from mixri_jax.config import load_config
from mixri_jax.evaluate import batching
from mixri_jax.evaluate.network import init_params
from mixri_jax.evaluate.run import BopEvaluator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.usefixtures('fast_compiles')  # compile-bound (tests/conftest.py)


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  return small_bop_dataset(tmp_path_factory)


def _config(**overrides):
  return load_config('configs/tiny.py', {'test.batch_sizes': (8,), **overrides})


def _poses(path):
  results = csv_io.read_results(path)
  order = np.lexsort((results.score, results.obj_id, results.im_id, results.scene_id))
  return {field: getattr(results, field)[order] for field in ('scene_id', 'im_id', 'obj_id', 'score', 'T_m2c')}


def _assert_same_poses(first, second):
  a, b = _poses(first), _poses(second)
  assert len(a['score']) > 0
  for field in ('scene_id', 'im_id', 'obj_id'):
    np.testing.assert_array_equal(a[field], b[field], err_msg=field)
  np.testing.assert_allclose(a['score'], b['score'], atol=1e-6)
  np.testing.assert_allclose(a['T_m2c'], b['T_m2c'], atol=1e-4)


def _count_compiles():
  """A list that grows by one with every XLA compilation from now on."""
  compiles = []

  def listen(event, duration, **kwargs):
    if event == '/jax/core/compile/backend_compile_duration':
      compiles.append(duration)
  jax.monitoring.register_event_duration_secs_listener(listen)
  return compiles


@pytest.mark.parametrize('method', ['network', 'oracle'])
def test_batches_across_images_and_pnp_threads_give_the_poses_of_one_image_at_a_time(dataset, tmp_path, method):
  detections = os.path.join(dataset, 'detections_cnos.json')
  extra = {'test.oracle_noise_px': 2.0} if method == 'oracle' else {}
  params = init_params(_config())
  other = jax.tree.map(lambda x: np.asarray(x) * 0.5, params)  # other weights of the same shapes
  shared, outputs, compiles = {}, {}, None
  for name, overrides in (('image', {'test.batch_across_images': False, 'test.pnp_threads': 1}),
                          ('across', {'test.batch_across_images': True, 'test.pnp_threads': 3})):
    config = _config(**{'test.method': method, **extra, **overrides})
    outputs[name] = str(tmp_path / name / f'{method}_synth-test.csv')
    evaluator = BopEvaluator(config, dataset, detections, progress=False, shared=shared)
    _, scores = evaluator.run(params, outputs[name])
    assert scores['num_images'] == 6
    compiles = _count_compiles() if compiles is None else compiles
  _assert_same_poses(outputs['image'], outputs['across'])
  # After the first evaluation's warm-up nothing compiles: not other groupings, not other weights.
  evaluator.run(other, str(tmp_path / 'other' / f'{method}_synth-test.csv'))
  assert compiles == []


def test_a_padded_jit_splits_its_batches_over_the_devices_it_is_given():
  # One host device here; several are tested in a subprocess below.
  apply = batching.PaddedJit(lambda p, x: x * p, jnp.float32(3.0), (3, 5), jax.local_devices()[:1])
  assert apply.batch_sizes == (3, 5)
  np.testing.assert_allclose(apply(np.arange(7, dtype=np.float32)), 3.0 * np.arange(7))
  with pytest.raises(ValueError, match='local devices'):
    batching.eval_devices(len(jax.local_devices()) + 1)


_TWO_DEVICES = '''
import os, sys
import numpy as np
sys.path.insert(0, 'tests')
import jax, jax.numpy as jnp
jax.config.update('jax_disable_most_optimizations', True)
from mixri_jax.config import load_config
from mixri_jax.evaluate import batching
from mixri_jax.evaluate.network import init_params
from mixri_jax.evaluate.run import BopEvaluator
assert jax.local_device_count() == 2
apply = batching.PaddedJit(lambda p, x: x * p, jnp.float32(3.0), (1, 3), jax.local_devices())
assert apply.batch_sizes == (2, 4), apply.batch_sizes
out = apply.submit(np.arange(5, dtype=np.float32))
np.testing.assert_allclose(out(), 3.0 * np.arange(5))
dataset, out_dir = sys.argv[1], sys.argv[2]
for devices in (1, 0):
  config = load_config('configs/tiny.py', {'test.batch_sizes': (8,), 'test.devices': devices})
  params = init_params(config)
  evaluator = BopEvaluator(config, dataset, os.path.join(dataset, 'detections_cnos.json'), progress=False)
  network = evaluator.network(params)
  assert len(network.predict._split.device_set) == (1 if devices == 1 else 2)
  evaluator.run(params, os.path.join(out_dir, f'd{devices}', 'mixri_synth-test.csv'))
'''


@pytest.mark.slow  # evaluates on two host devices in a subprocess
def test_two_devices_give_the_poses_of_one(dataset, tmp_path):
  env = {**os.environ, 'XLA_FLAGS': '--xla_force_host_platform_device_count=2', 'JAX_PLATFORMS': 'cpu'}
  result = subprocess.run([sys.executable, '-c', _TWO_DEVICES, dataset, str(tmp_path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
  assert result.returncode == 0, result.stderr[-3000:]
  _assert_same_poses(str(tmp_path / 'd1' / 'mixri_synth-test.csv'), str(tmp_path / 'd0' / 'mixri_synth-test.csv'))

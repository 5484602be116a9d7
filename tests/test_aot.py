"""Ahead-of-time compilation of the real train step for a TPU slice, on this machine without a TPU
(mixri_jax/aot.py). libtpu comes with the `aot` extra, which `make test` installs."""
import json
import math
import os
import subprocess
import sys

import jax
import pytest

pytest.importorskip('libtpu', reason='libtpu is not installed: pip install -e ".[aot]" (make test installs it)')

from mixri_jax import aot, batch  # noqa: E402
from mixri_jax.config import load_config  # noqa: E402
from mixri_jax.model import MixRI  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The tiny config made smaller still: the TPU compiler's time grows with the program's shapes.
SMALL = ['--config.image_size=32', '--config.data.num_refs=2', '--config.data.num_points=8', '--config.model.dim=16']


def _aot(*args):
  return subprocess.run([sys.executable, '-m', 'mixri_jax.aot', '--config', 'configs/tiny.py', *args],
                        cwd=ROOT, capture_output=True, text=True, timeout=600)


@pytest.mark.slow  # compiles the train step for a TPU slice
def test_the_sharded_train_step_compiles_for_a_tpu_slice_and_reports_its_memory_and_collectives():
  result = _aot('--topology', 'v5e:2x2', '--global_batch', '8', *SMALL)
  assert result.returncode == 0, result.stderr[-2000:]
  report = json.loads(result.stdout.strip().splitlines()[-1])
  assert report['topology'] == 'v5e:2x2' and report['chips'] == 4 and report['chip'] == 'v5e'
  assert report['global_batch'] == 8 and report['per_chip_batch'] == 2
  assert report['kernels'] == 'xla'                      # 'auto' resolved for the TPU, not for this CPU host
  assert 0 < report['peak_bytes_per_chip'] < report['hbm_bytes_per_chip'] == 16 * 2 ** 30 and report['fits']
  assert report['flops_per_step'] > 0 and report['compile_s'] > 0
  # Data parallelism: the gradients are all-reduced, at least one float32 copy of the parameters per step.
  params = 4 * aot_param_count()
  kinds = {c['kind'] for c in report['collectives']}
  assert 'all-reduce' in kinds and report['collective_bytes_per_step'] >= params


def aot_param_count():
  config = load_config('configs/tiny.py', {'image_size': 32, 'data.num_refs': 2, 'data.num_points': 8, 'model.dim': 16})
  params = jax.eval_shape(MixRI(config.model).init, jax.random.key(0), *batch.model_input_shapes(config))
  return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(params))


@pytest.mark.parametrize('args, names', [
    (['--topology', 'v5e:3x3'], '--topology'),
    (['--topology', 'v9z:2x2'], '--topology'),
    (['--topology', 'v5e:2x2', '--global_batch', '6'], '--global_batch'),
    (['--topology', 'v5e:2x2', '--config.model.kernels=tpu'], 'model.kernels'),
])
@pytest.mark.slow  # the aot command in a subprocess
def test_bad_requests_are_one_line_errors_naming_the_flag_before_any_compile(args, names):
  result = _aot(*args)
  assert result.returncode == 1
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('python -m mixri_jax.aot: ') and names in last, result.stderr[-2000:]
  assert 'Traceback' not in result.stderr


def test_collectives_are_read_off_the_compiled_hlo_with_their_bytes():
  hlo = '\n'.join([
      '  %all-reduce.1 = f32[1024,256]{1,0} all-reduce(f32[1024,256]{1,0} %p), replica_groups={}',
      '  %ag = (bf16[8,128]{1,0}, f32[4]{0}) all-gather-start(bf16[2,128]{1,0} %x, f32[1]{0} %y)',
      '  %done = bf16[8,128]{1,0} all-gather-done(%ag)',
      '  %add = f32[4]{0} add(f32[4]{0} %a, f32[4]{0} %b)',
  ])
  assert aot.collectives(hlo) == [{'kind': 'all-reduce', 'bytes': 1024 * 256 * 4},
                                  {'kind': 'all-gather', 'bytes': 8 * 128 * 2 + 4 * 4}]


def test_the_data_mesh_of_a_multi_host_slice_keeps_each_hosts_devices_together():
  """A 64-chip v5p slice spans 16 hosts: each process's slice of the batch must land on its own chips."""
  from mixri_jax.train import distributed
  mesh = distributed.data_mesh(aot.topology_devices('v5p:4x4x4'))
  owners = [device.process_index for device in mesh.devices.flat]
  assert len(owners) == 64 and len(set(owners)) == 16 and owners == sorted(owners)


@pytest.mark.slow  # compiles one iteration of the refiner's training for a TPU slice
def test_the_refiners_training_iteration_compiles_for_a_tpu_slice_with_its_gradients_all_reduced():
  result = _aot('--topology', 'v5e:2x2', '--global_batch', '8', '--part', 'refiner')
  assert result.returncode == 0, result.stderr[-2000:]
  report = json.loads(result.stdout.strip().splitlines()[-1])
  assert report['part'] == 'refiner' and report['chips'] == 4 and report['per_chip_batch'] == 2 and report['fits']
  assert report['flops_per_step'] > 0
  from mixri_jax.config import load_config
  from mixri_jax.refine.network import init_variables
  params = sum(x.size for x in jax.tree.leaves(jax.eval_shape(
      lambda: init_variables(load_config(os.path.join(ROOT, 'configs/tiny.py')).refiner))['params']))
  reduced = sum(c['bytes'] for c in report['collectives'] if c['kind'] == 'all-reduce')
  assert reduced >= 4 * params

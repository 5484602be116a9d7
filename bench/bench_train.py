"""Train-step throughput: samples/s and achieved FLOP/s of the jitted step, next to a matmul peak of this run.

  python bench/bench_train.py --config configs/cpu.py [--config.batch_size=2] [--steps 5] [--config.model.dim=128 ...]
  XLA_FLAGS=--xla_force_host_platform_device_count=4 python bench/bench_train.py --config configs/cpu.py

The step is the trainer's own (`jit_train_step` over the data mesh, state donated) on a fixed random batch in
the Batch contract's shapes (tests/random_batch.py), so data loading is not timed. FLOPs are counted on the
step's jaxpr (train.step.Recipe.flops, mixri_jax/flops.py: every backend, a scanned mixer's body once per
iteration), the peak memory per device from its memory analysis (arguments + outputs -
donated + temporaries). The last line printed is one JSON object.
"""
import json
import os
import statistics
import sys
import time

from absl import app, flags
from ml_collections import config_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, 'tests')]

import jax  # noqa: E402  (after the path set-up, so the repository's package is found without installing)

from mixri_jax.model import kernels  # noqa: E402
from mixri_jax.train import distributed  # noqa: E402
from mixri_jax.train.step import recipe  # noqa: E402
from random_batch import random_batch  # noqa: E402  (the model tests' batches: valid, and learnable)

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file.', lock_config=True)
_STEPS = flags.DEFINE_integer('steps', 5, 'Timed steps, after one untimed warm-up step.')
_PEAK_SIZE = flags.DEFINE_integer('peak_size', 2048, 'Side of the square matmul that measures the peak.')
_PEAK_DTYPE = flags.DEFINE_string('peak_dtype', 'float32', 'dtype of the peak matmul.')
flags.mark_flags_as_required(['config'])


def matmul_peak_gflops(size: int, dtype: str, repeats: int = 10) -> float:
  """Best GFLOP/s of a jitted [size, size] @ [size, size] matmul (2 size^3 FLOPs) over `repeats` runs."""
  a = jax.random.normal(jax.random.PRNGKey(0), (size, size)).astype(dtype)
  matmul = jax.jit(lambda x: x @ x)
  matmul(a).block_until_ready()
  best = float('inf')
  for _ in range(repeats):
    start = time.perf_counter()
    matmul(a).block_until_ready()
    best = min(best, time.perf_counter() - start)
  return 2 * size ** 3 / best / 1e9


def main(argv):
  del argv
  config = _CONFIG.value
  batch_size = config.batch_size
  mesh = distributed.data_mesh()
  distributed.check_batch_size(batch_size, mesh)
  peak = matmul_peak_gflops(_PEAK_SIZE.value, _PEAK_DTYPE.value)

  parts = recipe(config)
  state = jax.jit(parts.init, out_shardings=distributed.replicated(mesh))(jax.random.PRNGKey(config.seed))
  batch = distributed.global_batch(random_batch(config, batch_size), mesh)

  start = time.perf_counter()
  compiled = parts.jit_step(mesh).lower(state, batch).compile()
  compile_s = time.perf_counter() - start
  # FLOPs of the whole step: its matmuls and convolutions, counted on the jaxpr (mixri_jax/flops.py).
  flops = parts.flops(state, batch)
  memory = compiled.memory_analysis()   # None where the backend's plugin has no memory analysis
  # Peak of one device's buffers: inputs and outputs (the donated state counted once) plus XLA's temporaries.
  peak_bytes = None if memory is None else (memory.argument_size_in_bytes + memory.output_size_in_bytes
                                            - memory.alias_size_in_bytes + memory.temp_size_in_bytes)

  state, metrics = compiled(state, batch)
  jax.block_until_ready(metrics)
  device_stats = mesh.devices.flat[0].memory_stats() or {}   # GPU/TPU: what the allocator really held
  times, cpu_times = [], []
  for _ in range(_STEPS.value):
    start, cpu_start = time.perf_counter(), time.process_time()
    state, metrics = compiled(state, batch)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - start)
    cpu_times.append(time.process_time() - cpu_start)
  step_s = statistics.median(times)
  result = {
      'config': config_flags.get_config_filename(flags.FLAGS['config']),
      'device': jax.devices()[0].device_kind, 'num_devices': mesh.devices.size, 'batch_size': batch_size,
      'kernels': kernels.resolve(config.model.kernels),
      'compile_s': round(compile_s, 2), 'peak_gib_per_device': None if peak_bytes is None else round(peak_bytes / 2 ** 30, 3),
      'allocator_peak_gib': (round(device_stats['peak_bytes_in_use'] / 2 ** 30, 3)
                             if 'peak_bytes_in_use' in device_stats else None),
      'step_s': round(step_s, 4), 'step_s_all': [round(t, 4) for t in times],
      # CPU seconds of this process (all threads): on a shared machine, the figure other jobs do not inflate.
      'step_cpu_s': round(statistics.median(cpu_times), 4),
      's_per_sample': round(step_s / batch_size, 4), 'samples_per_s': round(batch_size / step_s, 4),
      'gflop_per_sample': round(flops / batch_size / 1e9, 2), 'gflops_per_s': round(flops / step_s / 1e9, 2),
      'peak_gflops_per_s': round(peak, 2), 'fraction_of_peak': round(flops / step_s / 1e9 / peak, 4),
      'loss': float(metrics['loss']),
  }
  print(json.dumps(result))


if __name__ == '__main__':
  app.run(main)

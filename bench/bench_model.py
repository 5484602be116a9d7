"""MixRI forward (and train-step) speed on this machine, next to its float32 matmul peak measured in the same run.

Usage: python bench/bench_model.py --config configs/paper.py [--batch 2] [--iters 3] [--train]
       [--config.model.dtype=bfloat16 ...]
Prints a table and, as its last line, one JSON object: forward ms per sample, achieved GFLOP/s (XLA's FLOP
count / time), the 2048^2 float32 matmul peak, the forward's peak memory, and with --train the
forward + backward + AdamW samples/s of the trainer's step (train/step.py).
"""
import json
import os
import resource
import sys
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.timing import compiled_stats, machine, matmul_peak, seconds_per_call  # noqa: E402
from mixri_jax.batch import MODEL_INPUTS  # noqa: E402
from mixri_jax.model import MixRI  # noqa: E402
from mixri_jax.train import distributed  # noqa: E402
from mixri_jax.train.step import recipe  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', 'configs/paper.py', 'Experiment config file.', lock_config=True)
_BATCH = flags.DEFINE_integer('batch', 2, 'Samples per call.')
_ITERS = flags.DEFINE_integer('iters', 3, 'Timed calls, after one warm-up call.')
_TRAIN = flags.DEFINE_bool('train', False, 'Also time forward + backward + AdamW.')


def synthetic_batch(config, batch_size):
  """Random inputs and targets at the config's shapes (speed does not depend on the values)."""
  rng = np.random.default_rng(0)
  size, refs, points = config.image_size, config.data.num_refs, config.data.num_points
  return {
      'query': rng.integers(0, 256, (batch_size, size, size, 3), dtype=np.uint8),
      'refs': rng.integers(0, 256, (batch_size, refs, size, size, 3), dtype=np.uint8),
      'ref_uv': rng.uniform(0, size - 1, (batch_size, refs, points, 2)).astype(np.float32),
      'ref_occ': (rng.uniform(size=(batch_size, refs, points)) < 0.3).astype(np.float32),
      'query_uv': rng.uniform(0, size - 1, (batch_size, points, 2)).astype(np.float32),
      'query_occ': (rng.uniform(size=(batch_size, points)) < 0.3).astype(np.float32),
  }


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config, batch_size, iters = _CONFIG.value, _BATCH.value, _ITERS.value
  load_before = os.getloadavg()[0]

  peak_before, peak_cpu_before = matmul_peak()
  model = MixRI(config.model)
  batch = {k: jnp.asarray(v) for k, v in synthetic_batch(config, batch_size).items()}
  inputs = [batch[k] for k in MODEL_INPUTS]
  params = jax.jit(model.init)(jax.random.key(0), *inputs)['params']

  start = time.perf_counter()
  forward = jax.jit(model.apply).lower({'params': params}, *inputs).compile()
  compile_s = time.perf_counter() - start
  flops, peak_bytes = compiled_stats(forward)
  best, median, cpu = seconds_per_call(forward, {'params': params}, *inputs, iters=iters)
  result = {
      'config': config_flags.get_config_filename(flags.FLAGS['config']),
      'overrides': config_flags.get_override_values(flags.FLAGS['config']), 'machine': machine(), 'batch': batch_size,
      'dtype': config.model.dtype, 'forward_ms_per_sample': 1e3 * best / batch_size,
      'forward_ms_per_sample_median': 1e3 * median / batch_size,
      'forward_cpu_ms_per_sample': 1e3 * cpu / batch_size,
      'forward_gflop_per_sample': flops / batch_size / 1e9, 'gflops_per_s': flops / best / 1e9,
      'gflop_per_cpu_s': flops / cpu / 1e9,
      'forward_peak_mib': peak_bytes / 2 ** 20, 'forward_compile_s': compile_s,
  }

  if _TRAIN.value:
    # The trainer's own step (train/step.py: its loss, AdamW with its schedule, its XLA options), on one device.
    parts = recipe(config)
    state = parts.init(jax.random.PRNGKey(0), params)
    step = parts.jit_step(distributed.data_mesh(jax.devices()[:1])).lower(state, batch).compile()
    held = [state]  # the step donates its state: each call takes the one the previous call returned

    def one_step():
      held[0], metrics = step(held[0], batch)
      return metrics
    step_flops, step_bytes = compiled_stats(step)
    step_best, _, step_cpu = seconds_per_call(one_step, iters=iters)
    result.update({'samples_per_s': batch_size / step_best, 's_per_sample_train': step_best / batch_size,
                   'train_cpu_s_per_sample': step_cpu / batch_size,
                   'train_gflop_per_sample': step_flops / batch_size / 1e9,
                   'train_gflops_per_s': step_flops / step_best / 1e9, 'train_peak_mib': step_bytes / 2 ** 20})

  peak_after, peak_cpu_after = matmul_peak()
  result.update({
      'peak_gflops_per_s': max(peak_before, peak_after),
      'peak_gflops_per_s_before_after': [peak_before, peak_after],
      'peak_gflop_per_cpu_s': max(peak_cpu_before, peak_cpu_after),
      'max_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
      'load_average_before_after': [load_before, os.getloadavg()[0]],
  })
  for key, value in result.items():
    print(f'{key:34s} {value:.4g}' if isinstance(value, float) else f'{key:34s} {value}')
  print(json.dumps(result))


if __name__ == '__main__':
  app.run(main)

"""MixRI forward (and train-step) speed on this machine, next to its float32 matmul peak measured in the same run.

Usage: python bench/bench_model.py --config configs/paper.py [--batch 2] [--iters 3] [--train]
       [--override model.dtype=bfloat16 ...]
Prints a table and, as its last line, one JSON object: forward ms per sample, achieved GFLOP/s (XLA's FLOP
count / time), the 2048^2 float32 matmul peak, the forward's peak memory, and with --train the
forward + backward + AdamW samples/s.
"""
import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from mixri_jax.config import load_config, parse_overrides  # noqa: E402
from mixri_jax.losses import mixri_loss  # noqa: E402
from mixri_jax.model import MixRI  # noqa: E402
from mixri_jax.train.step import compiler_options  # noqa: E402


def machine():
  """CPU model name and core count, as lscpu reports them."""
  try:
    lines = subprocess.run(['lscpu'], capture_output=True, text=True, check=True).stdout.splitlines()
    name = next(line.split(':', 1)[1].strip() for line in lines if line.startswith('Model name'))
  except (OSError, subprocess.CalledProcessError, StopIteration):
    name = platform.processor()
  return f'{name}, {os.cpu_count()} cores'


def seconds_per_call(fn, *args, iters):
  """(best wall s, median wall s, median process CPU s) over `iters` calls after one warm-up call.

  On a shared machine the best wall time is the least contended estimate, and the CPU time of this
  process (all its threads) hardly depends on what else runs.
  """
  jax.block_until_ready(fn(*args))
  walls, cpus = [], []
  for _ in range(iters):
    wall, cpu = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn(*args))
    walls.append(time.perf_counter() - wall)
    cpus.append(time.process_time() - cpu)
  return min(walls), float(np.median(walls)), float(np.median(cpus))


def matmul_peak(iters=5):
  """(GFLOP/s, GFLOP per CPU second) of a jitted float32 2048 x 2048 matmul."""
  a = jax.random.normal(jax.random.key(0), (2048, 2048), jnp.float32)
  best, _, cpu = seconds_per_call(jax.jit(lambda a: a @ a), a, iters=iters)
  return 2 * 2048 ** 3 / best / 1e9, 2 * 2048 ** 3 / cpu / 1e9


def synthetic_batch(config, batch_size):
  """Random inputs and targets at the config's shapes (speed does not depend on the values)."""
  rng = np.random.default_rng(0)
  size, refs, points = config.image_size, config.num_refs, config.num_points
  return {
      'query': rng.integers(0, 256, (batch_size, size, size, 3), dtype=np.uint8),
      'refs': rng.integers(0, 256, (batch_size, refs, size, size, 3), dtype=np.uint8),
      'ref_uv': rng.uniform(0, size - 1, (batch_size, refs, points, 2)).astype(np.float32),
      'ref_occ': (rng.uniform(size=(batch_size, refs, points)) < 0.3).astype(np.float32),
      'query_uv': rng.uniform(0, size - 1, (batch_size, points, 2)).astype(np.float32),
      'query_occ': (rng.uniform(size=(batch_size, points)) < 0.3).astype(np.float32),
  }


def compiled_stats(compiled):
  """(FLOPs, peak bytes = arguments + outputs + XLA's temporary buffers) of a compiled executable."""
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):
    analysis = analysis[0]
  memory = compiled.memory_analysis()
  peak = memory.argument_size_in_bytes + memory.output_size_in_bytes + memory.temp_size_in_bytes
  return float(analysis['flops']), int(peak)


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--config', default='configs/paper.py')
  parser.add_argument('--batch', type=int, default=2)
  parser.add_argument('--iters', type=int, default=3)
  parser.add_argument('--train', action='store_true', help='also time forward + backward + AdamW')
  parser.add_argument('--override', nargs='*', default=[], help='key=value, e.g. model.dtype=bfloat16')
  args = parser.parse_args()
  overrides = parse_overrides(args.override)
  config = load_config(args.config, overrides)
  load_before = os.getloadavg()[0]

  peak_before, peak_cpu_before = matmul_peak()
  model = MixRI(config.model)
  batch = {k: jnp.asarray(v) for k, v in synthetic_batch(config, args.batch).items()}
  inputs = [batch[k] for k in ('query', 'refs', 'ref_uv', 'ref_occ')]
  params = jax.jit(model.init)(jax.random.key(0), *inputs)['params']

  start = time.perf_counter()
  forward = jax.jit(model.apply).lower({'params': params}, *inputs).compile()
  compile_s = time.perf_counter() - start
  flops, peak_bytes = compiled_stats(forward)
  best, median, cpu = seconds_per_call(forward, {'params': params}, *inputs, iters=args.iters)
  result = {
      'config': args.config, 'overrides': overrides, 'machine': machine(), 'batch': args.batch,
      'dtype': config.model.dtype, 'forward_ms_per_sample': 1e3 * best / args.batch,
      'forward_ms_per_sample_median': 1e3 * median / args.batch,
      'forward_cpu_ms_per_sample': 1e3 * cpu / args.batch,
      'forward_gflop_per_sample': flops / args.batch / 1e9, 'gflops_per_s': flops / best / 1e9,
      'gflop_per_cpu_s': flops / cpu / 1e9,
      'forward_peak_mib': peak_bytes / 2 ** 20, 'forward_compile_s': compile_s,
  }

  if args.train:
    optimiser = optax.adamw(config.optim.learning_rate, b1=config.optim.b1, b2=config.optim.b2,
                            weight_decay=config.optim.weight_decay)

    def train_step(params, opt_state, batch):
      def loss_fn(params):
        outputs = model.apply({'params': params}, *[batch[k] for k in ('query', 'refs', 'ref_uv', 'ref_occ')])
        return mixri_loss(outputs, batch, config.loss, config.image_size)
      (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
      updates, opt_state = optimiser.update(grads, opt_state, params)
      return optax.apply_updates(params, updates), opt_state, loss

    opt_state = optimiser.init(params)
    # The trainer's XLA options (its memory-optimised CPU scheduler), so that memory and speed are the trainer's.
    step = jax.jit(train_step, compiler_options=compiler_options(jax.default_backend()))
    step = step.lower(params, opt_state, batch).compile()
    step_flops, step_bytes = compiled_stats(step)
    step_best, _, step_cpu = seconds_per_call(lambda: step(params, opt_state, batch), iters=args.iters)
    result.update({'samples_per_s': args.batch / step_best, 's_per_sample_train': step_best / args.batch,
                   'train_cpu_s_per_sample': step_cpu / args.batch,
                   'train_gflop_per_sample': step_flops / args.batch / 1e9,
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
  main()

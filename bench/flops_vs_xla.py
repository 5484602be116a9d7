"""The train step's FLOPs counted on its jaxpr (train.step.Recipe.flops) beside XLA's cost analysis of the
unrolled lowering on this CPU, per sample, for each config named (docs/BENCHMARKS.md, "On the software a GPU user
has"). Nothing compiles; each line is one JSON object.

  python bench/flops_vs_xla.py configs/tiny.py configs/cpu.py configs/paper.py
"""
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, 'tests')]

import jax  # noqa: E402

from mixri_jax.config import load_config  # noqa: E402
from mixri_jax.train.step import recipe  # noqa: E402
from random_batch import random_batch  # noqa: E402

BATCH = 2


def main(paths):
  for path in paths:
    row = {'config': path}
    for iterations in ('unroll', 'scan'):
      config = load_config(path, {'model.iterations': iterations, 'model.kernels': 'xla'})
      parts = recipe(config)
      batch = random_batch(config, batch_size=BATCH)
      state = jax.eval_shape(parts.init, jax.random.PRNGKey(0))
      row[f'jaxpr_gflop_per_sample_{iterations}'] = parts.flops(state, batch) / BATCH / 1e9
      if iterations == 'unroll':   # XLA counts a loop body once: only the unrolled lowering compares
        xla = jax.jit(parts.step).lower(state, batch).cost_analysis()['flops']
        row['xla_gflop_per_sample_unroll'] = xla / BATCH / 1e9
    print(json.dumps(row), flush=True)


if __name__ == '__main__':
  main(sys.argv[1:] or ['configs/tiny.py'])

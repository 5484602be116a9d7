"""Model summary: parameters per module and forward FLOPs per sample from XLA's cost analysis.

Usage: python -m mixri_jax.summary --config configs/paper.py [--batch 1] [--override model.dim=128 ...]
The last line printed is one JSON object with at least `params` and `flops_per_sample`.
"""
import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from mixri_jax.config import load_config, parse_overrides
from mixri_jax.model import MixRI


def input_shapes(config, batch_size):
  """ShapeDtypeStructs of (query, refs, ref_uv, ref_occ) at the config's image_size, num_refs, num_points."""
  size, refs, points = config.image_size, config.num_refs, config.num_points
  return (jax.ShapeDtypeStruct((batch_size, size, size, 3), jnp.uint8),
          jax.ShapeDtypeStruct((batch_size, refs, size, size, 3), jnp.uint8),
          jax.ShapeDtypeStruct((batch_size, refs, points, 2), jnp.float32),
          jax.ShapeDtypeStruct((batch_size, refs, points), jnp.float32))


def param_shapes(config):
  """The parameter tree as ShapeDtypeStructs (jax.eval_shape: nothing is compiled or allocated)."""
  model = MixRI(config.model)
  return jax.eval_shape(model.init, jax.random.key(0), *input_shapes(config, 1))['params']


def count(tree):
  """Number of scalars in a pytree of arrays or ShapeDtypeStructs."""
  return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(tree)))


def params_per_module(params, depth=2):
  """{'encoder': n, 'mixer/sap': n, ...}: parameter counts of the sub-trees `depth` levels down."""
  counts = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
    name = '/'.join(str(key.key) for key in path[:depth])
    counts[name] = counts.get(name, 0) + int(np.prod(leaf.shape))
  return counts


def forward_flops(config, batch_size=1):
  """FLOPs of one jitted forward pass for `batch_size` samples, from the compiled executable's cost analysis."""
  model = MixRI(config.model)
  compiled = jax.jit(model.apply).lower({'params': param_shapes(config)},
                                        *input_shapes(config, batch_size)).compile()
  analysis = compiled.cost_analysis()
  if isinstance(analysis, (list, tuple)):  # older jax returned one dict per device
    analysis = analysis[0]
  return float(analysis['flops'])


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--config', default='configs/paper.py')
  parser.add_argument('--batch', type=int, default=1, help='samples in the analysed forward pass')
  parser.add_argument('--override', nargs='*', default=[], help='key=value, e.g. model.dim=128')
  args = parser.parse_args()
  config = load_config(args.config, parse_overrides(args.override))

  params = param_shapes(config)
  for name, n in params_per_module(params).items():
    print(f'{name:40s} {n:>12,d}')
  total = count(params)
  print(f'{"total":40s} {total:>12,d}')
  flops = forward_flops(config, args.batch) / args.batch
  print(f'forward: {flops / 1e9:.4g} GFLOP per sample ({config.image_size}x{config.image_size}, '
        f'S={config.num_refs}, N={config.num_points})')
  print(json.dumps({'config': args.config, 'params': total, 'flops_per_sample': flops,
                    'image_size': config.image_size, 'num_refs': config.num_refs,
                    'num_points': config.num_points, 'params_per_module': params_per_module(params, 1)}))


if __name__ == '__main__':
  main()

"""Model summary: a per-layer table (flax's nn.tabulate), parameters per module and forward FLOPs per sample,
counted on the jaxpr (mixri_jax/flops.py: matmuls and convolutions, on any backend).

Usage: python -m mixri_jax.summary --config configs/paper.py [--batch 1] [--depth 3] [--config.model.dim=128 ...]
The last line printed is one JSON object with at least `params` and `flops_per_sample`.
"""
import json
import sys

import flax.linen as nn
import jax
import numpy as np
from absl import app, flags
from ml_collections import config_flags

from mixri_jax import flops
from mixri_jax.batch import model_input_shapes, zero_model_inputs
from mixri_jax.model import MixRI

_CONFIG = config_flags.DEFINE_config_file('config', 'configs/paper.py', 'Experiment config file '
                                          '(configs/NAME.py[:arg]).', lock_config=True)
_BATCH = flags.DEFINE_integer('batch', 1, 'Samples in the analysed forward pass.')
_DEPTH = flags.DEFINE_integer('depth', 3, 'Module depth of the per-layer table (0: no table).')


def param_shapes(config):
  """The parameter tree as ShapeDtypeStructs (jax.eval_shape: nothing is compiled or allocated)."""
  model = MixRI(config.model)
  return jax.eval_shape(model.init, jax.random.key(0), *model_input_shapes(config))['params']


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


def layer_table(config, depth):
  """nn.tabulate's table of MixRI for one sample: each module down to `depth` with its inputs, outputs and
  parameters (shapes only: it runs under jax.eval_shape)."""
  console = {'width': 200, 'force_terminal': sys.stdout.isatty(), 'force_jupyter': False}  # no colour codes in a file
  return nn.tabulate(MixRI(config.model), jax.random.key(0), depth=depth,
                     console_kwargs=console)(*zero_model_inputs(config))


def forward_flops(config, batch_size=1):
  """FLOPs of one forward pass for `batch_size` samples: its matmuls and convolutions (mixri_jax/flops.py)."""
  return flops.count(MixRI(config.model).apply, {'params': param_shapes(config)},
                     *model_input_shapes(config, batch_size))


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  if _DEPTH.value > 0:
    print(layer_table(config, _DEPTH.value))
  params = param_shapes(config)
  for name, n in params_per_module(params).items():
    print(f'{name:40s} {n:>12,d}')
  total = count(params)
  print(f'{"total":40s} {total:>12,d}')
  per_sample = forward_flops(config, _BATCH.value) / _BATCH.value
  print(f'forward: {per_sample / 1e9:.4g} GFLOP per sample ({config.image_size}x{config.image_size}, '
        f'S={config.data.num_refs}, N={config.data.num_points})')
  print(json.dumps({'config': config_flags.get_config_filename(flags.FLAGS['config']),
                    'overrides': config_flags.get_override_values(flags.FLAGS['config']),
                    'params': total, 'flops_per_sample': per_sample,
                    'image_size': config.image_size, 'num_refs': config.data.num_refs,
                    'num_points': config.data.num_points, 'params_per_module': params_per_module(params, 1)}))


if __name__ == '__main__':
  app.run(main)

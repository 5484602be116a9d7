"""The encoder's convolutions and the mixer's matmuls alone, in float32 and bfloat16, on this machine.

Usage: python bench/bench_layers.py --config configs/paper.py [--batch 2] [--config.model.stage_fields='(16, 32, 32)']
Every distinct convolution of the config's encoder (channels = fields x n for C_n; batch x (S + 1) images) is
timed as XLA's convolution and as im2col + one matmul; then the mixer's widest matmul (SAF's first MLP layer
over the batch's tokens) and the 2048^2 square. Accumulation is float32 in every case. Prints GFLOP/s (best
wall of 5 calls) and, last, one JSON object.
"""
import json
import os
import sys

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench.timing import seconds_per_call  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', 'configs/paper.py', 'Experiment config file.', lock_config=True)
_BATCH = flags.DEFINE_integer('batch', 2, 'Samples: the encoder sees batch x (S + 1) images.')


def encoder_convs(model_config, image_size):
  """The distinct (input side, input channels, output channels, kernel, stride, padding) of the encoder's
  convolutions: the 6x6 stride-2 pad-2 stem, then per stage its first conv (4x4 pad 1 where it downsamples,
  3x3 pad 1 where not) and the 3x3 pad-1 convs after it (docs/model.md, "Encoder")."""
  per_field = max(model_config.rotations, 1)
  channels = model_config.stem_fields * per_field
  convs = [(image_size, 3, channels, 6, 2, 2)]
  side = image_size // 2
  for fields, stride in zip(model_config.stage_fields, model_config.stage_strides):
    out = fields * per_field
    convs.append((side, channels, out, 4 if stride == 2 else 3, stride, 1))
    side //= stride
    convs.append((side, out, out, 3, 1, 1))
    channels = out
  return list(dict.fromkeys(convs))


def best_seconds(fn, *args):
  return seconds_per_call(fn, *args, iters=5)[0]


def xla_conv(x, kernel, stride, padding):
  return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((padding, padding), (padding, padding)),
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'),
                                      preferred_element_type=jnp.float32)


def im2col_conv(x, kernel, stride, padding):
  size = kernel.shape[0]
  x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  out = (x.shape[1] - size) // stride + 1
  patches = jnp.concatenate([x[:, i:i + stride * (out - 1) + 1:stride, j:j + stride * (out - 1) + 1:stride]
                             for i in range(size) for j in range(size)], axis=-1)
  return jax.lax.dot_general(patches, kernel.reshape(-1, kernel.shape[-1]), (((3,), (0,)), ((), ())),
                             preferred_element_type=jnp.float32)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  images = _BATCH.value * (config.data.num_refs + 1)
  tokens = _BATCH.value * config.data.num_points * (config.data.num_refs + 1)  # SAF: N sequences of F_bar + S tokens
  matmuls = ((tokens, config.model.dim, config.model.dim * config.model.mlp_ratio), (2048, 2048, 2048))
  result = {'config': config_flags.get_config_filename(flags.FLAGS['config']),
            'overrides': config_flags.get_override_values(flags.FLAGS['config']), 'images': images,
            'convs': [], 'matmuls': []}
  print(f'{"conv (side, C_in, C_out, k, stride)":38s} {"dtype":9s} {"XLA conv":>9s} {"im2col":>9s}  GFLOP/s')
  for side, c_in, c_out, size, stride, padding in encoder_convs(config.model, config.image_size):
    out = (side + 2 * padding - size) // stride + 1
    gflop = 2 * images * out * out * size * size * c_in * c_out / 1e9
    for dtype in (jnp.float32, jnp.bfloat16):
      x = jax.random.normal(jax.random.key(0), (images, side, side, c_in)).astype(dtype)
      kernel = (0.1 * jax.random.normal(jax.random.key(1), (size, size, c_in, c_out))).astype(dtype)
      rates = [gflop / best_seconds(jax.jit(fn, static_argnums=(2, 3)), x, kernel, stride, padding)
               for fn in (xla_conv, im2col_conv)]
      result['convs'].append({'shape': [side, c_in, c_out, size, stride], 'dtype': jnp.dtype(dtype).name,
                              'xla_gflops': rates[0], 'im2col_gflops': rates[1]})
      print(f'{str((side, c_in, c_out, size, stride)):38s} {jnp.dtype(dtype).name:9s} {rates[0]:9.0f} {rates[1]:9.0f}')
  matmul = jax.jit(lambda a, b: jax.lax.dot_general(a, b, (((1,), (0,)), ((), ())),
                                                    preferred_element_type=jnp.float32))
  for m, k, n in matmuls:
    for dtype in (jnp.float32, jnp.bfloat16):
      a, b = jnp.ones((m, k), dtype), jnp.ones((k, n), dtype)
      rate = 2 * m * k * n / best_seconds(matmul, a, b) / 1e9
      result['matmuls'].append({'shape': [m, k, n], 'dtype': jnp.dtype(dtype).name, 'gflops': rate})
      print(f'matmul {str((m, k, n)):31s} {jnp.dtype(dtype).name:9s} {rate:9.0f}')
  print(json.dumps(result))


if __name__ == '__main__':
  app.run(main)

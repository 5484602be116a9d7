"""The encoder's convolutions and the mixer's matmuls alone, in float32 and bfloat16, on this machine.

Usage: python bench/bench_layers.py [--images 26]
For each convolution of the paper's C8 encoder (224 px; channels = fields x 8; 26 images = batch 2 x 13) it
times XLA's convolution and the same layer as im2col + one matmul; then a few matmuls (the mixer's MLP layer,
2048^2). Accumulation is float32 in every case. Prints GFLOP/s (best wall of 5 calls) and, last, one JSON object.
"""
import argparse
import json
import time

import jax
import jax.numpy as jnp

# (input side, input channels, output channels, kernel, stride, padding) of configs/paper.py's encoder.
ENCODER_CONVS = ((224, 3, 64, 6, 2, 2), (112, 64, 128, 4, 2, 1), (56, 128, 128, 3, 1, 1), (56, 128, 192, 4, 2, 1),
                 (28, 192, 192, 3, 1, 1), (28, 192, 256, 3, 1, 1), (28, 256, 256, 3, 1, 1))
MATMULS = ((6240, 256, 1024), (2048, 2048, 2048))  # (M, K, N): SAF's mlp_in at batch 2; the square peak


def best_seconds(fn, *args, iters=5):
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(iters):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return min(times)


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


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--images', type=int, default=26)
  args = parser.parse_args()
  result = {'convs': [], 'matmuls': []}
  print(f'{"conv (side, C_in, C_out, k, stride)":38s} {"dtype":9s} {"XLA conv":>9s} {"im2col":>9s}  GFLOP/s')
  for side, c_in, c_out, size, stride, padding in ENCODER_CONVS:
    out = (side + 2 * padding - size) // stride + 1
    gflop = 2 * args.images * out * out * size * size * c_in * c_out / 1e9
    for dtype in (jnp.float32, jnp.bfloat16):
      x = jax.random.normal(jax.random.key(0), (args.images, side, side, c_in)).astype(dtype)
      kernel = (0.1 * jax.random.normal(jax.random.key(1), (size, size, c_in, c_out))).astype(dtype)
      rates = [gflop / best_seconds(jax.jit(fn, static_argnums=(2, 3)), x, kernel, stride, padding)
               for fn in (xla_conv, im2col_conv)]
      result['convs'].append({'shape': [side, c_in, c_out, size, stride], 'dtype': jnp.dtype(dtype).name,
                              'xla_gflops': rates[0], 'im2col_gflops': rates[1]})
      print(f'{str((side, c_in, c_out, size, stride)):38s} {jnp.dtype(dtype).name:9s} {rates[0]:9.0f} {rates[1]:9.0f}')
  matmul = jax.jit(lambda a, b: jax.lax.dot_general(a, b, (((1,), (0,)), ((), ())),
                                                    preferred_element_type=jnp.float32))
  for m, k, n in MATMULS:
    for dtype in (jnp.float32, jnp.bfloat16):
      a, b = jnp.ones((m, k), dtype), jnp.ones((k, n), dtype)
      rate = 2 * m * k * n / best_seconds(matmul, a, b) / 1e9
      result['matmuls'].append({'shape': [m, k, n], 'dtype': jnp.dtype(dtype).name, 'gflops': rate})
      print(f'matmul {str((m, k, n)):31s} {jnp.dtype(dtype).name:9s} {rate:9.0f}')
  print(json.dumps(result))


if __name__ == '__main__':
  main()

"""C_n-equivariant convolutions on regular representations (Cohen & Welling 2016; e2cnn's regular fields).

A feature map with F regular fields of the rotation group C_n has F * n channels, laid out field-major
(channel f * n + r is field f at orientation r). Rotating the input image by 360/n degrees rotates every
output map spatially and cyclically shifts each field's n orientations by one; pooling over the
orientations (`group_pool`) then gives rotation-invariant features.

Filters are rotated, never the feature maps:
- n = 4: exact, with rot90 of the filter array.
- n = 8: orientation r uses rot90^(r // 2) applied to the filter (r even) or to its 45-degree rotation
  (r odd), the 45-degree rotation being a fixed bilinear resampling of the k x k filter grid. Multiples of
  90 degrees are therefore exact for C8 too (to float32 rounding); only the 45-degree steps are approximate,
  by the interpolation of a small filter (and of the image itself: 45 degrees does not map the pixel grid to
  itself).
- n = 0: no equivariance, plain convolutions (a field is one channel).
"""
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mixri_jax.model.dense import matmul_f32


def group_order(rotations):
  """Channels per regular field: n for C_n, 1 for plain convolutions (rotations = 0)."""
  if rotations not in (0, 4, 8):
    raise ValueError(f'model.rotations must be 0, 4 or 8, got {rotations}')
  return max(rotations, 1)


@functools.lru_cache(maxsize=None)
def rotation_45_matrix(size):
  """[size*size, size*size] matrix M with vec(rot45(w)) = M @ vec(w) for a size x size filter w.

  rot45(w)(p) = w(R p) sampled bilinearly (zero outside the filter), p relative to the filter's centre; R is
  the rotation by +45 degrees in the same sense as np.rot90 (whose R is +90 degrees with (x, y) = (col, row)),
  so that rot45 applied twice approximates rot90.
  """
  centre = (size - 1) / 2
  matrix = np.zeros((size * size, size * size), np.float64)
  c = s = np.sqrt(0.5)
  for row in range(size):
    for col in range(size):
      x, y = col - centre, row - centre
      src_x, src_y = c * x - s * y + centre, s * x + c * y + centre
      x0, y0 = int(np.floor(src_x)), int(np.floor(src_y))
      for dy in (0, 1):
        for dx in (0, 1):
          xi, yi = x0 + dx, y0 + dy
          weight = (1 - abs(src_x - xi)) * (1 - abs(src_y - yi))
          if 0 <= xi < size and 0 <= yi < size and weight > 1e-12:
            matrix[row * size + col, yi * size + xi] += weight
  return matrix.astype(np.float32)


def rotated_filters(kernel, rotations):
  """The n rotated copies of a filter bank.

  kernel: [k, k, ...] (spatial axes first). Returns [n, k, k, ...]; entry r is the filter rotated by
  r * 360 / n degrees (n = group_order(rotations)).
  """
  order = group_order(rotations)
  if order == 1:
    return kernel[None]
  base = [kernel]
  if order == 8:
    size = kernel.shape[0]
    flat = kernel.reshape(size * size, -1)
    base.append((jnp.asarray(rotation_45_matrix(size), kernel.dtype) @ flat).reshape(kernel.shape))
  return jnp.stack([jnp.rot90(base[r % len(base)], k=r // len(base), axes=(0, 1)) for r in range(order)])


def _xla_conv(x, kernel, stride, padding):
  return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((padding, padding), (padding, padding)),
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'),
                                      preferred_element_type=jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _spatial_conv(x, kernel, stride, padding):
  """`_xla_conv` (float32 output) whose kernel gradient is one matmul per filter tap.

  XLA:CPU computes the kernel gradient of a convolution as another convolution that treats the batch as
  channels; YNNPACK runs that at about a quarter of its matmul rate, and it was the largest cost of the
  encoder's backward pass. Here tap (i, j) of the gradient is g^T @ (the input pixels that tap reads), a
  [C_out, B H' W'] x [B H' W', C_in] matmul: about 2x faster at every encoder layer, the same sums. The
  input gradient stays XLA's (a transposed convolution, as fast as the forward). Each tap's input pixels
  are a copy the size of the layer's input; XLA's default CPU scheduler keeps all k^2 copies alive at once,
  its memory-optimised one (which `train.step` selects) one or two.
  """
  return _xla_conv(x, kernel, stride, padding)


def _spatial_conv_fwd(x, kernel, stride, padding):
  return _xla_conv(x, kernel, stride, padding), (x, kernel)


def _spatial_conv_bwd(stride, padding, residuals, grad):
  x, kernel = residuals
  size, _, channels, features = kernel.shape
  dx = jax.vjp(lambda x: _xla_conv(x, kernel, stride, padding), x)[1](grad)[0]
  grad = grad.astype(x.dtype)
  height, width = grad.shape[1:3]
  x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  pixels = ((0, 1, 2), (0, 1, 2))
  taps = [jax.lax.dot_general(grad, x[:, row:row + stride * (height - 1) + 1:stride,
                                      col:col + stride * (width - 1) + 1:stride],
                              (pixels, ((), ())), preferred_element_type=jnp.float32)
          for row in range(size) for col in range(size)]                 # each [C_out, C_in]
  dkernel = jnp.stack(taps).reshape(size, size, features, channels).transpose(0, 1, 3, 2)
  return dx, dkernel.astype(kernel.dtype)


_spatial_conv.defvjp(_spatial_conv_fwd, _spatial_conv_bwd)


def _conv(x, kernel, stride, padding, dtype):
  """NHWC / HWIO convolution with symmetric integer padding, in the compute dtype, accumulated in float32.

  A 1x1 stride-1 conv is issued as a matmul over channels: the same sums, and XLA's CPU dot is faster than
  its convolution there (2x in bfloat16, where the dot uses AMX).
  """
  x, kernel = x.astype(dtype), kernel.astype(dtype)
  if kernel.shape[:2] == (1, 1) and stride == 1 and padding == 0:
    y = matmul_f32(x, kernel[0, 0])
  else:
    y = _spatial_conv(x, kernel, stride, padding)
  return y.astype(dtype)


def _field_bias(module, fields, order, dtype):
  """One bias per field, shared by its orientations (a per-channel bias would break equivariance)."""
  bias = module.param('bias', nn.initializers.zeros, (fields,))
  return jnp.repeat(bias, order).astype(dtype)


class LiftingConv(nn.Module):
  """Image (trivial representation, C channels) -> `fields` regular C_n fields.

  Input [B, H, W, C]; output [B, H', W', fields * n]. Parameters: k * k * C * fields (+ fields biases).
  """
  fields: int
  kernel_size: int
  rotations: int
  stride: int = 1
  padding: int = 0
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    order = group_order(self.rotations)
    k, channels = self.kernel_size, x.shape[-1]
    kernel = self.param('kernel', nn.initializers.he_normal(), (k, k, channels, self.fields))
    bank = rotated_filters(kernel, self.rotations)              # [n, k, k, C, F]
    bank = jnp.moveaxis(bank, 0, -1).reshape(k, k, channels, self.fields * order)
    y = _conv(x, bank, self.stride, self.padding, self.dtype)
    return y + _field_bias(self, self.fields, order, self.dtype)


class GroupConv(nn.Module):
  """Regular C_n fields -> regular C_n fields: the group convolution on p4 / p8.

  Output orientation r uses the filter rotated by r steps with its input orientations cyclically shifted
  by r, which is what makes the layer commute with rotations. Input [B, H, W, F_in * n]; output
  [B, H', W', fields * n]. Parameters: k * k * F_in * n * fields (+ fields biases).
  """
  fields: int
  kernel_size: int
  rotations: int
  stride: int = 1
  padding: int = 0
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    order = group_order(self.rotations)
    k, fields_in = self.kernel_size, x.shape[-1] // order
    # fan-in counts every input channel, as a plain conv with F_in * n inputs.
    kernel = self.param('kernel', nn.initializers.he_normal(in_axis=(0, 1, 2, 3), out_axis=4),
                        (k, k, fields_in, order, self.fields))
    bank = rotated_filters(kernel, self.rotations)              # [n, k, k, F_in, n, F_out]
    bank = jnp.stack([jnp.roll(bank[r], r, axis=3) for r in range(order)], axis=-1)
    bank = bank.reshape(k, k, fields_in * order, self.fields * order)
    y = _conv(x, bank, self.stride, self.padding, self.dtype)
    return y + _field_bias(self, self.fields, order, self.dtype)


class FieldNorm(nn.Module):
  """LayerNorm over the channels of each pixel, with one scale and bias per field.

  No batch statistics (so training and inference agree and the batch never mixes), and equivariant: the
  statistics of a pixel are invariant to permuting the orientations inside fields, and a per-field affine
  commutes with that permutation. Input and output [..., fields * n].
  """
  rotations: int
  epsilon: float = 1e-5
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    order = group_order(self.rotations)
    fields = x.shape[-1] // order
    scale = self.param('scale', nn.initializers.ones, (fields,))
    bias = self.param('bias', nn.initializers.zeros, (fields,))
    x32 = x.astype(jnp.float32)
    # One pass over the activations for both moments (this op is memory-bound on CPU).
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.maximum(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) - jnp.square(mean), 0.0)
    y = (x32 - mean) * jax.lax.rsqrt(var + self.epsilon)
    y = y * jnp.repeat(scale, order) + jnp.repeat(bias, order)
    return y.astype(self.dtype)


def group_pool(x, rotations):
  """Max over each field's orientations: [..., fields * n] -> [..., fields], rotation-invariant features."""
  order = group_order(rotations)
  return jnp.max(x.reshape(*x.shape[:-1], x.shape[-1] // order, order), axis=-1)

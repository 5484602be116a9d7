"""Feature-grid coordinates: crop pixels <-> feature cells, bilinear sampling, and the spatial soft-argmax.

Pixel convention (docs/DESIGN.md, OpenCV): pixel (row r, column c) is centred at u = (x, y) = (c, r), so an
image of width W covers [-0.5, W - 0.5]. A feature map of stride s has cell j covering pixels s*j .. s*j + s-1,
so the centre of cell j lies at u = s*j + (s - 1) / 2 (8j + 3.5 at stride 8). Every conversion between crop
pixels and feature cells in the model goes through the two functions below.
"""
import jax
import jax.numpy as jnp


def pixels_to_cells(uv, stride):
  """Crop pixels -> continuous feature-cell coordinates (cell j's centre is at j).

  uv: [..., 2] float32, (x, y) crop pixels. Returns [..., 2] float32 in cells.
  """
  return (uv - (stride - 1) / 2) / stride


def cells_to_pixels(cells, stride):
  """Continuous feature-cell coordinates -> crop pixels; the inverse of `pixels_to_cells`.

  cells: [..., 2] float32, (x, y) in cells. Returns [..., 2] float32 crop pixels.
  """
  return cells * stride + (stride - 1) / 2


def bilinear_sample(feature_map, cells):
  """Samples `feature_map` at continuous cell coordinates, clamping to the border cells.

  This is how the tokens F^_{i,k} are read at u_{i,k} (paper 3.3). Clamping keeps points outside the map
  finite; such points are occluded (O = 1) and masked out of every attention that could read them.

  feature_map: [H, W, D]; cells: [N, 2] float32 (x, y) cells. Returns [N, D] in feature_map's dtype.
  """
  height, width = feature_map.shape[:2]
  x = jnp.clip(cells[:, 0], 0.0, width - 1.0)
  y = jnp.clip(cells[:, 1], 0.0, height - 1.0)
  x0 = jnp.floor(x).astype(jnp.int32)
  y0 = jnp.floor(y).astype(jnp.int32)
  x1 = jnp.minimum(x0 + 1, width - 1)
  y1 = jnp.minimum(y0 + 1, height - 1)
  wx = (x - x0)[:, None]
  wy = (y - y0)[:, None]
  top = feature_map[y0, x0] * (1 - wx) + feature_map[y0, x1] * wx
  bottom = feature_map[y1, x0] * (1 - wx) + feature_map[y1, x1] * wx
  return (top * (1 - wy) + bottom * wy).astype(feature_map.dtype)


def cell_centres(height, width):
  """Cell coordinates of every cell of an [height, width] grid: [height, width, 2] float32, (x, y)."""
  y, x = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32),
                      indexing='ij')
  return jnp.stack([x, y], axis=-1)


def soft_argmax(logits, temperature, radius):
  """TAPIR's spatial soft-argmax: softmax, hard argmax, then the probability-weighted mean of the cell centres
  strictly within `radius` cells of the argmax (Doersch et al. 2023).

  The logits are multiplied by `temperature` before the softmax, as TAPIR's `softmax_temperature` (20): a
  sharper distribution. The hard argmax carries no gradient; the weighted mean does. Mass beyond the radius
  (a second mode far away) cannot pull the estimate.

  logits: [..., H, W] heatmap logits. Returns [..., 2] float32, (x, y) in cells.
  """
  height, width = logits.shape[-2:]
  flat = logits.reshape(*logits.shape[:-2], height * width).astype(jnp.float32)
  probs = jax.nn.softmax(flat * temperature, axis=-1)
  centres = cell_centres(height, width).reshape(height * width, 2)
  peak = centres[jnp.argmax(flat, axis=-1)]                                          # [..., 2]
  near = jnp.sum(jnp.square(centres - peak[..., None, :]), axis=-1) < radius ** 2  # [..., H*W]
  weights = probs * near
  total = jnp.maximum(jnp.sum(weights, axis=-1, keepdims=True), 1e-12)
  return jnp.einsum('...c,cd->...d', weights, centres) / total


def normalise_pixels(uv, image_size):
  """Crop pixels -> [-1, 1], the image's extent [-0.5, size - 0.5] mapping to [-1, 1] (the loss's scale).

  uv: [..., 2] crop pixels; image_size: the crop side H = W. Returns [..., 2] float32.
  """
  return (2 * uv + 1) / image_size - 1

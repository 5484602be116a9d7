"""LoFTR's 2D sine position encoding (Sun et al. 2021), evaluated at continuous feature-cell coordinates."""
import math

import jax.numpy as jnp


def sine_encoding(cells, dim):
  """Channels 4i..4i+3 hold sin(x w_i), cos(x w_i), sin(y w_i), cos(y w_i), w_i = 10000^(-4i / dim).

  LoFTR evaluates it on the integer grid of the 1/8 feature map; evaluating it at continuous cell
  coordinates gives the reference tokens at u_{i,k} the same encoding as the query cell they fall on.

  cells: [..., 2] float32, (x, y) in feature cells; dim: D, a multiple of 4. Returns [..., dim] float32.
  """
  if dim % 4:
    raise ValueError(f'the sine position encoding needs a dimension divisible by 4, got {dim}')
  freqs = jnp.exp(jnp.arange(0, dim // 2, 2, dtype=jnp.float32) * (-math.log(10000.0) / (dim // 2)))
  x = cells[..., 0:1] * freqs
  y = cells[..., 1:2] * freqs
  pe = jnp.stack([jnp.sin(x), jnp.cos(x), jnp.sin(y), jnp.cos(y)], axis=-1)  # [..., dim/4, 4]
  return pe.reshape(*cells.shape[:-1], dim)

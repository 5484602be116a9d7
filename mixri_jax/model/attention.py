"""Masked multi-head attention and the pre-norm transformer block every mixer module is made of."""
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from mixri_jax.model.dense import Dense


def masked_attention(q, k, v, key_mask=None):
  """Softmax attention in which masked keys get exactly zero weight.

  A query whose keys are all masked (a reference frame with every point occluded) attends to nothing: its
  output is zero, so the residual stream keeps its input, with no NaN in the values or the gradients.

  q: [..., Lq, H, dh]; k, v: [..., Lk, H, dh]; key_mask: [..., Lk] bool (True = may be attended) or None.
  Returns [..., Lq, H, dh] in v's dtype. Logits and softmax are float32 whatever the compute dtype.
  """
  logits = jnp.einsum('...qhd,...khd->...hqk', q, k, preferred_element_type=jnp.float32)
  logits = logits / math.sqrt(q.shape[-1])
  if key_mask is not None:
    mask = key_mask[..., None, None, :]
    # finfo.min minus any finite logit rounds back to finfo.min, so exp(.) of a masked key is exactly 0.
    logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
  weights = jax.nn.softmax(logits, axis=-1)
  out = jnp.einsum('...hqk,...khd->...qhd', weights.astype(v.dtype), v, preferred_element_type=jnp.float32)
  if key_mask is not None:
    # Zero the rows without any key on the [Lq, H, dh] output rather than on the [H, Lq, Lk] weights: the
    # same result with one attention-sized tensor less to store for the backward pass.
    out = out * jnp.any(key_mask, axis=-1)[..., None, None, None]
  return out.astype(v.dtype)


class MultiHeadAttention(nn.Module):
  """Queries from x [..., Lq, D], keys and values from context [..., Lk, D]; returns [..., Lq, D]."""
  num_heads: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, context, key_mask=None):
    dim = x.shape[-1]
    if dim % self.num_heads:
      raise ValueError(f'model.dim={dim} is not divisible by model.num_heads={self.num_heads}')
    head_dim = dim // self.num_heads
    q = Dense(dim, dtype=self.dtype, name='query')(x)
    kv = Dense(2 * dim, dtype=self.dtype, name='key_value')(context)
    k, v = jnp.split(kv, 2, axis=-1)
    split = lambda t: t.reshape(*t.shape[:-1], self.num_heads, head_dim)
    out = masked_attention(split(q), split(k), split(v), key_mask)
    return Dense(dim, dtype=self.dtype, name='out')(out.reshape(*out.shape[:-2], dim))


class TransformerBlock(nn.Module):
  """Pre-norm transformer block: x += MHA(LN(x), LN(context)); x += MLP(LN(x)).

  Self-attention when `context` is None (one LayerNorm feeds queries, keys and values), cross-attention
  otherwise. Works on any leading batch axes: x [..., Lq, D], context [..., Lk, D], key_mask [..., Lk] bool
  (True = key may be attended). Returns [..., Lq, D].
  """
  num_heads: int
  mlp_ratio: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x, key_mask=None, context=None):
    dim = x.shape[-1]
    h = nn.LayerNorm(dtype=self.dtype, name='norm_query')(x)
    ctx = h if context is None else nn.LayerNorm(dtype=self.dtype, name='norm_context')(context)
    x = x + MultiHeadAttention(self.num_heads, self.dtype, name='attention')(h, ctx, key_mask)
    h = nn.LayerNorm(dtype=self.dtype, name='norm_mlp')(x)
    h = nn.gelu(Dense(self.mlp_ratio * dim, dtype=self.dtype, name='mlp_in')(h))
    return x + Dense(dim, dtype=self.dtype, name='mlp_out')(h)

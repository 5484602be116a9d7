"""Masked multi-head attention and the pre-norm transformer block every mixer module is made of."""
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mixri_jax.model.dense import Dense


_MASKED = jnp.finfo(jnp.float32).min


def _exp_scores(q, k, key_mask):
  """exp(s - max s) and 1 / sum exp(s - max s) over keys, s = q k^T (float32), masked keys at finfo.min.

  finfo.min minus any finite score rounds back to finfo.min, so exp(.) of a masked key is exactly 0; on a row
  whose keys are all masked every key gets weight 1 / Lk, and the caller zeroes that row's output.
  q: [..., H, Lq, dh]; k: [..., H, Lk, dh]; key_mask: [..., Lk] bool or None.
  """
  scores = jnp.einsum('...hqd,...hkd->...hqk', q, k, preferred_element_type=jnp.float32)
  if key_mask is not None:
    scores = jnp.where(key_mask[..., None, None, :], scores, _MASKED)
  exp = jnp.exp(scores - jnp.max(scores, axis=-1, keepdims=True))
  return exp, 1.0 / jnp.sum(exp, axis=-1, keepdims=True)


@jax.custom_vjp
def _attention(q, k, v, key_mask):
  """softmax(q k^T) v over heads-first [..., H, L, dh] inputs (q already scaled), masked as `_exp_scores`.

  Written out with its own backward pass because the [..., H, Lq, Lk] tensors, not the small matmuls, are the
  cost on CPU (Lq = Lk = 784 for F_0's self-attention): the weights are normalised on the [Lq, dh] output
  rather than on the [Lq, Lk] tensor, and the backward is the softmax's closed form (ds = p (dp - g . out)),
  where autodiff of jax.nn.softmax goes back through the max, the exp and the division and keeps several
  [Lq, Lk] tensors for it. tests/test_model.py checks values and gradients against that autodiff.
  """
  return _attention_fwd(q, k, v, key_mask)[0]


def _attention_fwd(q, k, v, key_mask):
  exp, inverse = _exp_scores(q, k, key_mask)
  if key_mask is not None:
    inverse = inverse * jnp.any(key_mask, axis=-1)[..., None, None, None]
  out = jnp.einsum('...hqk,...hkd->...hqd', exp.astype(v.dtype), v, preferred_element_type=jnp.float32)
  out = (out * inverse).astype(v.dtype)
  return out, (q, k, v, key_mask, out, inverse, exp)


def _attention_bwd(residuals, grad):
  q, k, v, key_mask, out, inverse, exp = residuals
  grad = grad.astype(jnp.float32)
  scaled = (grad * inverse).astype(v.dtype)        # g / sum exp, zero on rows without keys
  dv = jnp.einsum('...hqk,...hqd->...hkd', exp.astype(v.dtype), scaled, preferred_element_type=jnp.float32)
  dweights = jnp.einsum('...hqd,...hkd->...hqk', scaled, v, preferred_element_type=jnp.float32)
  # Softmax backward: ds = p (dp - sum_k p dp), with sum_k p dp = sum_d g out.
  delta = jnp.sum(grad * out.astype(jnp.float32), axis=-1, keepdims=True)
  dscores = (exp * (dweights - inverse * delta)).astype(q.dtype)
  dq = jnp.einsum('...hqk,...hkd->...hqd', dscores, k, preferred_element_type=jnp.float32)
  dk = jnp.einsum('...hqk,...hqd->...hkd', dscores, q, preferred_element_type=jnp.float32)
  mask_grad = None if key_mask is None else np.zeros(key_mask.shape, jax.dtypes.float0)
  return dq.astype(q.dtype), dk.astype(k.dtype), dv.astype(v.dtype), mask_grad


_attention.defvjp(_attention_fwd, _attention_bwd)


def masked_attention(q, k, v, key_mask=None):
  """Softmax attention in which masked keys get exactly zero weight.

  A query whose keys are all masked (a reference frame with every point occluded) attends to nothing: its
  output is zero, so the residual stream keeps its input, with no NaN in the values or the gradients.

  q: [..., Lq, H, dh]; k, v: [..., Lk, H, dh]; key_mask: [..., Lk] bool (True = may be attended) or None.
  Returns [..., Lq, H, dh] in v's dtype. Scores and softmax are float32 whatever the compute dtype.
  """
  heads_first = lambda t: jnp.swapaxes(t, -2, -3)
  q = q * jnp.asarray(1 / math.sqrt(q.shape[-1]), q.dtype)
  return heads_first(_attention(heads_first(q), heads_first(k), heads_first(v), key_mask))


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

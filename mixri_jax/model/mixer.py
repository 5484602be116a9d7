"""The dual-attention feature mixer (paper 3.4, eq. 5): SAP, SAF with the fused token F_bar, and MARQ.

Every module owns one weight set, shared by all its iterations (supplementary: "for each module, the weights
are shared during the iteration"). SAP is a transformer block over the N points of one reference frame,
vmapped over the frames; SAF is one over the S + 1 frames [F_bar_k; F^_{1..S,k}] of one point, vmapped over
the points. Iterations are unrolled (n0 (n1 + n2 + n3) block calls); nothing loops over points or frames.
"""
import flax.linen as nn
import jax.numpy as jnp

from mixri_jax.model.attention import TransformerBlock


def _vmapped_block(axis):
  """TransformerBlock mapped over `axis` of its inputs, its parameters shared across that axis."""
  return nn.vmap(TransformerBlock, in_axes=axis, out_axes=axis, variable_axes={'params': None},
                 split_rngs={'params': False})


class Marq(nn.Module):
  """MARQ: self-attention on F_bar and on F_0, then cross-attention F_bar <- F_0 and F_0 <- F_bar.

  fused: F_bar [B, N, D]; query: F_0 [B, L, D] (L = H' W'); point_known: [B, N] bool, False for points no
  reference sees (their F_bar holds no evidence and is masked as a key). Returns the updated (F_bar, F_0).
  """
  num_heads: int
  mlp_ratio: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, fused, query, point_known):
    block = lambda name: TransformerBlock(self.num_heads, self.mlp_ratio, self.dtype, name=name)
    fused = block('self_fused')(fused, point_known)
    query = block('self_query')(query)
    fused = block('fused_from_query')(fused, context=query)
    query = block('query_from_fused')(query, point_known, context=fused)
    return fused, query


class Mixer(nn.Module):
  """(F^, O, F_0) -> (F_bar, F~_0).

  tokens: F^ [B, S, N, D], reference tokens with their position encoding; visible: [B, S, N] bool, O == 0;
  query: F_0 [B, L, D] with its position encoding. Returns F_bar [B, N, D] and F~_0 [B, L, D].

  Switches (paper Table 4): without SAP or MARQ the module is skipped. Without SAF, the fused token is
  updated by a parameter-free fusion instead: F_bar += mean of the visible tokens of each point.
  """
  num_heads: int
  mlp_ratio: int
  mixer_iters: int
  sap_iters: int
  saf_iters: int
  marq_iters: int
  use_sap: bool = True
  use_saf: bool = True
  use_marq: bool = True
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens, visible, query):
    batch, _, points, dim = tokens.shape
    block_args = (self.num_heads, self.mlp_ratio, self.dtype)
    sap = _vmapped_block(1)(*block_args, name='sap')      # over frames: attention across the N points
    saf = _vmapped_block(2)(*block_args, name='saf')      # over points: attention across the S + 1 frames
    marq = Marq(*block_args, name='marq')
    fused_token = self.param('fused_token', nn.initializers.normal(0.02), (dim,))
    fused = jnp.broadcast_to(fused_token.astype(self.dtype), (batch, points, dim))
    point_known = jnp.any(visible, axis=1)
    frame_mask = jnp.concatenate([jnp.ones_like(visible[:, :1]), visible], axis=1)  # F_bar always attended
    for _ in range(self.mixer_iters):
      if self.use_sap:
        for _ in range(self.sap_iters):
          tokens = sap(tokens, visible)
      if self.use_saf:
        for _ in range(self.saf_iters):
          frames = saf(jnp.concatenate([fused[:, None], tokens], axis=1), frame_mask)
          fused, tokens = frames[:, 0], frames[:, 1:]
      else:
        weights = visible[..., None].astype(self.dtype)
        fused = fused + jnp.sum(tokens * weights, 1) / jnp.maximum(jnp.sum(weights, 1), 1)
      if self.use_marq:
        for _ in range(self.marq_iters):
          fused, query = marq(fused, query, point_known)
    return fused, query

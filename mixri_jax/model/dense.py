"""A Dense layer that always accumulates in float32.

With a bfloat16 compute dtype the matmul takes bfloat16 inputs and returns float32 (then rounds to the
compute dtype): the accumulation stays exact, and on CPUs with AMX/AVX512-BF16 this is the fast path
(about 5x the float32 matmul rate where a bfloat16-output matmul is slower than float32).
Parameters are float32 and named as flax.linen.Dense's (kernel [in, out], bias [out]).
"""
import flax.linen as nn
import jax
import jax.numpy as jnp


@jax.custom_vjp
def matmul_f32(x, kernel):
  """x [..., K] @ kernel [K, N] in their dtype, accumulated and returned in float32.

  The kernel gradient x^T g contracts over every leading axis, and XLA:CPU feeds its matmul one operand
  transposed in memory. Left to itself it may transpose the larger one (for the encoder's final
  [B H' W', 2048] gradient, a strided copy that cost as much as the layer's three matmuls); here the
  smaller of x and g is the one transposed.
  """
  return _matmul_f32(x, kernel)


def _matmul_f32(x, kernel):
  return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _matmul_f32_fwd(x, kernel):
  return _matmul_f32(x, kernel), (x, kernel)


def _matmul_f32_bwd(residuals, grad):
  x, kernel = residuals
  grad = grad.astype(x.dtype)
  dx = jax.lax.dot_general(grad, kernel, (((grad.ndim - 1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
  rows = (tuple(range(x.ndim - 1)),) * 2
  if kernel.shape[0] <= kernel.shape[1]:   # x^T @ g: x is transposed
    dkernel = jax.lax.dot_general(x, grad, (rows, ((), ())), preferred_element_type=jnp.float32)
  else:                                    # (g^T @ x)^T: g is transposed
    dkernel = jax.lax.dot_general(grad, x, (rows, ((), ())), preferred_element_type=jnp.float32).T
  return dx.astype(x.dtype), dkernel.astype(kernel.dtype)


matmul_f32.defvjp(_matmul_f32_fwd, _matmul_f32_bwd)


class Dense(nn.Module):
  """x [..., in] -> [..., features] in `dtype`."""
  features: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    kernel = self.param('kernel', nn.initializers.lecun_normal(), (x.shape[-1], self.features))
    bias = self.param('bias', nn.initializers.zeros, (self.features,))
    y = jax.lax.dot_general(x.astype(self.dtype), kernel.astype(self.dtype),
                            (((x.ndim - 1,), (0,)), ((), ())), preferred_element_type=jnp.float32)
    return (y + bias).astype(self.dtype)

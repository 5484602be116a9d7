"""The model's three platform-dependent operations behind one switch, `config.model.kernels`.

- `'xla'`: plain `lax.conv_general_dilated` and `dot_general` with JAX's autodiff, and
  `jax.nn.dot_product_attention`, so that XLA's own kernels run: cuDNN convolutions and, where its shape rules
  allow, cuDNN fused attention on GPUs; the TPU's convolution and attention emitters.
- `'cpu'`: hand-written backward passes tuned for XLA:CPU (below). They compute the same sums as autodiff.
- `'auto'` (the default): `'cpu'` on the CPU backend, `'xla'` everywhere else.

cuDNN's fused attention is a fourth, explicit choice (`model.attention='cudnn'`, `resolve_attention`).

Every operation takes the resolved name ('xla' or 'cpu'), so a module never guesses the platform itself, and
`tests/test_kernels.py` checks the two paths against each other on the whole model, values and gradients.

Why the CPU kernels exist (docs/BENCHMARKS.md has the measurements):
- Convolution kernel gradient. XLA:CPU computes it as another convolution that treats the batch as channels,
  which its convolution library runs far below its matmul rate. Here tap (i, j) of the gradient is
  g^T @ (the input pixels that tap reads), one [C_out, B H' W'] x [B H' W', C_in] matmul per tap.
- Attention backward. On CPU the [..., H, Lq, Lk] tensors, not the small matmuls, are the cost. The weights are
  normalised on the [Lq, dh] output rather than on the [Lq, Lk] tensor, and the backward is the softmax's closed
  form (ds = p (dp - g . out)) instead of autodiff back through the max, the exp and the division.
- 1x1 convolutions as matmuls whose kernel gradient transposes the smaller operand: XLA:CPU feeds its matmul
  one operand transposed in memory, and left to itself may pick the larger one.
On a GPU or TPU these would replace cuDNN's weight-gradient convolutions and fused attention with k^2 matmuls
and materialised score tensors: several times the memory traffic of a one-pass kernel.
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

KERNELS = ('auto', 'xla', 'cpu')
ATTENTION = ('auto', 'xla', 'cudnn')
ITERATIONS = ('unroll', 'scan')
# cuDNN fused attention (jax.nn.dot_product_attention(implementation='cudnn')): half-precision inputs and a
# head dimension that is a multiple of 8, at most 128 (256 on Hopper and newer; 128 holds on every GPU).
_CUDNN_DTYPES = (jnp.bfloat16, jnp.float16)
_CUDNN_MAX_HEAD_DIM = 128


def resolve(kernels: str, platform: str | None = None) -> str:
  """'auto' | 'xla' | 'cpu' -> 'xla' or 'cpu'; 'auto' reads `platform` (default: JAX's default backend)."""
  if kernels not in KERNELS:
    raise ValueError(f'model.kernels must be one of {KERNELS}, got {kernels!r}')
  if kernels != 'auto':
    return kernels
  return 'cpu' if (platform or jax.default_backend()) == 'cpu' else 'xla'


def resolve_attention(attention: str, kernels: str, dtype, head_dim: int, platform: str | None = None) -> str:
  """'auto' | 'xla' | 'cudnn' -> the attention implementation: 'cpu' (with the CPU kernels), 'xla' or 'cudnn'.

  'auto' is the CPU kernels' own attention under `kernels='cpu'` and XLA's everywhere else. cuDNN's fused
  attention is only ever an explicit choice: it needs the XLA kernels, a GPU, a half-precision dtype and a head
  dimension cuDNN takes, and a ValueError naming the field and the value says which is missing. Within the
  network, the attention calls whose shapes cuDNN refuses run XLA's attention instead (`attention`).
  """
  if attention not in ATTENTION:
    raise ValueError(f'model.attention must be one of {ATTENTION}, got {attention!r}')
  if attention != 'cudnn':
    return 'cpu' if kernels == 'cpu' else 'xla'
  platform = platform or jax.default_backend()
  if kernels != 'xla':
    raise ValueError(f"model.attention='cudnn' needs model.kernels='xla', got {kernels!r}")
  if platform != 'gpu':
    raise ValueError(f"model.attention='cudnn' needs a GPU backend, JAX's backend is {platform!r}")
  if jnp.dtype(dtype) not in _CUDNN_DTYPES:
    raise ValueError(f"model.attention='cudnn' needs model.dtype bfloat16 or float16, got {jnp.dtype(dtype)}")
  if head_dim % 8 or head_dim > _CUDNN_MAX_HEAD_DIM:
    raise ValueError(f"model.attention='cudnn': the head dimension model.dim / model.num_heads = {head_dim} "
                     f'must be a multiple of 8 and at most {_CUDNN_MAX_HEAD_DIM}')
  return 'cudnn'


def resolve_iterations(iterations: str) -> bool:
  """'unroll' | 'scan' -> whether the mixer's iterations are scans (model.iterations; docs/model.md says why
  'unroll' is the default on every backend)."""
  if iterations not in ITERATIONS:
    raise ValueError(f'model.iterations must be one of {ITERATIONS}, got {iterations!r}')
  return iterations == 'scan'


# --- Convolutions -------------------------------------------------------------------------------------------

def _xla_conv(x, kernel, stride, padding):
  return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((padding, padding), (padding, padding)),
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'),
                                      preferred_element_type=jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_tap_gradient(x, kernel, stride, padding):
  """`_xla_conv` (float32 output) whose kernel gradient is one matmul per filter tap.

  The input gradient stays XLA's (a transposed convolution, as fast as the forward). Each tap's input pixels
  are a copy the size of the layer's input; XLA's default CPU scheduler keeps all k^2 copies alive at once, its
  memory-optimised one (which `train.step.compiler_options` selects on CPU) one or two.
  """
  return _xla_conv(x, kernel, stride, padding)


def _conv_tap_gradient_fwd(x, kernel, stride, padding):
  return _xla_conv(x, kernel, stride, padding), (x, kernel)


def _conv_tap_gradient_bwd(stride, padding, residuals, grad):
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


_conv_tap_gradient.defvjp(_conv_tap_gradient_fwd, _conv_tap_gradient_bwd)


@jax.custom_vjp
def _matmul_small_transpose(x, kernel):
  """x [..., K] @ kernel [K, N] accumulated and returned in float32; its kernel gradient x^T g transposes
  the smaller of x and g in memory."""
  return _matmul(x, kernel)


def _matmul(x, kernel):
  return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _matmul_small_transpose_fwd(x, kernel):
  return _matmul(x, kernel), (x, kernel)


def _matmul_small_transpose_bwd(residuals, grad):
  x, kernel = residuals
  grad = grad.astype(x.dtype)
  dx = jax.lax.dot_general(grad, kernel, (((grad.ndim - 1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
  rows = (tuple(range(x.ndim - 1)),) * 2
  if kernel.shape[0] <= kernel.shape[1]:   # x^T @ g: x is transposed
    dkernel = jax.lax.dot_general(x, grad, (rows, ((), ())), preferred_element_type=jnp.float32)
  else:                                    # (g^T @ x)^T: g is transposed
    dkernel = jax.lax.dot_general(grad, x, (rows, ((), ())), preferred_element_type=jnp.float32).T
  return dx.astype(x.dtype), dkernel.astype(kernel.dtype)


_matmul_small_transpose.defvjp(_matmul_small_transpose_fwd, _matmul_small_transpose_bwd)


def conv(x, kernel, stride: int, padding: int, kernels: str):
  """NHWC x HWIO convolution with symmetric integer padding, accumulated and returned in float32.

  x: [B, H, W, C_in]; kernel: [k, k, C_in, C_out], both in the compute dtype. kernels: 'xla' or 'cpu'.
  """
  if kernels == 'xla':
    return _xla_conv(x, kernel, stride, padding)
  if kernels != 'cpu':
    raise ValueError(f'unresolved kernels {kernels!r}: call kernels.resolve first')
  if kernel.shape[:2] == (1, 1) and stride == 1 and padding == 0:
    return _matmul_small_transpose(x, kernel[0, 0])
  return _conv_tap_gradient(x, kernel, stride, padding)


# --- Attention ----------------------------------------------------------------------------------------------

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
def _attention_closed_form(q, k, v, key_mask):
  """softmax(q k^T) v over heads-first [..., H, L, dh] inputs (q already scaled), with the closed-form
  softmax backward; rows without keys give 0."""
  return _attention_closed_form_fwd(q, k, v, key_mask)[0]


def _attention_closed_form_fwd(q, k, v, key_mask):
  exp, inverse = _exp_scores(q, k, key_mask)
  if key_mask is not None:
    inverse = inverse * jnp.any(key_mask, axis=-1)[..., None, None, None]
  out = jnp.einsum('...hqk,...hkd->...hqd', exp.astype(v.dtype), v, preferred_element_type=jnp.float32)
  out = (out * inverse).astype(v.dtype)
  return out, (q, k, v, key_mask, out, inverse, exp)


def _attention_closed_form_bwd(residuals, grad):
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


_attention_closed_form.defvjp(_attention_closed_form_fwd, _attention_closed_form_bwd)


def cudnn_takes(lq: int, lk: int, masked: bool) -> bool:
  """Whether cuDNN's fused attention takes these sequence lengths: with a mask (a bias to cuDNN) its training
  kernels need even query and key lengths (jax's cuDNN checks: 'Unsupported sequence length'). SAF's S + 1
  frames are odd at the paper's S = 12, so its attention runs XLA's."""
  return not masked or (lq % 2 == 0 and lk % 2 == 0)


def attention_mask(key_mask, heads: int, lq: int, implementation: str):
  """The boolean mask jax.nn.dot_product_attention gets for key_mask [B, Lk] (None: no mask).

  XLA broadcasts a [B, 1, 1, Lk] mask. cuDNN checks that its bias has the query and key lengths, and its vmap
  rule (the mixer vmaps its blocks) wants every axis, so it gets the whole [B, H, Lq, Lk].
  """
  if key_mask is None:
    return None
  batch, lk = key_mask.shape
  mask = key_mask[:, None, None, :]
  return jnp.broadcast_to(mask, (batch, heads, lq, lk)) if implementation == 'cudnn' else mask


def _fused_attention(q, k, v, key_mask, implementation):
  """jax.nn.dot_product_attention over any leading axes; rows without keys give 0. 'cudnn' falls back to
  'xla' on the lengths cuDNN refuses (`cudnn_takes`)."""
  lead, (lq, heads, head_dim), lk = q.shape[:-3], q.shape[-3:], k.shape[-3]
  if implementation == 'cudnn' and not cudnn_takes(lq, lk, key_mask is not None):
    implementation = 'xla'
  flat = lambda t: t.reshape(-1, *t.shape[-3:])
  if key_mask is not None:
    key_mask = jnp.broadcast_to(key_mask, (*lead, lk)).reshape(-1, lk)   # (B N T S) flattened
  mask = attention_mask(key_mask, heads, lq, implementation)
  out = jax.nn.dot_product_attention(flat(q), flat(k), flat(v), mask=mask, implementation=implementation)
  if key_mask is not None:
    out = out * jnp.any(key_mask, axis=-1)[:, None, None, None].astype(out.dtype)
  return out.reshape(*lead, lq, heads, head_dim)


def attention(q, k, v, key_mask, implementation: str):
  """Multi-head softmax attention in which masked keys get exactly zero weight.

  A query whose keys are all masked (a reference frame with every point occluded) attends to nothing: its
  output is zero, so the residual stream keeps its input, with no NaN in the values or the gradients.

  q: [..., Lq, H, dh]; k, v: [..., Lk, H, dh]; key_mask: [..., Lk] bool (True = may be attended) or None.
  implementation: 'cpu' (the closed-form backward), 'xla' or 'cudnn' (jax.nn.dot_product_attention).
  Returns [..., Lq, H, dh] in v's dtype. Scores and softmax are float32 whatever the compute dtype.
  """
  if implementation in ('xla', 'cudnn'):
    return _fused_attention(q, k, v, key_mask, implementation)
  if implementation != 'cpu':
    raise ValueError(f'unresolved attention implementation {implementation!r}')
  heads_first = lambda t: jnp.swapaxes(t, -2, -3)
  q = q * jnp.asarray(1 / math.sqrt(q.shape[-1]), q.dtype)
  return heads_first(_attention_closed_form(heads_first(q), heads_first(k), heads_first(v), key_mask))

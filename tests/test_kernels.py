"""The two kernel paths of mixri_jax/model/kernels.py: each operation against autodiff, the whole model's
outputs and gradients on both paths, and that the path a config names is the one that runs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mixri_jax.config import load_config
from mixri_jax.evaluate.network import init_params
from mixri_jax.losses import mixri_loss
from mixri_jax.model import MixRI, kernels
from random_batch import random_batch

INPUTS = ('query', 'refs', 'ref_uv', 'ref_occ')
ITERATIONS = ('scan', 'unroll')
TWO_OF_EACH = {'model.mixer_iters': 2, 'model.sap_iters': 2, 'model.saf_iters': 2, 'model.marq_iters': 2}

pytestmark = pytest.mark.usefixtures('fast_compiles')  # compile-bound (tests/conftest.py)


def _reference_attention(q, k, v, mask):
  logits = jnp.einsum('...qhd,...khd->...hqk', q, k) / np.sqrt(q.shape[-1])
  weights = jax.nn.softmax(jnp.where(mask[..., None, None, :], logits, jnp.finfo(jnp.float32).min), axis=-1)
  return jnp.einsum('...hqk,...khd->...qhd', weights, v) * jnp.any(mask, -1)[..., None, None, None]


@pytest.mark.parametrize('implementation', ['cpu', 'xla'])
def test_fully_masked_attention_rows_give_zeros_and_finite_gradients(implementation):
  rng = np.random.default_rng(0)
  q, k, v = (jnp.asarray(rng.normal(size=(3, 5, 2, 4)), jnp.float32) for _ in range(3))
  mask = jnp.array([[True] * 5, [False] * 5, [True, False, False, True, False]])
  attend = lambda q, k, v: kernels.attention(q, k, v, mask, implementation)
  out = attend(q, k, v)
  np.testing.assert_array_equal(out[1], 0.0)
  grads = jax.grad(lambda q, k, v: jnp.sum(attend(q, k, v) ** 2), argnums=(0, 1, 2))(q, k, v)
  assert all(np.all(np.isfinite(g)) for g in grads)
  # Masked keys have exactly zero weight: their values never reach the output.
  v_changed = v.at[2, 1].set(1e6).at[2, 4].set(-1e6)
  np.testing.assert_array_equal(attend(q, k, v_changed)[2], out[2])


@pytest.mark.parametrize('implementation', ['cpu', 'xla'])
def test_masked_attention_and_its_gradients_match_autodiff_of_softmax(implementation):
  rng = np.random.default_rng(1)
  q, k, v = (jnp.asarray(rng.normal(size=(2, 3, 6, 2, 4)), jnp.float32) for _ in range(3))  # two lead axes
  mask = jnp.asarray(rng.uniform(size=(2, 3, 6)) < 0.6).at[1, 1].set(False)
  cotangent = jnp.asarray(rng.normal(size=q.shape), jnp.float32)
  out, pullback = jax.vjp(lambda q, k, v: kernels.attention(q, k, v, mask, implementation), q, k, v)
  want_out, want_pullback = jax.vjp(lambda q, k, v: _reference_attention(q, k, v, mask), q, k, v)
  np.testing.assert_allclose(out, want_out, atol=1e-6)
  for got, want in zip(pullback(cotangent), want_pullback(cotangent)):
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize('path', ['cpu', 'xla'])
@pytest.mark.parametrize('size, stride, padding', [(3, 1, 1), (4, 2, 1), (3, 2, 1), (1, 1, 0), (6, 2, 2)])
def test_convolution_and_its_gradients_match_xla_autodiff(path, size, stride, padding):
  rng = np.random.default_rng(size * 10 + stride)
  x = jnp.asarray(rng.normal(size=(2, 9, 9, 5)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(size, size, 5, 7)), jnp.float32)
  plain = lambda x, kernel: jax.lax.conv_general_dilated(
      x, kernel, (stride, stride), ((padding, padding),) * 2, dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  out, pullback = jax.vjp(lambda x, kernel: kernels.conv(x, kernel, stride, padding, path), x, kernel)
  want_out, want_pullback = jax.vjp(plain, x, kernel)
  np.testing.assert_allclose(out, want_out, rtol=1e-5, atol=1e-5)
  cotangent = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
  for got, want in zip(pullback(cotangent), want_pullback(cotangent)):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize('features', [3, 12])  # fewer and more outputs than inputs: both transposes
def test_cpu_pointwise_convolution_gradients_match_autodiff(features):
  rng = np.random.default_rng(features)
  x = jnp.asarray(rng.normal(size=(2, 4, 4, 6)), jnp.float32)
  kernel = jnp.asarray(rng.normal(size=(1, 1, 6, features)), jnp.float32)
  out, pullback = jax.vjp(lambda x, kernel: kernels.conv(x, kernel, 1, 0, 'cpu'), x, kernel)
  want_out, want_pullback = jax.vjp(lambda x, kernel: x @ kernel[0, 0], x, kernel)
  np.testing.assert_allclose(out, want_out, rtol=1e-5, atol=1e-5)
  cotangent = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
  for got, want in zip(pullback(cotangent), want_pullback(cotangent)):
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_auto_picks_the_cpu_kernels_on_cpu_only():
  assert kernels.resolve('auto', 'cpu') == 'cpu'
  assert kernels.resolve('auto', 'gpu') == kernels.resolve('auto', 'tpu') == 'xla'
  assert kernels.resolve('cpu', 'gpu') == 'cpu' and kernels.resolve('xla', 'cpu') == 'xla'
  # 'auto' attention is the kernels' own, never cuDNN's: that one is chosen explicitly.
  for platform in ('gpu', 'tpu', 'cpu'):
    assert kernels.resolve_attention('auto', 'xla', jnp.bfloat16, 32, platform) == 'xla'
    assert kernels.resolve_attention('xla', 'xla', jnp.bfloat16, 32, platform) == 'xla'
  assert kernels.resolve_attention('auto', 'cpu', jnp.float32, 32, 'cpu') == 'cpu'
  assert kernels.resolve_attention('cudnn', 'xla', jnp.bfloat16, 32, 'gpu') == 'cudnn'
  assert kernels.resolve_attention('cudnn', 'xla', jnp.float16, 128, 'gpu') == 'cudnn'
  assert kernels.resolve_iterations('scan') and not kernels.resolve_iterations('unroll')


@pytest.mark.parametrize('kernel_path, dtype, head_dim, platform, named', [
    ('xla', jnp.bfloat16, 32, 'cpu', 'GPU backend'), ('xla', jnp.bfloat16, 32, 'tpu', 'GPU backend'),
    ('cpu', jnp.bfloat16, 32, 'gpu', "model.kernels='xla'"), ('xla', jnp.float32, 32, 'gpu', 'model.dtype'),
    ('xla', jnp.bfloat16, 12, 'gpu', 'head dimension'), ('xla', jnp.bfloat16, 256, 'gpu', 'head dimension')])
def test_cudnn_attention_where_cudnn_cannot_run_is_a_one_line_error_naming_the_field(kernel_path, dtype, head_dim,
                                                                                      platform, named):
  with pytest.raises(ValueError, match=named) as error:
    kernels.resolve_attention('cudnn', kernel_path, dtype, head_dim, platform)
  assert 'model.' in str(error.value) and '\n' not in str(error.value)
  if named == 'head dimension':
    assert str(head_dim) in str(error.value)


def test_cudnn_attention_asked_for_on_this_cpu_backend_stops_the_model_at_init():
  config = load_config('configs/tiny.py', {'model.kernels': 'xla', 'model.attention': 'cudnn',
                                           'model.dtype': 'bfloat16'})
  batch = random_batch(config, batch_size=1)
  with pytest.raises(ValueError, match="model.attention='cudnn' needs a GPU backend"):
    jax.eval_shape(MixRI(config.model).init, jax.random.key(0), *[batch[k] for k in INPUTS])


def test_cudnn_gets_masks_of_the_query_and_key_lengths_and_xla_the_broadcast_one():
  key_mask = jnp.asarray(np.random.default_rng(0).uniform(size=(6, 10)) < 0.5)
  full = kernels.attention_mask(key_mask, 4, 3, 'cudnn')
  assert full.shape == (6, 4, 3, 10)    # [B, H, Lq, Lk]: cuDNN's bias check and its vmap rule
  np.testing.assert_array_equal(full, np.broadcast_to(np.asarray(key_mask)[:, None, None], (6, 4, 3, 10)))
  assert kernels.attention_mask(key_mask, 4, 3, 'xla').shape == (6, 1, 1, 10)
  assert kernels.attention_mask(None, 4, 3, 'cudnn') is None


def test_cudnn_falls_back_to_xla_on_the_odd_lengths_it_refuses_with_a_mask(monkeypatch):
  # SAF attends over S + 1 frames: 13 at the paper's S = 12, which cuDNN refuses with a mask in training.
  assert not kernels.cudnn_takes(13, 13, masked=True)
  assert kernels.cudnn_takes(13, 13, masked=False) and kernels.cudnn_takes(240, 784, masked=True)
  calls = []
  monkeypatch.setattr(jax.nn, 'dot_product_attention',
                      lambda q, k, v, mask, implementation: calls.append((implementation, mask.shape)) or q)
  q = jnp.zeros((2, 13, 4, 8), jnp.bfloat16)
  mask = jnp.ones((2, 13), bool)
  kernels.attention(q, q, q, mask, 'cudnn')
  kernels.attention(q[:, :12], q[:, :12], q[:, :12], mask[:, :12], 'cudnn')
  assert calls == [('xla', (2, 1, 1, 13)), ('cudnn', (2, 4, 12, 12))]


@pytest.mark.slow  # compiles the model and its gradients twice
def test_the_scanned_mixer_initialises_with_the_unrolled_parameter_tree_and_its_train_step_runs():
  # Parameters created inside the mixer's nested scans leak tracers on flax 0.12.9 and newer: init unrolls.
  # Two outer iterations, each scanning every module: the nesting that leaked. The unrolled side is the XLA path
  # of the kernel-path test below, whose compiled program it then loads from the compilation cache.
  overrides = {'model.kernels': 'xla', **TWO_OF_EACH}
  configs = {it: load_config('configs/tiny.py', {**overrides, 'model.iterations': it}) for it in ITERATIONS}
  batch = _hard_batch(configs['scan'])
  inputs = [batch[k] for k in INPUTS]
  shapes = lambda tree: jax.tree.map(lambda leaf: (leaf.shape, leaf.dtype), tree)
  abstract = {it: jax.eval_shape(MixRI(config.model).init, jax.random.key(0), *inputs)['params']
              for it, config in configs.items()}
  assert shapes(abstract['scan']) == shapes(abstract['unroll'])
  params = init_params(configs['unroll'])
  (loss_scan, _), grads_scan = _loss_and_grads(configs['scan'], params, batch)
  (loss_unroll, _), grads_unroll = _loss_and_grads(configs['unroll'], params, batch)
  np.testing.assert_allclose(loss_scan, loss_unroll, rtol=1e-5)
  assert shapes(grads_scan) == shapes(params)
  scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(grads_unroll))
  for got, want in zip(jax.tree.leaves(grads_scan), jax.tree.leaves(grads_unroll)):
    np.testing.assert_allclose(got, want, atol=1e-5 * scale)


@pytest.mark.parametrize('field, value', [('model.kernels', 'cuda'), ('model.attention', 'flash'),
                                          ('model.iterations', 'loop')])
def test_unknown_kernel_names_are_one_line_errors_naming_the_field(field, value):
  config = load_config('configs/tiny.py', {field: value})
  batch = random_batch(config, batch_size=1)
  with pytest.raises(ValueError, match=field):
    jax.eval_shape(MixRI(config.model).init, jax.random.key(0), *[batch[k] for k in INPUTS])


def _hard_batch(config):
  """A tiny batch in which reference frame 0 of sample 0 has every point occluded (a fully masked SAP row)
  and point 0 of sample 1 is occluded in every reference (a fully masked key of MARQ)."""
  batch = random_batch(config, batch_size=2)
  ref_occ = np.array(batch['ref_occ'])
  ref_occ[0, 0] = 1.0
  ref_occ[1, :, 0] = 1.0
  return dict(batch, ref_occ=ref_occ)


def _loss_and_grads(config, params, batch):
  model = MixRI(config.model)

  def loss(params):
    outputs = model.apply({'params': params}, *[batch[k] for k in INPUTS])
    return mixri_loss(outputs, batch, config.loss, config.image_size)[0], outputs

  return jax.jit(jax.value_and_grad(loss, has_aux=True))(params)


@pytest.mark.slow  # compiles the model and its gradients twice
def test_whole_model_outputs_and_gradients_agree_between_the_kernel_paths():
  # Two iterations of every module, so that the shared weights and the scans are exercised too.
  configs = {path: load_config('configs/tiny.py', {**TWO_OF_EACH, 'model.kernels': path}) for path in ('cpu', 'xla')}
  batch = _hard_batch(configs['cpu'])
  params = init_params(configs['cpu'])
  (loss_cpu, out_cpu), grads_cpu = _loss_and_grads(configs['cpu'], params, batch)
  (loss_xla, out_xla), grads_xla = _loss_and_grads(configs['xla'], params, batch)
  assert np.isfinite(loss_cpu)
  np.testing.assert_allclose(loss_xla, loss_cpu, rtol=1e-5)
  for key in ('heatmap', 'occ_logit'):
    np.testing.assert_allclose(out_xla[key], out_cpu[key], atol=1e-4)
  scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(grads_cpu))
  for (path, got), want in zip(jax.tree_util.tree_leaves_with_path(grads_xla), jax.tree.leaves(grads_cpu)):
    assert np.all(np.isfinite(got)), path
    np.testing.assert_allclose(got, want, atol=1e-4 * scale, err_msg=jax.tree_util.keystr(path))


def _primitive_counts(jaxpr, counts=None):
  """{primitive name: number of equations}, through every sub-jaxpr (scans, custom VJPs, remat)."""
  counts = {} if counts is None else counts
  for eqn in jaxpr.eqns:
    counts[eqn.primitive.name] = counts.get(eqn.primitive.name, 0) + 1
    for param in eqn.params.values():
      for sub in (param if isinstance(param, (list, tuple)) else [param]):
        inner = getattr(sub, 'jaxpr', sub)
        if hasattr(inner, 'eqns'):
          _primitive_counts(inner, counts)
  return counts


@pytest.mark.parametrize('path', ['cpu', 'xla', 'auto'])
def test_the_configured_kernel_path_is_the_one_that_runs(path, monkeypatch):
  config = load_config('configs/tiny.py', {'model.kernels': path})
  batch = random_batch(config, batch_size=1)
  fused_calls = []
  real = jax.nn.dot_product_attention
  monkeypatch.setattr(jax.nn, 'dot_product_attention',
                      lambda *args, **kwargs: fused_calls.append(kwargs['implementation']) or real(*args, **kwargs))
  model = MixRI(config.model)
  params = jax.eval_shape(model.init, jax.random.key(0), *[batch[k] for k in INPUTS])['params']
  loss = lambda p: jnp.sum(model.apply({'params': p}, *[batch[k] for k in INPUTS])['heatmap'])
  forward = _primitive_counts(jax.make_jaxpr(loss)(params).jaxpr)
  custom = forward.get('custom_vjp_call', 0) + forward.get('custom_vjp_call_jaxpr', 0)
  counts = _primitive_counts(jax.make_jaxpr(jax.grad(loss))(params).jaxpr)
  if kernels.resolve(path) == 'cpu':   # 'auto' on this CPU backend
    # One custom VJP per encoder convolution and per attention: the tuned kernels are all in place.
    assert custom >= 10 and not fused_calls
  else:
    assert custom == 0
    assert fused_calls and set(fused_calls) == {'xla'}          # float32 on CPU: XLA's attention
    # Autodiff of the convolutions: the kernel gradients are convolutions too (forward + 2 per layer).
    assert counts['conv_general_dilated'] >= 3 * 10

"""The MixRI network (mixri_jax/model): size, equivariance, masking, compile-once, tiny forward + loss (the
learning test, a fixed batch fitted by the train step, is in test_train_learns.py)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mixri_jax import summary
from mixri_jax.config import load_config
from mixri_jax.evaluate.network import init_params
from mixri_jax.losses import mixri_loss
from mixri_jax.model import MixRI
from mixri_jax.model.attention import TransformerBlock
from mixri_jax.model.encoder import Encoder
from mixri_jax.model.equivariant import rotated_filters
from mixri_jax.model.mixer import Marq, Mixer
from random_batch import random_batch

INPUTS = ('query', 'refs', 'ref_uv', 'ref_occ')


pytestmark = pytest.mark.usefixtures('fast_compiles')  # compile-bound (tests/conftest.py)


@pytest.fixture(scope='module')
def tiny():
  """The tiny config, its parameters, a batch and one jitted forward + loss."""
  config = load_config('configs/tiny.py')
  batch = random_batch(config, batch_size=2)
  model = MixRI(config.model)

  @jax.jit
  def evaluate(params, batch):
    outputs = model.apply({'params': params}, *[batch[k] for k in INPUTS])
    loss, metrics = mixri_loss(outputs, batch, config.loss, config.image_size, config.model.softargmax_temperature)
    return outputs, loss, metrics

  return config, model, init_params(config), batch, evaluate


def test_parameter_count_at_the_paper_config():
  params = summary.param_shapes(load_config('configs/paper.py'))   # eval_shape: nothing compiles
  total = summary.count(params)
  assert abs(total - 5.3e6) <= 0.1 * 5.3e6                        # paper Table 1: 5.3 M
  assert total == 5_090_674
  per_module = summary.params_per_module(params, depth=1)
  # Six pre-norm blocks of 789,760 (SAP, SAF, four in MARQ), two context LayerNorms, the fused token.
  assert per_module['mixer'] == 6 * 789_760 + 2 * 512 + 256
  assert per_module['encoder'] == 344_320


def test_parameter_count_at_the_tiny_config():
  assert summary.count(summary.param_shapes(load_config('configs/tiny.py'))) == 55_494


def test_forward_and_loss_at_the_tiny_config(tiny):
  config, _, params, batch, evaluate = tiny
  outputs, loss, metrics = evaluate(params, batch)
  cells = config.image_size // 8
  assert outputs['uv'].shape == (2, config.data.num_points, 2) and outputs['uv'].dtype == jnp.float32
  assert outputs['occ_logit'].shape == (2, config.data.num_points)
  assert outputs['heatmap'].shape == (2, config.data.num_points, cells, cells)
  # The soft-argmax returns a weighted mean of cell centres: inside [3.5, size - 4.5] crop pixels.
  assert np.all((outputs['uv'] >= 3.5) & (outputs['uv'] <= config.image_size - 4.5))
  assert np.isfinite(float(loss)) and set(metrics) >= {'loss', 'loss_occ', 'loss_loc'}


def test_forward_and_loss_compile_once_per_shape(tiny):
  config, _, params, _, evaluate = tiny
  for seed in (1, 2, 3):
    jax.block_until_ready(evaluate(params, random_batch(config, batch_size=2, seed=seed)))
  assert evaluate._cache_size() == 1


def test_tokens_of_occluded_points_and_frames_do_not_change_the_outputs(tiny):
  config, _, params, batch, evaluate = tiny
  batch = dict(batch)
  batch['ref_occ'] = batch['ref_occ'].copy()
  batch['ref_occ'][0, 2] = 1.0                       # reference 2 of sample 0 sees no point at all
  rng = np.random.default_rng(7)
  changed = dict(batch)
  occluded = batch['ref_occ'][..., None] > 0
  changed['ref_uv'] = np.where(occluded, rng.uniform(0, config.image_size - 1, batch['ref_uv'].shape),
                               batch['ref_uv']).astype(np.float32)
  changed['refs'] = batch['refs'].copy()
  changed['refs'][0, 2] = rng.integers(0, 256, changed['refs'][0, 2].shape, dtype=np.uint8)
  before, after = evaluate(params, batch)[0], evaluate(params, changed)[0]
  for key in before:
    assert np.all(np.isfinite(before[key]))
    np.testing.assert_allclose(after[key], before[key], atol=1e-6, err_msg=key)
  # Sanity: changing a visible token does change them.
  moved = dict(batch, ref_uv=np.where(occluded, batch['ref_uv'], batch['ref_uv'][..., ::-1]))
  assert np.abs(evaluate(params, moved)[0]['heatmap'] - before['heatmap']).max() > 1e-3


def _rotation_error(encode, turns=1):
  """max |f(rot90^turns I) - rot90^turns f(I)| / max |f(I)| for an encoder f on two 64 x 64 images."""
  images = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
  features = encode(images)
  rotated = encode(np.rot90(images, turns, axes=(1, 2)).copy())
  expected = jnp.rot90(features, turns, axes=(1, 2))
  return float(jnp.max(jnp.abs(rotated - expected)) / jnp.max(jnp.abs(features)))


def _tiny_encoder(rotations):
  """The tiny config's encoder with C_n = `rotations`, initialised, as a jitted function of images."""
  model = load_config('configs/tiny.py', {'model.rotations': rotations}).model
  encoder = Encoder(model.dim, rotations, model.stem_fields, tuple(model.stage_fields),
                    tuple(model.stage_strides), model.blocks_per_stage)
  params = jax.jit(encoder.init)(jax.random.key(0), np.zeros((1, 64, 64, 3), np.uint8))
  return jax.jit(lambda images: encoder.apply(params, images))


def test_c4_encoder_is_rotation_invariant_to_float32_rounding(tiny):
  config, model, params, _, _ = tiny
  assert config.model.rotations == 4
  encode = jax.jit(lambda images: model.apply({'params': params}, images, method=MixRI.encode))
  assert encode(np.zeros((1, 64, 64, 3), np.uint8)).shape == (1, 8, 8, config.model.dim)
  for turns in (1, 2, 3):
    assert _rotation_error(encode, turns) < 1e-4


def test_c8_encoder_is_exact_for_90_degrees():
  # C8's orientation r uses rot90^(r // 2) of one of two base filters: the C4 subgroup acts exactly, so a
  # 90 degree rotation of the image only reorders float32 sums, as for C4 (observed ~1e-6).
  assert _rotation_error(_tiny_encoder(8)) < 1e-4


def test_plain_convolutions_are_not_rotation_invariant():
  # The control: the same check detects an encoder without equivariance (rotations = 0), error ~0.9.
  assert _rotation_error(_tiny_encoder(0)) > 0.1


def test_c8_filter_bank_45_degree_steps():
  kernel = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3, 2, 5)), jnp.float32)
  bank = rotated_filters(kernel, 8)
  for r in range(6):
    np.testing.assert_array_equal(bank[r + 2], jnp.rot90(bank[r], axes=(0, 1)))
  # The 45 degree step is a bilinear resampling of the k x k grid: for a smooth filter it matches the
  # continuous rotation to about 20% (0.19 at k = 3 and k = 6, the stem); corner taps rotate out of the
  # grid. This, not float rounding, bounds C8's equivariance to 45 degree rotations.
  for size in (3, 6):
    centre = (size - 1) / 2
    y, x = np.mgrid[0:size, 0:size] - centre

    def blob(theta):
      c, s = np.cos(theta), np.sin(theta)
      u, v = c * x - s * y, s * x + c * y
      return np.exp(-(u - 0.3 * centre) ** 2 / (2 * (0.2 * size) ** 2) - v ** 2 / (2 * (0.12 * size) ** 2))

    rotated = rotated_filters(jnp.asarray(blob(0.0), jnp.float32)[:, :, None], 8)[1, :, :, 0]
    assert np.linalg.norm(rotated - blob(np.pi / 4)) / np.linalg.norm(blob(0.0)) < 0.25


def test_bfloat16_compute_keeps_float32_params_and_outputs(tiny):
  config, _, params, batch, evaluate = tiny
  bf16 = load_config('configs/tiny.py', {'model.dtype': 'bfloat16'})
  model = MixRI(bf16.model)
  assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(summary.param_shapes(bf16)))
  outputs = jax.jit(model.apply)({'params': params}, *[batch[k] for k in INPUTS])
  reference = evaluate(params, batch)[0]
  assert all(value.dtype == jnp.float32 for value in outputs.values())
  # Same parameters, bfloat16 arithmetic: the similarity maps agree to bfloat16's ~3 significant digits.
  np.testing.assert_allclose(outputs['heatmap'], reference['heatmap'], atol=0.1)


def _mixer_inputs(config, batch_size=2, seed=0):
  rng = np.random.default_rng(seed)
  refs, points, dim, cells = config.data.num_refs, config.data.num_points, config.model.dim, (config.image_size // 8) ** 2
  tokens = jnp.asarray(rng.normal(size=(batch_size, refs, points, dim)), jnp.float32)
  visible = jnp.asarray(rng.uniform(size=(batch_size, refs, points)) < 0.7).at[0, 0].set(False)
  query = jnp.asarray(rng.normal(size=(batch_size, cells, dim)), jnp.float32)
  return tokens, visible, query


def _mixer(model_config):
  c = model_config
  return Mixer(c.num_heads, c.mlp_ratio, c.mixer_iters, c.sap_iters, c.saf_iters, c.marq_iters, scan=True)


@pytest.mark.slow  # compiles the mixer at several iteration counts
def test_mixer_iterations_are_n0_x_n_i_applications_of_each_modules_shared_weights():
  """The scanned mixer against a Python loop over the paper's eq. 5, built from the blocks' own parameters."""
  config = load_config('configs/tiny.py', {'model.mixer_iters': 2, 'model.sap_iters': 2, 'model.saf_iters': 3,
                                           'model.marq_iters': 2, 'model.kernels': 'xla'})
  c = config.model
  tokens, visible, query = _mixer_inputs(config)
  params = jax.jit(_mixer(c).init)(jax.random.key(0), tokens, visible, query)['params']
  block = TransformerBlock(c.num_heads, c.mlp_ratio)
  apply_block = lambda name, axis: jax.vmap(lambda x, m: block.apply({'params': params[name]}, x, m),
                                            in_axes=axis, out_axes=axis)
  marq = Marq(c.num_heads, c.mlp_ratio)
  fused = jnp.broadcast_to(params['fused_token'], (tokens.shape[0], tokens.shape[2], c.dim))
  frame_mask = jnp.concatenate([jnp.ones_like(visible[:, :1]), visible], axis=1)
  want_tokens, want_query = tokens, query
  for _ in range(c.mixer_iters):
    for _ in range(c.sap_iters):
      want_tokens = apply_block('sap', 1)(want_tokens, visible)
    for _ in range(c.saf_iters):
      frames = apply_block('saf', 2)(jnp.concatenate([fused[:, None], want_tokens], axis=1), frame_mask)
      fused, want_tokens = frames[:, 0], frames[:, 1:]
    for _ in range(c.marq_iters):
      fused, want_query = marq.apply({'params': params['marq']}, fused, want_query, jnp.any(visible, axis=1))
  got_fused, got_query = jax.jit(_mixer(c).apply)({'params': params}, tokens, visible, query)
  np.testing.assert_allclose(got_fused, fused, rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(got_query, want_query, rtol=1e-5, atol=1e-4)


@pytest.mark.slow  # traces the network at several iteration counts
def test_scanned_iterations_keep_the_traced_model_the_same_size_whatever_n0_to_n3():
  """Weights shared across iterations are scans: the program holds each block once, whatever n0..n3 are."""
  def traced_lines(iterations, mode):
    config = load_config('configs/tiny.py', {'model.mixer_iters': iterations + 1, 'model.sap_iters': iterations,
                                             'model.saf_iters': iterations, 'model.marq_iters': iterations,
                                             'model.iterations': mode})
    batch = random_batch(config, batch_size=1)
    model = MixRI(config.model)
    params = jax.eval_shape(model.init, jax.random.key(0), *[batch[k] for k in INPUTS])['params']
    loss = lambda p: jnp.sum(model.apply({'params': p}, *[batch[k] for k in INPUTS])['heatmap'])
    return len(str(jax.make_jaxpr(jax.grad(loss))(params)).splitlines())

  assert traced_lines(1, 'scan') == traced_lines(3, 'scan')
  assert traced_lines(3, 'unroll') > 2 * traced_lines(1, 'unroll')


@pytest.mark.slow  # compiles the network twice
def test_remat_changes_neither_the_outputs_nor_the_gradients(tiny):
  config, _, params, batch, _ = tiny
  remat_config = load_config('configs/tiny.py', {'model.remat': True})

  def loss_and_grads(model_config):
    model = MixRI(model_config)
    loss = lambda p: jnp.sum(model.apply({'params': p}, *[batch[k] for k in INPUTS])['heatmap'] ** 2)
    remat_calls = str(jax.make_jaxpr(jax.grad(loss))(params)).count('remat')
    assert (remat_calls > 0) == model_config.remat, remat_calls
    return jax.jit(jax.value_and_grad(loss))(params)

  want_loss, want_grads = loss_and_grads(config.model)
  got_loss, got_grads = loss_and_grads(remat_config.model)
  np.testing.assert_allclose(got_loss, want_loss, rtol=1e-6)
  # Recomputation reorders float32 sums: the differences scale with the gradients' own size.
  scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(want_grads))
  for got, want in zip(jax.tree.leaves(got_grads), jax.tree.leaves(want_grads)):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * scale)


def test_the_query_position_encoding_switch_keeps_the_params_and_changes_the_outputs(tiny):
  config, _, params, batch, _ = tiny
  off = load_config('configs/tiny.py', {'model.query_position_encoding': False})
  inputs = [batch[k] for k in INPUTS]
  abstract = jax.eval_shape(MixRI(off.model).init, jax.random.key(0), *inputs)['params']
  assert jax.tree.map(jnp.shape, abstract) == jax.tree.map(jnp.shape, params)
  on_out = jax.jit(MixRI(config.model).apply)({'params': params}, *inputs)
  off_out = jax.jit(MixRI(off.model).apply)({'params': params}, *inputs)
  assert np.abs(np.asarray(on_out['heatmap']) - np.asarray(off_out['heatmap'])).max() > 1e-4

"""The training loss (mixri_jax/losses.py, paper 3.5)."""
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from mixri_jax.losses import huber, location_loss, mixri_loss, occlusion_loss

LOSS = ml_collections.ConfigDict({'loc_weight': 100.0, 'huber_delta': 0.0357})


def _batch_and_outputs(seed=0, points=50, size=224):
  rng = np.random.default_rng(seed)
  occ = (rng.uniform(size=(2, points)) < 0.3).astype(np.float32)
  uv = rng.uniform(0, size - 1, (2, points, 2)).astype(np.float32)
  uv[occ > 0] = -1.0
  batch = {'query_uv': jnp.asarray(uv), 'query_occ': jnp.asarray(occ)}
  outputs = {'uv': jnp.asarray(rng.uniform(0, size - 1, (2, points, 2)), jnp.float32),
             'occ_logit': jnp.asarray(rng.normal(size=(2, points)), jnp.float32)}
  return batch, outputs


def test_huber_matches_optax():
  error = jnp.linspace(-0.2, 0.2, 41)
  np.testing.assert_allclose(huber(error, 0.0357), optax.huber_loss(error, delta=0.0357), rtol=1e-6)


def test_perfect_prediction_has_near_zero_loss():
  batch, _ = _batch_and_outputs()
  outputs = {'uv': batch['query_uv'], 'occ_logit': 30.0 * (2 * batch['query_occ'] - 1)}
  loss, metrics = mixri_loss(outputs, batch, LOSS, 224)
  assert float(loss) < 1e-6 and float(metrics['uv_error_px']) == 0.0
  assert float(metrics['occ_accuracy']) == 1.0


def test_total_is_bce_plus_lambda_huber_averaged_over_all_points():
  batch, outputs = _batch_and_outputs()
  loss, metrics = mixri_loss(outputs, batch, LOSS, 224)
  assert set(metrics) >= {'loss', 'loss_occ', 'loss_loc'}
  np.testing.assert_allclose(loss, metrics['loss_occ'] + 100.0 * metrics['loss_loc'], rtol=1e-6)
  # By hand: coordinates to [-1, 1] over [-0.5, 223.5], Huber per coordinate, mean over x and y, zero for
  # occluded points, then the mean over all 2 x 50 points; BCE with logits averaged the same way.
  pred = (2 * np.asarray(outputs['uv']) + 1) / 224 - 1
  gt = (2 * np.asarray(batch['query_uv']) + 1) / 224 - 1
  err = np.abs(pred - gt)
  per_coord = np.where(err <= 0.0357, 0.5 * err ** 2, 0.0357 * (err - 0.0357 / 2))
  visible = np.asarray(batch['query_occ']) == 0
  np.testing.assert_allclose(metrics['loss_loc'], np.mean(per_coord.mean(-1) * visible), rtol=1e-5)
  logits, occ = np.asarray(outputs['occ_logit'], np.float64), np.asarray(batch['query_occ'])
  bce = np.maximum(logits, 0) - logits * occ + np.log1p(np.exp(-np.abs(logits)))
  np.testing.assert_allclose(metrics['loss_occ'], bce.mean(), rtol=1e-5)


def test_occluded_points_carry_no_location_loss():
  batch, outputs = _batch_and_outputs()
  occluded = batch['query_occ'][..., None] > 0
  moved = dict(outputs, uv=jnp.where(occluded, outputs['uv'] + 57.0, outputs['uv']))
  np.testing.assert_array_equal(mixri_loss(moved, batch, LOSS, 224)[0], mixri_loss(outputs, batch, LOSS, 224)[0])


def test_four_pixels_is_the_huber_knee_at_224():
  gt = jnp.full((1, 1, 2), 100.0)
  visible = jnp.zeros((1, 1))
  at_knee = location_loss(gt + jnp.array([4.0, 0.0]), gt, visible, 224, 0.0357)
  # 4 px in x, 0 in y: 0.5 * delta^2 / 2 (mean over the two coordinates), up to the 4/224*2 rounding of delta.
  np.testing.assert_allclose(at_knee, 0.5 * 0.0357 ** 2 / 2, rtol=2e-3)
  assert occlusion_loss(jnp.zeros((1,)), jnp.ones((1,))).shape == (1,)

"""The training loss (mixri_jax/losses.py, paper 3.5)."""
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from mixri_jax.losses import heatmap_loss, huber, location_loss, mixri_loss, occlusion_loss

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


def test_heatmap_loss_is_cross_entropy_against_the_bilinear_cell_target():
  rng = np.random.default_rng(3)
  heatmap = rng.normal(size=(1, 2, 4, 5)).astype(np.float32)
  # Point 0 sits between cells (x 1.25, y 2.5) at stride 8 (cell j's centre is pixel 8j + 3.5); point 1 is occluded.
  uv = np.array([[[8 * 1.25 + 3.5, 8 * 2.5 + 3.5], [-1.0, -1.0]]], np.float32)
  occ = np.array([[0.0, 1.0]], np.float32)
  loss = np.asarray(heatmap_loss(jnp.asarray(heatmap), jnp.asarray(uv), jnp.asarray(occ), 40, 3.0))
  logits = 3.0 * heatmap[0, 0].astype(np.float64)
  log_probs = logits - np.log(np.exp(logits).sum())
  target = {(2, 1): 0.75 * 0.5, (2, 2): 0.25 * 0.5, (3, 1): 0.75 * 0.5, (3, 2): 0.25 * 0.5}  # (row, column)
  expected = -sum(weight * log_probs[cell] for cell, weight in target.items())
  np.testing.assert_allclose(loss[0, 0], expected, rtol=1e-5)
  assert loss[0, 1] == 0.0


def test_heatmap_term_is_added_only_when_weighted():
  batch, outputs = _batch_and_outputs(size=64)
  outputs['heatmap'] = jnp.asarray(np.random.default_rng(1).normal(size=(2, 50, 8, 8)), jnp.float32)
  weighted = ml_collections.ConfigDict(dict(LOSS.to_dict(), heatmap_weight=0.5))
  loss, metrics = mixri_loss(outputs, batch, weighted, 64, 20.0)
  np.testing.assert_allclose(loss, metrics['loss_occ'] + 100.0 * metrics['loss_loc'] + 0.5 * metrics['loss_heat'],
                             rtol=1e-6)
  assert 'loss_heat' not in mixri_loss(outputs, batch, LOSS, 64)[1]

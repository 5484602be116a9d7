"""Small pieces of the evaluation: padded batches, MixRI+ neighbours, box matching, the crop, the PnP score."""
import types

import jax.numpy as jnp
import numpy as np
import pytest

from mixri_jax.datasets import references
from mixri_jax.config import load_config
from mixri_jax.datasets.formats import bop
from mixri_jax.evaluate import batching, detections, methods
from mixri_jax.geometry import camera, rotations
from mixri_jax.geometry.crops import crop_query
from mixri_jax.geometry.icosphere import icosphere


def test_batch_plan_pads_to_the_configured_sizes():
  assert batching.batch_plan(1, (1, 4, 16)) == [(1, 1)]
  assert batching.batch_plan(3, (1, 4, 16)) == [(3, 4)]
  assert batching.batch_plan(21, (1, 4, 16)) == [(16, 16), (5, 16)]
  assert batching.batch_plan(0, (1, 4)) == []


def test_padded_jit_gives_each_item_its_own_result_and_compiles_once_per_size():
  traced = []

  def fn(scale, x):
    traced.append(x.shape)
    return {'y': x * scale}

  apply = batching.PaddedJit(fn, jnp.float32(2.0), (2, 4))
  for count in (1, 3, 4, 6, 2):
    x = np.arange(count * 3, dtype=np.float32).reshape(count, 3)
    np.testing.assert_array_equal(apply(x)['y'], 2 * x)
  assert sorted(traced) == [(2, 3), (4, 3)]


def test_neighbour_views_start_at_the_anchor_and_are_closest_out_of_plane():
  directions = icosphere(2)[0]
  T = np.stack([rotations.look_at(0.5 * d, np.zeros(3)) for d in directions])
  views = references.neighbour_views(T, 10, 3)
  assert views[0] == 10 and len(set(views.tolist())) == 4
  angles = np.degrees(np.arccos(np.clip(directions[views[1:]] @ directions[10], -1, 1)))
  others = np.degrees(np.arccos(np.clip(np.delete(directions, views, 0) @ directions[10], -1, 1)))
  assert angles.max() <= others.min() + 1e-9


def test_match_gt_takes_the_most_overlapping_box_of_the_same_object():
  gts = [bop.GtInstance(1, np.eye(4)), bop.GtInstance(2, np.eye(4)), bop.GtInstance(1, np.eye(4))]
  boxes = [[0, 0, 10, 10], [20, 20, 10, 10], [21, 19, 10, 10]]
  detection = detections.Detection(0, 0, 1, (20, 20, 10, 10), 0.9)
  assert detections.match_gt(detection, gts, boxes, 0.5) == 2
  assert detections.match_gt(detections.Detection(0, 0, 2, (0, 0, 10, 10), 0.9), gts, boxes, 0.5) is None
  assert detections.box_iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)


def test_crop_camera_maps_projections_into_the_crop_and_masks_the_background():
  K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
  image = np.full((480, 640, 3), 200, np.uint8)
  mask = np.zeros((480, 640), bool)
  mask[200:260, 300:330] = True
  crop = crop_query(image, K, (300, 200, 30, 60), mask, 64, 1.0, mask_background=True)
  point = np.array([0.01, -0.02, 0.8])
  uv_full = camera.project(point, K)
  uv_crop = camera.project(point, crop.K_crop)
  np.testing.assert_allclose(uv_crop, (crop.M @ np.append(uv_full, 1))[:2], atol=1e-9)
  assert crop.rgb[0, 0].sum() == 0 and (crop.rgb[32, 32] == 200).all()


def test_score_is_detection_score_times_inlier_ratio():
  config = load_config('configs/paper.py')
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.05, 0.05, (60, 3))
  K = np.array([[300.0, 0, 111.5], [0, 300.0, 111.5], [0, 0, 1]])
  T = rotations.make_pose(rotations.random_rotation(rng), np.array([0.0, 0.0, 0.6]))
  uv = camera.project(rotations.transform_points(T, points), K)
  uv[:15] += 40.0  # a quarter of outliers
  occ_prob = np.zeros(60)
  refs_ = types.SimpleNamespace(points=points)
  detection = types.SimpleNamespace(score=0.8)
  crop = types.SimpleNamespace(K_crop=K)
  few = occ_prob.copy()
  few[:56] = 1.0  # 4 usable points: below min_points
  found, missed = methods.solve_all([refs_, refs_], [uv, uv], [occ_prob, few], [detection] * 2, [crop] * 2, config)
  np.testing.assert_allclose(found.T_m2c, T, atol=1e-6)
  assert found.score == pytest.approx(0.8 * 45 / 60)
  assert missed.T_m2c is None and missed.score == 0.0
  config.test.score = 'det'
  only_detection, = methods.solve_all([refs_], [uv], [occ_prob], [detection], [crop], config)
  assert only_detection.score == 0.8

"""test.pose_fallback: a PnP pose with too few inliers, a translation off the box's, or none, is replaced by the
retrieval pose among the same references; a supported one is kept. Off in the paper's config."""
import types

import numpy as np
import pytest

from mixri_jax.config import check_values, load_config
from mixri_jax.evaluate import methods
from mixri_jax.geometry import rotations

T_BOX = np.array([0.02, -0.01, 0.8])


def estimate(t, inliers=45, points=60, score=0.8 * 45 / 60):
  if t is None:
    return methods.Estimate(None, 0.0, references='refs')
  T = rotations.make_pose(np.eye(3), np.asarray(t, np.float64))
  return methods.Estimate(T, score, references='refs', inliers=np.arange(points) < inliers, num_points=points)


@pytest.fixture
def config():
  c = load_config('configs/paper.py')
  c.test.pose_fallback = 'retrieval'
  return c


def test_the_paper_config_has_it_off_and_bad_settings_are_refused():
  c = load_config('configs/paper.py')
  assert c.test.pose_fallback == 'none'
  check_values(c)
  for field, value, message in (('pose_fallback', 'box', 'test.pose_fallback'),
                                ('fallback_min_inlier_ratio', 1.5, 'test.fallback_min_inlier_ratio'),
                                ('fallback_translation_tolerance', 0.0, 'test.fallback_translation_tolerance')):
    bad = load_config('configs/paper.py')
    setattr(bad.test, field, value)
    with pytest.raises(ValueError, match=message):
      check_values(bad)


def test_a_pose_is_supported_by_enough_inliers_and_the_box_translation(config):
  assert methods.pose_is_supported(estimate(T_BOX + [0.05, 0.0, 0.1]), T_BOX, config)  # 14% of the distance off
  assert not methods.pose_is_supported(estimate(T_BOX * 2), T_BOX, config)  # twice as far: off by 100%
  assert not methods.pose_is_supported(estimate(T_BOX, inliers=10), T_BOX, config)  # 17% inliers
  assert not methods.pose_is_supported(estimate(None), T_BOX, config)
  config.test.fallback_translation_tolerance = 1.5
  assert methods.pose_is_supported(estimate(T_BOX * 2), T_BOX, config)


def test_refused_poses_become_the_retrieval_pose_of_their_own_references(config, monkeypatch):
  detections = [types.SimpleNamespace(obj_id=1, score=0.8) for _ in range(4)]
  references = [types.SimpleNamespace(views=np.array([i, i + 10])) for i in range(4)]
  estimates = [estimate(T_BOX), estimate(T_BOX * 3), estimate(None), estimate(T_BOX, inliers=5)]
  monkeypatch.setattr(methods, 'box_translation', lambda obj, refs, crop, config: T_BOX)
  asked = []

  def retrieval(network, objects, detections, crops, config, references=None):
    asked.append([r.views[0] for r in references])
    return [methods.Estimate(rotations.make_pose(np.eye(3), T_BOX + [0, 0, 0.01 * i]), 0.5) for i in range(len(crops))]
  monkeypatch.setattr(methods, 'retrieval_estimates', retrieval)
  checked = methods.check_poses(None, {1: None}, detections, [None] * 4, references, estimates, config)
  assert asked == [[1, 2, 3]]  # the refused detections, each with its own references
  assert checked[0] is estimates[0]
  for i, k in ((1, 0), (2, 1), (3, 2)):
    np.testing.assert_allclose(checked[i].T_m2c[:3, 3], T_BOX + [0, 0, 0.01 * k])
    assert checked[i].score == pytest.approx(0.5 * config.test.fallback_min_inlier_ratio)
    assert checked[i].references == 'refs'  # the network's matches stay for the error report

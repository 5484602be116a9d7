"""RANSAC + SQPnP (docs/PROTOCOL.md, "Pose"): exact matches recover the pose, noise and outliers stay close, bad input gives None."""
import concurrent.futures

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mixri_jax.evaluate.error_report import reprojection_errors_px
from mixri_jax.pose import solve_pose

# A 224-pixel crop camera K' of a detection (focal length of a 640 x 480 camera, scaled).
K_CROP = np.array([[1150.0, 0, 111.5], [0, 1150.0, 111.5], [0, 0, 1]])


def _scene(num=240, seed=0):
  rng = np.random.default_rng(seed)
  points = rng.uniform(-0.05, 0.05, (num, 3))
  T = np.eye(4)
  T[:3, :3] = Rotation.from_rotvec([0.5, -0.8, 0.3]).as_matrix()
  T[:3, 3] = [0.01, -0.02, 0.8]
  cam = points @ T[:3, :3].T + T[:3, 3]
  uv = cam[:, :2] / cam[:, 2:] * K_CROP[0, 0] + K_CROP[:2, 2]
  return points, uv, T, rng


def _errors(T, T_ref):
  angle = Rotation.from_matrix(T[:3, :3] @ T_ref[:3, :3].T).magnitude()
  return np.linalg.norm(T[:3, 3] - T_ref[:3, 3]), np.degrees(angle)


def test_exact_matches_recover_the_pose():
  points, uv, T, _ = _scene()
  result = solve_pose(points, uv, np.zeros(len(points)), K_CROP)
  translation, rotation = _errors(result.T_m2c, T)
  assert translation < 1e-6 and rotation < 1e-4
  assert result.inlier_ratio == 1.0 and result.num_points == 240


def test_noise_outliers_and_occlusion_flags():
  points, uv, T, rng = _scene()
  noisy = uv + rng.normal(0, 2.0, uv.shape)
  result = solve_pose(points, noisy, np.zeros(len(points)), K_CROP)
  translation, rotation = _errors(result.T_m2c, T)
  assert translation < 0.01 and rotation < 2.0

  # A third of the matches are garbage but flagged occluded: they are dropped before RANSAC.
  occ = np.zeros(len(points))
  occ[:80] = 0.95
  garbage = noisy.copy()
  garbage[:80] = rng.uniform(0, 224, (80, 2))
  flagged = solve_pose(points, garbage, occ, K_CROP, tau_occ=0.8)
  assert flagged.num_points == 160 and flagged.inlier_ratio > 0.9
  assert _errors(flagged.T_m2c, T)[0] < 0.01
  # Unflagged (tau_occ = 1 keeps every point), RANSAC still rejects them, with a lower inlier ratio.
  unflagged = solve_pose(points, garbage, occ, K_CROP, tau_occ=1.0)
  assert unflagged.num_points == 240 and unflagged.inlier_ratio < 0.75
  assert _errors(unflagged.T_m2c, T)[0] < 0.02


def test_a_solve_depends_on_its_inputs_alone_not_on_the_thread_or_opencvs_global_generator():
  points, uv, _, rng = _scene()
  hard = uv + rng.normal(0, 8.0, uv.shape)
  hard[:170] = rng.uniform(0, 224, (170, 2))  # 70% wrong matches: RANSAC's samples decide the pose
  solve = lambda _: solve_pose(points, hard, np.zeros(len(points)), K_CROP, reproj_px=16.0).T_m2c
  first = solve(None)
  cv2.setRNGSeed(12345)
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    for again in pool.map(solve, range(4)):
      np.testing.assert_array_equal(again, first)


def test_failures_return_none():
  points, uv, _, _ = _scene()
  assert solve_pose(points, uv, np.ones(len(points)), K_CROP) is None              # all occluded
  assert solve_pose(points[:5], uv[:5], np.zeros(5), K_CROP, min_points=6) is None  # too few
  assert solve_pose(points[:3], uv[:3], np.zeros(3), K_CROP, min_points=0) is None  # below OpenCV's minimum
  same = np.zeros((20, 3))
  assert solve_pose(same, np.full((20, 2), 100.0), np.zeros(20), K_CROP) is None    # degenerate
  nan_uv = uv.copy()
  nan_uv[:] = np.nan
  assert solve_pose(points, nan_uv, np.zeros(len(points)), K_CROP) is None


def _rms_reprojection(T, points, uv):
  return np.sqrt(np.mean(reprojection_errors_px(points, uv, T, K_CROP) ** 2))


def test_lm_refinement_lowers_the_inliers_reprojection_error():
  """refine='lm' starts from the SQPnP refit on the same inliers and minimises their image error, which
  SQPnP's object-space error does not: with noisy matches their RMS image error drops, the inliers stay."""
  points, uv, T, rng = _scene()
  noisy = uv + rng.normal(0, 6.0, uv.shape)
  noisy[:40] = rng.uniform(0, 224, (40, 2))
  plain = solve_pose(points, noisy, np.zeros(len(points)), K_CROP, reproj_px=16.0)
  refined = solve_pose(points, noisy, np.zeros(len(points)), K_CROP, reproj_px=16.0, refine='lm')
  np.testing.assert_array_equal(refined.inliers, plain.inliers)
  used = plain.inliers
  before = _rms_reprojection(plain.T_m2c, points[used], noisy[used])
  after = _rms_reprojection(refined.T_m2c, points[used], noisy[used])
  assert after < before - 1e-3
  assert _errors(refined.T_m2c, T)[0] < 0.05


def test_unknown_refinement_is_an_error():
  points, uv, _, _ = _scene()
  with pytest.raises(ValueError, match="refine: 'gn'"):
    solve_pose(points, uv, np.zeros(len(points)), K_CROP, refine='gn')

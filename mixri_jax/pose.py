"""The pose from the predicted 2D-3D matches: RANSAC + SQPnP (paper 3.3; docs/PROTOCOL.md, "Pose").

Points whose predicted occlusion probability sigmoid(occ_logit) exceeds tau_occ are dropped; the rest go to
cv2.solvePnPRansac with cv2.SOLVEPNP_SQPNP (minimal samples, then a refit on the inliers) in the crop camera
K' = M K, so the pose is directly the pose in the original camera. Too few points or a failed solve give None:
the caller counts and skips that detection. `refine='lm'` (a deviation from the paper, off in its config)
then minimises the inliers' reprojection error with Levenberg-Marquardt from that pose: SQPnP's refit
minimises an object-space error, whose minimum can sit far from the pose that fits the inliers in the image.
"""
from typing import NamedTuple

import cv2
import numpy as np


class PoseResult(NamedTuple):
  """T_m2c [4, 4] float64 (metres); inlier_ratio = inliers / points used; num_points used; num_inliers;
  inliers: [N] bool over the N input points, RANSAC's inliers (False for points not used): those of OpenCV's
  best minimal-sample model, so a few may lie a little beyond reproj_px of the refit pose T_m2c."""
  T_m2c: np.ndarray
  inlier_ratio: float
  num_points: int
  num_inliers: int
  inliers: np.ndarray | None = None


REFINEMENTS = ('none', 'lm')


def solve_pose(points, uv, occ_prob, K, tau_occ: float = 0.8, reproj_px: float = 8.0, iters: int = 200,
               min_points: int = 6, confidence: float = 0.999, refine: str = 'none'):
  """RANSAC + SQPnP on the visible matches.

  points: [N, 3] p_k, object frame, metres; uv: [N, 2] u_{0,k}, pixels of the camera K (crop pixels with K');
  occ_prob: [N] sigmoid(occ_logit), a point is used where occ_prob <= tau_occ (tau_occ = 1 keeps all);
  K: [3, 3]; reproj_px: RANSAC inlier threshold, pixels; iters: RANSAC iterations; min_points: fewest usable
  points (never below 4, which OpenCV's RANSAC requires); refine: 'none' (the paper's RANSAC + SQPnP) or 'lm'
  (then Levenberg-Marquardt on RANSAC's inliers).
  Returns PoseResult, or None when fewer than min_points are usable, the solve fails, or the pose puts the
  object behind the camera. Never raises for such a detection.

  OpenCV's RANSAC draws its minimal samples from a generator of its own with a fixed seed, so a solve is a
  function of its inputs alone. With mostly wrong matches it is a sensitive one: the matches moved by float
  rounding can give another pose (docs/RESULTS.md, "How far one evaluation can be trusted").
  """
  if refine not in REFINEMENTS:
    raise ValueError(f'refine: {refine!r} is not one of {REFINEMENTS}')
  points = np.asarray(points, np.float64).reshape(-1, 3)
  uv = np.asarray(uv, np.float64).reshape(-1, 2)
  use = (np.asarray(occ_prob, np.float64).reshape(-1) <= tau_occ)
  use &= np.isfinite(points).all(1) & np.isfinite(uv).all(1)
  if use.sum() < max(min_points, 4):
    return None
  object_points, image_points = points[use], uv[use]
  try:
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        object_points, image_points, np.asarray(K, np.float64), None, iterationsCount=int(iters),
        reprojectionError=float(reproj_px), confidence=confidence, flags=cv2.SOLVEPNP_SQPNP)
  except cv2.error:  # degenerate configurations (e.g. all points on a line) raise inside OpenCV
    return None
  if not ok or inliers is None or len(inliers) == 0 or not np.isfinite(tvec).all():
    return None
  if refine == 'lm':
    used = np.asarray(inliers).reshape(-1)
    try:
      rvec, tvec = cv2.solvePnPRefineLM(object_points[used], image_points[used], np.asarray(K, np.float64),
                                        None, rvec, tvec)
    except cv2.error:
      return None
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
      return None
  T = np.eye(4)
  T[:3, :3] = cv2.Rodrigues(rvec)[0]
  T[:3, 3] = tvec.reshape(3)
  if T[2, 3] <= 0:
    return None
  num_points = int(use.sum())
  inlier_mask = np.zeros(len(use), bool)
  inlier_mask[np.flatnonzero(use)[np.asarray(inliers).reshape(-1)]] = True
  return PoseResult(T, len(inliers) / num_points, num_points, int(len(inliers)), inlier_mask)

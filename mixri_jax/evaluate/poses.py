"""From 2D-3D matches to a scored pose for the BOP CSV (SPEC 7)."""
import ml_collections
import numpy as np

from mixri_jax import pose


def estimate_pose(points: np.ndarray, uv: np.ndarray, occ_prob: np.ndarray, K_crop: np.ndarray,
                  detection_score: float, eval_config: ml_collections.ConfigDict, seed: int):
  """RANSAC + SQPnP on the points with occ_prob <= tau_occ, and the estimate's score.

  points: [N, 3] p_k metres; uv: [N, 2] u_{0,k} crop pixels; occ_prob: [N] in [0, 1]; K_crop: [3, 3] K' = M K.
  Score: detection score x RANSAC inlier ratio ('det_x_inliers') or the detection score ('det').
  Returns (T_m2c [4, 4] metres in the full camera, score), or None where PnP gives no pose.
  """
  result = pose.solve_pose(points, uv, occ_prob, K_crop, tau_occ=eval_config.tau_occ,
                           reproj_px=eval_config.ransac_reproj_px, iters=eval_config.ransac_iters,
                           min_points=eval_config.min_points, seed=seed)
  if result is None:
    return None
  if eval_config.score == 'det_x_inliers':
    return result.T_m2c, detection_score * result.inlier_ratio
  if eval_config.score == 'det':
    return result.T_m2c, detection_score
  raise ValueError(f"eval.score: {eval_config.score!r} is not one of 'det_x_inliers', 'det'")

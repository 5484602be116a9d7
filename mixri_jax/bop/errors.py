"""The BOP19 pose errors: MSSD, MSPD and VSD (Hodan et al., ECCV 2018 / BOP challenge 2019), as bop_toolkit's
pose_error.py computes them.

Symmetries enter as (sym_R [K, 3, 3], sym_t [K, 3]) from geometry.symmetries (identity first): the ground
truth is tried in every pose T_gt S_k, composed as bop_toolkit does (R_gt R_k, R_gt t_k + t_gt).
Lengths are in whatever unit the inputs share (metres in the project); MSPD is in pixels.
"""
import numpy as np

VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerances, fractions of the diameter (eval_bop19_pose)
VSD_DELTA = 0.015                       # visibility tolerance, metres (5 mm for ITODD)
_CHUNK = 1 << 20                        # symmetries x vertices per step: bounds the temporaries (~25 MB)


def _transform(R, t, points):
  """points [V, 3] under R [..., 3, 3], t [..., 3] -> [..., V, 3]."""
  return points @ np.swapaxes(R, -1, -2) + t[..., None, :]


def _symmetric_poses(T_gt, sym_R, sym_t):
  R = T_gt[:3, :3]
  return R @ sym_R, sym_t @ R.T + T_gt[:3, 3]


def _project(K, points):
  cam = points @ K.T
  return cam[..., :2] / cam[..., 2:3]


def _min_over_symmetries(est, gt_poses, points, map_points):
  """min over symmetries k of max over vertices v of ||est_v - map(T_k p_v)||, in chunks of symmetries."""
  R, t = gt_poses
  chunk = max(1, _CHUNK // max(1, len(points)))
  best = np.inf
  for start in range(0, len(R), chunk):
    gt = map_points(_transform(R[start:start + chunk], t[start:start + chunk], points))
    best = min(best, float(np.sqrt(((est - gt) ** 2).sum(-1)).max(-1).min()))
  return best


def mssd(T_est, T_gt, points, sym_R, sym_t):
  """Maximum Symmetry-aware Surface Distance: min_k max_v ||T_est p_v - T_gt S_k p_v||.

  T_est, T_gt: [4, 4]; points: [V, 3] model vertices; sym_R [K, 3, 3], sym_t [K, 3]. Returns a float, the
  unit of the inputs.
  """
  est = _transform(T_est[:3, :3], T_est[:3, 3], points)
  return _min_over_symmetries(est, _symmetric_poses(T_gt, sym_R, sym_t), points, lambda x: x)


def mspd(T_est, T_gt, K, points, sym_R, sym_t):
  """Maximum Symmetry-aware Projection Distance: min_k max_v ||pi(T_est p_v) - pi(T_gt S_k p_v)||, pixels.

  T_est, T_gt: [4, 4]; K: [3, 3]; points: [V, 3]; sym_R [K, 3, 3], sym_t [K, 3]. Returns a float.
  """
  est = _project(K, _transform(T_est[:3, :3], T_est[:3, 3], points))
  return _min_over_symmetries(est, _symmetric_poses(T_gt, sym_R, sym_t), points, lambda x: _project(K, x))


def spheres_overlap(t_est, t_gt, diameter):
  """Whether the bounding spheres of the two poses overlap; bop_toolkit gives MSSD = inf where they do not."""
  return float(np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt))) < diameter


def sphere_projections_overlap(t_est, t_gt, radius):
  """bop_toolkit's approximate test that the two projected bounding spheres overlap (else VSD = 1).

  t_est, t_gt: [3] camera-frame centres; radius: half the diameter, same unit.
  """
  if t_est[2] == 0 or t_gt[2] == 0:
    return False
  gap = np.linalg.norm(t_est[:2] / t_est[2] - t_gt[:2] / t_gt[2])
  return bool(gap < radius * (1.0 / t_est[2] + 1.0 / t_gt[2]))


def depth_to_distance(depth, K, x0=0, y0=0):
  """Distance from the camera centre of each pixel's 3D point: depth [h, w] (a window whose top-left pixel is
  (x0, y0) in the image of camera K) -> [h, w] float64, same unit; 0 stays 0."""
  height, width = depth.shape
  xs = (np.arange(x0, x0 + width) - K[0, 2]) / np.float64(K[0, 0])
  ys = (np.arange(y0, y0 + height) - K[1, 2]) / np.float64(K[1, 1])
  depth = depth.astype(np.float64)
  return np.sqrt((xs[None, :] * depth) ** 2 + (ys[:, None] * depth) ** 2 + depth ** 2)


def _visible(dist_test, dist_model, delta):
  # BOP19 visibility: pixels without a depth measurement count as visible (shiny objects have none).
  diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
  return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)


def vsd(depth_test, depth_est, depth_gt, K, diameter, delta=VSD_DELTA, taus=VSD_TAUS, x0=0, y0=0):
  """Visible Surface Discrepancy with the 'step' cost, normalised by the diameter: one error per tau.

  depth_test: [h, w] measured depth; depth_est, depth_gt: [h, w] the model rendered alone in the estimated and
  the ground-truth pose (0 = background); all z-depth in one unit (metres), windows of the image of camera K
  starting at pixel (x0, y0). delta: visibility tolerance; taus: [T] tolerances as fractions of the diameter.
  Returns [T] float64 in [0, 1].
  """
  dist_test = depth_to_distance(depth_test, K, x0, y0)
  dist_gt = depth_to_distance(depth_gt, K, x0, y0)
  dist_est = depth_to_distance(depth_est, K, x0, y0)
  visib_gt = _visible(dist_test, dist_gt, delta)
  visib_est = _visible(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
  inter = visib_gt & visib_est
  union_count = int((visib_gt | visib_est).sum())
  taus = np.asarray(taus, np.float64)
  if union_count == 0:
    return np.ones(len(taus))
  dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
  mismatched = (dists[None, :] >= taus[:, None]).sum(1)
  return (mismatched + union_count - int(inter.sum())) / float(union_count)

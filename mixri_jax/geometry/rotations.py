"""Rigid poses and rotations: T_m2c (object to camera, 4x4), look-at cameras, the out-of-plane distance.

All functions are pure NumPy and broadcast over leading axes; they keep the dtype they are given (float64 in
the geometry tests, float32 in the pipeline).
"""
import numpy as np


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
  """[..., 3, 3] rotation and [..., 3] translation (metres) -> [..., 4, 4] rigid transform."""
  T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.result_type(R, t))
  T[..., :3, :3] = R
  T[..., :3, 3] = t
  T[..., 3, 3] = 1
  return T


def invert_pose(T: np.ndarray) -> np.ndarray:
  """Inverse of a rigid transform, exactly (R^T, -R^T t) rather than a general matrix inverse: [..., 4, 4]."""
  R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
  return make_pose(R_inv, -np.einsum('...ij,...j->...i', R_inv, T[..., :3, 3]))


def compose(T_b2c: np.ndarray, T_a2b: np.ndarray) -> np.ndarray:
  """T_a2c = T_b2c T_a2b: [..., 4, 4] each."""
  return T_b2c @ T_a2b


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
  """Applies T [4, 4] (or [..., 4, 4] broadcasting with points' leading axes) to points [..., N, 3]."""
  R, t = T[..., :3, :3], T[..., None, :3, 3]
  return points @ np.swapaxes(R, -1, -2) + t


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """T_m2c of a camera at `eye` looking at `target` (both in the object frame, metres), with no in-plane roll.

  The image's upward direction (-y of the camera) is the projection of `up` onto the image plane. Where the
  viewing direction is parallel to `up` (the poles of a view sphere), the roll is fixed by the object's y axis
  instead, so that every view still gets one well-defined pose. eye, target: [3]. Returns [4, 4].
  """
  eye = np.asarray(eye, dtype=np.float64)
  forward = np.asarray(target, dtype=np.float64) - eye
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, np.asarray(up, dtype=np.float64))
  if np.linalg.norm(right) < 1e-8:
    right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  R_c2m = np.stack([right, down, forward], axis=1)  # camera axes as columns, in the object frame
  R_m2c = R_c2m.T
  return make_pose(R_m2c, -R_m2c @ eye)


def viewing_direction(R_m2c: np.ndarray) -> np.ndarray:
  """The camera's optical axis (+z) expressed in the object frame: [..., 3, 3] -> [..., 3] unit vectors."""
  return R_m2c[..., 2, :]


def out_of_plane_distance(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
  """Out-of-plane rotation distance (supplementary eq. 1), in [0, 1].

  The angle between the two optical axes expressed in the object frame, divided by pi: in-plane rotations
  (about the optical axis) do not change it. R_a, R_b: [..., 3, 3] object-to-camera rotations (broadcast).
  Returns [...].
  """
  cosine = np.sum(viewing_direction(R_a) * viewing_direction(R_b), axis=-1)
  return np.arccos(np.clip(cosine, -1.0, 1.0)) / np.pi


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
  """Rodrigues' formula: rotation vectors [..., 3] (radians) -> [..., 3, 3]."""
  axis_angle = np.asarray(axis_angle)
  angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
  axis = axis_angle / np.where(angle > 0, angle, 1)
  x, y, z = np.moveaxis(axis, -1, 0)
  zero = np.zeros_like(x)
  cross = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(axis.shape[:-1] + (3, 3))
  angle = angle[..., None]
  eye = np.broadcast_to(np.eye(3, dtype=cross.dtype), cross.shape)
  return eye + np.sin(angle) * cross + (1 - np.cos(angle)) * (cross @ cross)


def quaternion_to_matrix(quaternion_xyzw: np.ndarray) -> np.ndarray:
  """Quaternions [..., 4] as (qx, qy, qz, qw) (MegaPose, scipy order; normalised here) -> [..., 3, 3]."""
  q = np.asarray(quaternion_xyzw)
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  x, y, z, w = np.moveaxis(q, -1, 0)
  return np.stack([
      1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
      2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
      2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
  ], axis=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
  """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (qx, qy, qz, qw) with qw >= 0."""
  m = np.asarray(R)
  # Each of the four candidate formulas divides by one component; the largest component is the stable one.
  trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
  candidates = np.stack([
      np.stack([1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0],
                m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], axis=-1),
      np.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], axis=-1),
      np.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]], axis=-1),
      np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1],
                1 + trace], axis=-1),
  ], axis=-2)
  diagonal = np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], trace], axis=-1)
  diagonal[..., :3] = 2 * diagonal[..., :3] - trace[..., None]
  best = np.argmax(diagonal, axis=-1)
  q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  return np.where(q[..., 3:4] < 0, -q, q)


def random_rotation(rng: np.random.Generator, size=None) -> np.ndarray:
  """Rotations drawn uniformly from SO(3) (normalised Gaussian quaternions): [3, 3] or [*size, 3, 3] float64."""
  shape = (4,) if size is None else tuple(np.atleast_1d(size)) + (4,)
  return quaternion_to_matrix(rng.standard_normal(shape))

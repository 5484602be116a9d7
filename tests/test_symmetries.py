"""BOP symmetry transformations (float64) against the definition of bop_toolkit's misc.get_symmetry_transformations."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mixri_jax.bop import errors
from mixri_jax.geometry.symmetries import axis_angle_matrix, symmetry_transformations

# LM-O object 10 (egg box), models_info.json with its translation in metres.
EGGBOX = {'diameter': 0.172063, 'symmetries_discrete': [[
    -0.999964, -0.00333777, -0.0077452, 0.000232611, 0.00321462, -0.999869, 0.0158593, 0.000694388,
    -0.00779712, 0.0158338, 0.999844, -0.0000792063, 0, 0, 0, 1]]}
CAN = {'diameter': 0.1, 'symmetries_continuous': [{'axis': [0, 0, 1], 'offset': [0.01, -0.02, 0]}]}


def test_no_symmetry_gives_the_identity_only():
  R, t = symmetry_transformations({'diameter': 0.1})
  assert R.shape == (1, 3, 3) and t.shape == (1, 3)
  np.testing.assert_array_equal(R[0], np.eye(3))
  np.testing.assert_array_equal(t[0], np.zeros(3))


def test_discrete_symmetries_are_read_row_major():
  R, t = symmetry_transformations(EGGBOX)
  assert R.shape == (2, 3, 3)
  sym = np.reshape(EGGBOX['symmetries_discrete'][0], (4, 4))
  np.testing.assert_array_equal(R[1], sym[:3, :3])
  np.testing.assert_array_equal(t[1], sym[:3, 3])


def test_axis_angle_matches_scipy():
  axis = np.array([0.3, -0.5, 0.8])
  expected = Rotation.from_rotvec(axis / np.linalg.norm(axis) * 1.234).as_matrix()
  np.testing.assert_allclose(axis_angle_matrix(axis, 1.234), expected, atol=1e-15)


def test_continuous_symmetry_discretisation():
  R, t = symmetry_transformations(CAN, max_sym_disc_step=0.01)
  steps = int(np.ceil(np.pi / 0.01))
  assert len(R) == steps == 315
  np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
  np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
  angles = np.arctan2(R[:, 1, 0], R[:, 0, 0]) % (2 * np.pi)
  np.testing.assert_allclose(angles, np.arange(steps) * 2 * np.pi / steps, atol=1e-12)
  # The axis through the offset is fixed by every element.
  offset = np.array(CAN['symmetries_continuous'][0]['offset'])
  for s in (-0.05, 0.0, 0.07):
    point = offset + s * np.array([0, 0, 1.0])
    np.testing.assert_allclose(R @ point + t, np.broadcast_to(point, (steps, 3)), atol=1e-15)
  # A vertex within diameter / 2 of the axis moves at most max_sym_disc_step x diameter per step.
  vertex = offset + np.array([CAN['diameter'] / 2, 0, 0.03])
  moved = R @ vertex + t
  step = np.linalg.norm(np.diff(np.concatenate([moved, moved[:1]]), axis=0), axis=1)
  assert step.max() <= 0.01 * CAN['diameter']


def test_discrete_and_continuous_compose_as_bop_toolkit():
  flip = np.diag([1.0, -1.0, -1.0, 1.0])
  flip[:3, 3] = [0.0, 0.0, 0.004]
  info = dict(CAN, symmetries_discrete=[flip.reshape(16).tolist()])
  R, t = symmetry_transformations(info, max_sym_disc_step=0.1)
  cont_R, cont_t = symmetry_transformations(CAN, max_sym_disc_step=0.1)
  steps = len(cont_R)
  assert len(R) == 2 * steps
  np.testing.assert_array_equal(R[:steps], cont_R)  # identity x continuous first
  for j in (0, 3, steps - 1):  # then (Rc Rd, Rc td + tc), discrete-major
    np.testing.assert_allclose(R[steps + j], cont_R[j] @ flip[:3, :3], atol=1e-15)
    np.testing.assert_allclose(t[steps + j], cont_R[j] @ flip[:3, 3] + cont_t[j], atol=1e-15)


@pytest.mark.parametrize('info', [EGGBOX, CAN])
def test_symmetric_estimate_has_zero_mssd_and_mspd(info):
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.05, 0.05, (500, 3))
  R, t = symmetry_transformations(info)
  T_gt = np.eye(4)
  T_gt[:3, :3] = Rotation.from_rotvec([0.4, -0.3, 1.1]).as_matrix()
  T_gt[:3, 3] = [0.03, -0.02, 0.7]
  S = np.eye(4)
  S[:3, :3], S[:3, 3] = R[len(R) // 2], t[len(R) // 2]
  T_est = T_gt @ S
  K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
  assert errors.mssd(T_est, T_gt, points, R, t) < 1e-12
  assert errors.mspd(T_est, T_gt, K, points, R, t) < 1e-9
  # Without the symmetries the same estimate is far off.
  assert errors.mssd(T_est, T_gt, points, R[:1], t[:1]) > 0.01

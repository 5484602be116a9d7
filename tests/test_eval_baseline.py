"""The retrieval baseline's geometry: feature-map rotation, in-plane search and the pose from a reference."""
import types

import numpy as np

from mixri_jax.evaluate import baseline, descriptors, methods
from mixri_jax.geometry import camera, rotations


def test_rotated_feature_map_moves_a_cell_as_the_image_rotation():
  """A vector at cell u lands at A (u - c) + c: the convention `baseline.roll` relies on."""
  feature_map = np.zeros((9, 9, 3), np.float32)
  feature_map[1, 6] = (1, 2, 3)  # row 1, column 6: u = (6, 1), c = (4, 4)
  rotated, valid = descriptors.rotate_feature_map(feature_map, np.pi / 2)
  # A(90 deg) (2, -3) = (3, 2) -> u' = (7, 6): column 7, row 6.
  np.testing.assert_allclose(rotated[6, 7], (1, 2, 3), atol=1e-5)
  assert valid.all()


def test_inplane_angle_recovers_a_rotation():
  rng = np.random.default_rng(0)
  reference = rng.normal(size=(16, 16, 8)).astype(np.float32)
  query, _ = descriptors.rotate_feature_map(reference, 2 * np.pi * 5 / 12)
  angle, score = descriptors.inplane_angle(query, reference, steps=12)
  assert np.isclose(angle, 2 * np.pi * 5 / 12) and score > 0.9


def test_retrieval_among_the_references_only_picks_references():
  """The baseline sees what MixRI sees: with among='references' the view comes from the S FPS references."""
  rng = np.random.default_rng(2)
  bank_maps = rng.normal(size=(20, 4, 4, 6)).astype(np.float32)
  views = np.array([3, 8, 15])
  obj = types.SimpleNamespace(descriptors=descriptors.global_descriptors(bank_maps),
                              fps=types.SimpleNamespace(views=views))
  network = types.SimpleNamespace(encode=lambda images: bank_maps[images[:, 0, 0, 0]])
  crops = [types.SimpleNamespace(rgb=np.full((2, 2, 3), view, np.uint8)) for view in (0, 8, 19)]
  detections = [types.SimpleNamespace(obj_id=1)] * 3
  _, in_bank, _ = methods.retrieve_views(network, {1: obj}, detections, crops, among='bank')
  _, in_refs, _ = methods.retrieve_views(network, {1: obj}, detections, crops, among='references')
  assert in_bank == [0, 8, 19]
  similarity = obj.descriptors[[0, 8, 19]] @ obj.descriptors[views].T
  assert in_refs == list(views[np.argmax(similarity, axis=1)]) and in_refs[1] == 8


def test_global_descriptors_are_unit_and_retrieve_themselves():
  maps = np.random.default_rng(1).normal(size=(5, 4, 4, 6)).astype(np.float32)
  descriptors_ = descriptors.global_descriptors(maps)
  np.testing.assert_allclose(np.linalg.norm(descriptors_, axis=-1), 1.0, rtol=1e-6)
  np.testing.assert_array_equal(descriptors.retrieve(descriptors_, descriptors_), np.arange(5))


def _crop_camera(focal, size):
  return np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1.0]])


def test_pose_from_reference_is_a_roll_of_a_centred_reference():
  size = 64
  K = _crop_camera(80.0, size)
  T_ref = rotations.look_at(np.array([0.3, -0.2, 0.4]), np.zeros(3))
  angle = 0.7
  T = baseline.pose_from_reference(T_ref, K, K, angle, size)
  expected = np.eye(4)
  expected[:3] = baseline.roll(angle) @ T_ref[:3]
  np.testing.assert_allclose(T, expected, atol=1e-9)
  # The image of the rolled pose is the reference image rotated about the crop centre by A(angle).
  points = np.random.default_rng(2).uniform(-0.05, 0.05, size=(20, 3))
  centre = np.full(2, (size - 1) / 2)
  uv_ref = camera.project(rotations.transform_points(T_ref, points), K)
  A = baseline.roll(angle)[:2, :2]
  uv_query = camera.project(rotations.transform_points(T, points), K)
  np.testing.assert_allclose(uv_query, (uv_ref - centre) @ A.T + centre, atol=1e-6)


def test_pose_from_reference_scales_distance_and_follows_the_crop():
  size = 64
  K_ref = _crop_camera(80.0, size)
  K_query = np.array([[240.0, 0, 10.0], [0, 240.0, 50.0], [0, 0, 1]])  # a tighter crop, off the optical axis
  T_ref = rotations.look_at(np.array([0.0, 0.5, 0.0]), np.zeros(3))
  T = baseline.pose_from_reference(T_ref, K_ref, K_query, 0.0, size)
  assert np.isclose(np.linalg.norm(T[:3, 3]), 3 * 0.5)
  # The object origin lands where the reference shows it: the crop centre.
  np.testing.assert_allclose(camera.project(T[:3, 3], K_query), [(size - 1) / 2] * 2, atol=1e-9)
  np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)

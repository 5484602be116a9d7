"""Correspondences on a textured cube: colours, occlusion flags against a brute-force ray cast, query projections."""
import numpy as np
import pytest
import trimesh
from PIL import Image

from mixri_jax import correspond
from mixri_jax.geometry import camera, rotations
from mixri_jax.mesh import Mesh
from mixri_jax.datasets.references import render_views
from mixri_jax.render import Light, render_scene
from mixri_jax.render.raycast import cast_reference

UNLIT = Light(ambient=1.0, diffuse=0.0)  # the raw texture: a point has the same colour in every view


def _textured_cube(side=0.1):
  """A cube whose six faces each show their own cell of a smooth random texture (3 x 2 atlas)."""
  rng = np.random.default_rng(0)
  cells = rng.integers(0, 255, size=(2 * 6, 3 * 6, 3)).astype(np.uint8)
  texture = np.asarray(Image.fromarray(cells).resize((3 * 64, 2 * 64), Image.BICUBIC))
  vertices, faces, uv = [], [], []
  for index, (axis, sign) in enumerate((a, s) for a in range(3) for s in (1, -1)):
    u_axis, v_axis = [a for a in range(3) if a != axis]
    corners = np.zeros((4, 3))
    corners[:, axis] = sign * side / 2
    corners[:, [u_axis, v_axis]] = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
    column, row = index % 3, index // 3
    # A small inset keeps bilinear sampling inside the face's own cell.
    cell = np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * 0.9 + 0.05
    uv.append((cell + [column, row]) / [3, 2])
    base = len(vertices) * 4
    order = [[0, 1, 2], [0, 2, 3]] if sign * np.cross(np.eye(3)[u_axis], np.eye(3)[v_axis])[axis] > 0 else \
        [[0, 2, 1], [0, 3, 2]]
    faces += [[base + i for i in tri] for tri in order]
    vertices.append(corners)
  visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uv), image=Image.fromarray(texture))
  return Mesh.from_trimesh(trimesh.Trimesh(np.concatenate(vertices), faces, visual=visual, process=False))


def _direction(azimuth_deg, elevation_deg):
  a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
  return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def _ray_cast_hidden(meshes, poses, points_in_camera, tolerance=1e-3):
  """Brute force: a camera-frame point is hidden when the segment from the camera centre to it meets one of the
  posed meshes more than `tolerance` metres before reaching it. Returns [N] bool."""
  hidden = np.zeros(len(points_in_camera), dtype=bool)
  for mesh, T_m2c in zip(meshes, poses):
    T_c2m = rotations.invert_pose(np.asarray(T_m2c, dtype=np.float64))
    centre = T_c2m[:3, 3]
    offsets = rotations.transform_points(T_c2m, points_in_camera) - centre
    t, _, _ = cast_reference(mesh, np.broadcast_to(centre, offsets.shape), offsets)
    hidden |= (1 - t) * np.linalg.norm(offsets, axis=1) > tolerance
  return hidden


def _in_camera(T_m2c, points):
  return rotations.transform_points(np.asarray(T_m2c, dtype=np.float64), points.astype(np.float64))


@pytest.fixture(scope='module')
def cube_refs():
  cube = _textured_cube()
  refs = render_views(cube, np.stack([_direction(30, 35), _direction(120, 35)]), size=160, light=UNLIT)
  return cube, refs


def test_reference_correspondences(cube_refs):
  cube, refs = cube_refs
  points, uv, occluded = correspond.reference_correspondences(refs.depth, refs.mask, refs.K, refs.T_m2c, 400,
                                                              np.random.default_rng(0))
  assert points.shape == (400, 3) and uv.shape == (2, 400, 2) and occluded.shape == (2, 400)
  assert points.dtype == uv.dtype == occluded.dtype == np.float32
  # Every point lies on the cube's surface and is seen by the reference it was sampled from.
  assert np.abs(np.abs(points).max(axis=1) - 0.05).max() < 1e-5
  assert np.all(occluded.min(axis=0) == 0)
  # Two views 90 degrees apart around a cube, both seeing the faces +y and +z, and +x or -x only one of them
  # (no face at a grazing angle, where a depth test and a ray cast legitimately disagree).
  both = (occluded == 0).all(axis=0)
  assert 50 < both.sum() < 350
  # Colours agree between the references where both see the point; shuffled pairs do not.
  colours = [camera.bilinear_sample(refs.rgb[i], uv[i]) for i in range(2)]
  error = np.abs(colours[0] - colours[1])[both].mean()
  shuffled = np.abs(colours[0][both] - np.random.default_rng(1).permutation(colours[1][both])).mean()
  assert error < 4.0 and shuffled > 5 * error
  # The flags agree with a brute-force float64 ray cast, except at most a few points on the cube's edges.
  for i in range(2):
    agree = (occluded[i] == 1) == _ray_cast_hidden([cube], refs.T_m2c[i:i + 1], _in_camera(refs.T_m2c[i], points))
    assert agree.mean() >= 0.98
  # u is exactly the projection of the returned (float32) p.
  projected = camera.project(_in_camera(refs.T_m2c[1], points), refs.K[1].astype(np.float64))
  np.testing.assert_allclose(uv[1], projected, atol=1e-4)


def test_query_correspondences_of_a_known_pose(cube_refs):
  cube, refs = cube_refs
  points, _, _ = correspond.reference_correspondences(refs.depth, refs.mask, refs.K, refs.T_m2c, 240,
                                                      np.random.default_rng(2))
  K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
  T = rotations.make_pose(rotations.axis_angle_to_matrix(np.array([0.5, 2.0, -0.3])), np.array([0.03, -0.02, 0.7]))
  # An occluder in front of part of the cube: its points there must be flagged although they face the camera.
  occluder = trimesh.creation.box(extents=(0.04, 0.3, 0.01))
  occluder = Mesh.from_trimesh(trimesh.Trimesh(occluder.vertices, occluder.faces, face_colors=[90, 90, 90, 255]))
  T_occluder = rotations.make_pose(np.eye(3), np.array([0.03, -0.02, 0.55]))
  scene = render_scene([cube, occluder], np.stack([T, T_occluder]), K, 480, 640)
  u0, O0 = correspond.query_correspondences(points, K, T, scene.depth, 480, 640)
  projected = camera.project(_in_camera(T, points), K)
  np.testing.assert_allclose(u0, projected, atol=1e-4)
  hidden = _ray_cast_hidden([cube, occluder], [T, T_occluder], _in_camera(T, points))
  assert np.mean((O0 == 1) == hidden) >= 0.98
  assert np.sum(hidden & ~_ray_cast_hidden([cube], [T], _in_camera(T, points))) > 5
  # In a crop that cuts the object, points outside it get u = (-1, -1) and O = 1; the others keep their
  # projection through K' = M K.
  box = camera.project(T[None, :3, 3], K)[0] - [20, 40]
  M = camera.crop_map((box[0], box[1], 40, 40), 1.0, 112)
  K_crop = camera.crop_intrinsics(K, M)
  crop_depth = camera.warp_crop(scene.depth, M, 112, nearest=True)
  u_crop, O_crop = correspond.query_correspondences(points, K_crop, T, crop_depth, 112, 112)
  expected = camera.project(_in_camera(T, points), K_crop)
  inside = np.all((expected > -0.5) & (expected < 111.5), axis=1)
  assert 20 < inside.sum() < 220
  np.testing.assert_array_equal(u_crop[~inside], -1.0)
  assert np.all(O_crop[~inside] == 1)
  np.testing.assert_allclose(u_crop[inside], expected[inside], atol=1e-4)
  np.testing.assert_array_equal(O_crop[inside], O0[inside])
  # Without depth only the image bounds flag a point.
  _, O_bounds = correspond.query_correspondences(points, K_crop, T, None, 112, 112)
  np.testing.assert_array_equal(O_bounds, (~inside).astype(np.float32))


def test_small_and_empty_masks():
  depth = np.zeros((2, 32, 32), dtype=np.float32)
  mask = np.zeros((2, 32, 32), dtype=bool)
  K = np.array([[[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]] * 2)
  T = np.stack([rotations.make_pose(np.eye(3), np.array([0, 0, 0.5]))] * 2)
  with pytest.raises(ValueError, match='empty'):
    correspond.reference_correspondences(depth, mask, K, T, 10, np.random.default_rng(0))
  # Two pixels, which erosion removes: they are used as they are, repeated, and the empty reference gives its
  # share to the other one.
  mask[0, 10, 10:12] = True
  depth[0][mask[0]] = 0.5
  points, uv, occluded = correspond.reference_correspondences(depth, mask, K, T, 10, np.random.default_rng(0))
  assert points.shape == (10, 3) and set(np.round(uv[0, :, 0]).tolist()) <= {10.0, 11.0}
  np.testing.assert_array_equal(occluded[0], 0)
  np.testing.assert_array_equal(occluded[1], 1)

"""The ray caster against analytic scenes and the float64 reference; mesh loading, colours and errors."""
import os

import numpy as np
import pytest
import trimesh
from PIL import Image

from mixri_jax.geometry import camera, rotations
from mixri_jax.mesh import Mesh, load_mesh, save_mesh
from mixri_jax.render import Light, render_scene


def _camera(size, focal):
  return np.array([[focal, 0.0, (size - 1) / 2], [0.0, focal, (size - 1) / 2], [0.0, 0.0, 1.0]])


def _flat(mesh: trimesh.Trimesh) -> Mesh:
  return Mesh.from_trimesh(trimesh.Trimesh(mesh.vertices, mesh.faces, face_colors=[200, 100, 50, 255],
                                           process=False))


def test_tilted_plane_depth_and_mask_are_exact():
  half = 0.1
  quad = _flat(trimesh.Trimesh([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]],
                               [[0, 1, 2], [0, 2, 3]]))
  R = rotations.axis_angle_to_matrix(np.array([np.deg2rad(40.0), np.deg2rad(15.0), 0.0]))
  T = rotations.make_pose(R, np.array([0.01, -0.02, 0.6]))
  size, K = 128, _camera(128, 200.0)
  render = render_scene([quad], T[None], K, size, size)
  # Analytic: the ray d of each pixel meets the plane n . X = n . t at z = (n . t) / (n . d).
  rays = camera.pixel_rays(camera.pixel_centres(size, size), K)
  normal = R[:, 2]
  depth = (normal @ T[:3, 3]) / (rays @ normal)
  local = rotations.transform_points(rotations.invert_pose(T), rays * depth[..., None])
  inside = np.all(np.abs(local[..., :2]) < half, axis=-1)
  near_edge = np.abs(np.abs(local[..., :2]).max(axis=-1) - half) < 1e-4
  assert inside.sum() > 2000
  np.testing.assert_array_equal((render.instance == 0)[~near_edge], inside[~near_edge])
  assert np.abs(render.depth - depth)[inside].max() < 1e-5
  assert np.all(render.depth[render.instance < 0] == 0)
  # Mask area against the area of the projected quadrilateral (shoelace).
  corners = camera.project(rotations.transform_points(T, quad.vertices.astype(np.float64)), K)
  x, y = corners[:, 0], corners[:, 1]
  area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
  assert abs(inside.sum() - area) / area < 0.01


def test_sphere_depth_and_silhouette():
  radius, distance = 0.05, 0.4
  sphere = _flat(trimesh.creation.icosphere(subdivisions=6, radius=radius))
  size, focal = 160, 500.0
  K = _camera(size, focal)
  render = render_scene([sphere], rotations.make_pose(np.eye(3), np.array([0, 0, distance]))[None], K, size, size)
  rays = camera.pixel_rays(camera.pixel_centres(size, size), K)
  # Ray t d meets |X - c| = r where t^2 |d|^2 - 2 t (d . c) + |c|^2 - r^2 = 0; the nearer root is the depth.
  dc, dd = rays[..., 2] * distance, np.sum(rays ** 2, axis=-1)
  discriminant = dc ** 2 - dd * (distance ** 2 - radius ** 2)
  depth = (dc - np.sqrt(np.maximum(discriminant, 0))) / dd
  # Distance of each ray from the sphere's centre: away from the silhouette means well inside it.
  miss_distance = np.sqrt(np.maximum(distance ** 2 - dc ** 2 / dd, 0))
  core = miss_distance < 0.9 * radius
  assert core.sum() > 3000
  assert np.abs(render.depth - depth)[core].max() < 1e-5
  # The silhouette of a sphere on the optical axis is a circle of radius f r / sqrt(d^2 - r^2) pixels.
  circle = np.pi * (focal * radius / np.sqrt(distance ** 2 - radius ** 2)) ** 2
  assert abs((render.instance == 0).sum() - circle) / circle < 0.005
  # ...centred on the principal point ((W - 1) / 2, (H - 1) / 2): rays through pixel corners instead of
  # centres would move it by half a pixel.
  rows, cols = np.nonzero(render.instance == 0)
  np.testing.assert_allclose([cols.mean(), rows.mean()], camera.project(np.array([0, 0, distance]), K), atol=0.05)


def _two_object_scene():
  box = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
  box = Mesh.from_trimesh(trimesh.Trimesh(box.vertices, box.faces, vertex_colors=np.random.default_rng(0).integers(
      0, 255, (len(box.vertices), 4)), process=False))
  ball = _flat(trimesh.creation.icosphere(subdivisions=2, radius=0.05))
  tumble = rotations.axis_angle_to_matrix(np.array([0.4, -0.7, 0.2]))
  poses = np.stack([rotations.make_pose(tumble, np.array([-0.02, 0.0, 0.4])),
                    rotations.make_pose(np.eye(3), np.array([0.04, 0.01, 0.5]))])
  return [box, ball], poses


def test_embree_matches_float64_reference_with_occlusion():
  meshes, poses = _two_object_scene()
  K = np.array([[70.0, 0, 31.5], [0, 70.0, 23.5], [0, 0, 1]])
  light = Light(direction=(0.3, -0.5, -0.8), ambient=0.3, diffuse=0.7)
  fast = render_scene(meshes, poses, K, 48, 64, light=light)
  exact = render_scene(meshes, poses, K, 48, 64, light=light, backend='reference')
  # Both objects show, and the nearer one hides part of the other.
  assert set(np.unique(fast.instance)) == {-1, 0, 1}
  assert np.mean(fast.instance == exact.instance) > 0.995
  same = (fast.instance == exact.instance) & (fast.instance >= 0)
  assert np.abs(fast.depth - exact.depth)[same].max() < 1e-6
  assert np.abs(fast.rgb.astype(int) - exact.rgb)[same].max() <= 1
  alone = render_scene(meshes[1:], poses[1:], K, 48, 64)
  hidden = (alone.instance == 0) & (fast.instance == 0)
  assert hidden.sum() > 20 and np.all(alone.depth[hidden] > fast.depth[hidden])


def _textured_quad(texture):
  vertices = [[-0.05, -0.05, 0], [0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]]
  uv = [[0, 0], [1, 0], [1, 1], [0, 1]]
  visual = trimesh.visual.TextureVisuals(uv=np.array(uv, dtype=float), image=Image.fromarray(texture))
  return Mesh.from_trimesh(trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], visual=visual, process=False))


def test_texture_orientation_and_background():
  # Texture rows run top to bottom while v runs bottom to top; seen from a camera looking down -z with the
  # object's +y up in the image, the texture must appear upright and unmirrored.
  texture = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 0]]], dtype=np.uint8)
  quad = _textured_quad(np.repeat(np.repeat(texture, 8, axis=0), 8, axis=1))
  T = rotations.make_pose(np.diag([1.0, -1.0, -1.0]), np.array([0, 0, 0.3]))
  background = np.full((64, 64, 3), 7, dtype=np.uint8)
  render = render_scene([quad], T[None], _camera(64, 150.0), 64, 64, light=Light(ambient=1.0, diffuse=0.0),
                        background=background)
  np.testing.assert_array_equal(render.rgb[22, 22], texture[0, 0])
  np.testing.assert_array_equal(render.rgb[22, 41], texture[0, 1])
  np.testing.assert_array_equal(render.rgb[41, 22], texture[1, 0])
  np.testing.assert_array_equal(render.rgb[41, 41], texture[1, 1])
  np.testing.assert_array_equal(render.rgb[0, 0], [7, 7, 7])


def test_lambert_follows_light():
  quad = _flat(trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]]))
  T = rotations.make_pose(np.eye(3), np.array([0, 0, 1.0]))
  K = _camera(8, 4.0)
  head = render_scene([quad], T[None], K, 8, 8, light=Light(ambient=0.2, diffuse=0.6))
  slanted = render_scene([quad], T[None], K, 8, 8, light=Light(direction=(0.0, 0.6, -0.8), ambient=0.2, diffuse=0.6))
  np.testing.assert_array_equal(head.rgb[4, 4], np.round(np.array([200, 100, 50]) * 0.8))
  np.testing.assert_array_equal(slanted.rgb[4, 4], np.round(np.array([200, 100, 50]) * (0.2 + 0.6 * 0.8)))
  light = Light.random(np.random.default_rng(0))
  assert np.linalg.norm(light.direction) == pytest.approx(1.0) and light.direction[2] < 0


def _quad(half, z=0.0):
  return _flat(trimesh.Trimesh([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]],
                               [[0, 1, 2], [0, 2, 3]]))


def test_specular_highlight_is_blinn_phong():
  # A plane facing the camera under the headlight: at the centre pixel n = v = l, so n . h = 1 and the
  # highlight adds 255 * specular; at pixel u the view ray is (x, 0, 1), so n . h = cos(angle(v, l) / 2).
  light = Light(ambient=0.2, diffuse=0.4, specular=0.3, shininess=10.0)
  T = rotations.make_pose(np.eye(3), np.array([0, 0, 1.0]))
  size, focal = 33, 16.0
  render = render_scene([_quad(2.0)], T[None], _camera(size, focal), size, size, light=light)
  albedo = np.array([200, 100, 50])
  np.testing.assert_allclose(render.rgb[16, 16], np.clip(albedo * 0.6 + 255 * 0.3, 0, 255), atol=1)
  x = (26 - 16) / focal
  highlight = np.cos(np.arctan(x) / 2) ** 10.0
  np.testing.assert_allclose(render.rgb[16, 26], np.clip(albedo * 0.6 + 255 * 0.3 * highlight, 0, 255), atol=1)
  off = render_scene([_quad(2.0)], T[None], _camera(size, focal), size, size, light=Light(ambient=0.2, diffuse=0.4))
  np.testing.assert_array_equal(off.rgb[16, 16], np.round(albedo * 0.6))


@pytest.mark.parametrize('backend', ['embree', 'reference'])
def test_shadow_of_an_occluder_falls_where_the_light_ray_says(backend):
  # A receiver plane at z = 1 and a 0.2 m occluder at z = 0.5; light towards (0.6, 0, -0.8). A receiver point
  # p is in shadow where p + s l meets the occluder: s = 0.5 / 0.8, so p_x + 0.375 in [-0.1, 0.1].
  light = Light(direction=(0.6, 0.0, -0.8), ambient=0.3, diffuse=0.5)
  meshes = [_quad(3.0, z=0.5), _quad(0.1)]  # the receiver sits at z = 0.5 of its frame
  poses = np.stack([rotations.make_pose(np.eye(3), np.array([0, 0, 0.5])),
                    rotations.make_pose(np.eye(3), np.array([0, 0, 0.5]))])
  size, focal = 64, 20.0
  K = _camera(size, focal)
  render = render_scene(meshes, poses, K, size, size, light=light, backend=backend, shadows=True)
  plain = render_scene(meshes, poses, K, size, size, light=light, backend=backend)
  albedo = np.array([200, 100, 50])
  lit, dark = np.round(albedo * (0.3 + 0.5 * 0.8)), np.round(albedo * 0.3)
  row = 31  # y of the pixel centre row: (31 - 31.5) / 20 = -0.025 m at z = 1, inside the occluder's y span
  u_shadow = int(round(31.5 + focal * -0.375))  # the middle of the shadow, x = -0.375 m
  u_lit = int(round(31.5 + focal * 0.6))
  assert render.instance[row, u_shadow] == 0 and render.instance[row, u_lit] == 0
  np.testing.assert_array_equal(render.rgb[row, u_shadow], dark)
  np.testing.assert_array_equal(render.rgb[row, u_lit], lit)
  np.testing.assert_array_equal(plain.rgb[row, u_shadow], lit)
  # The occluder is lit (nothing between it and the light), and shadows change nothing else on it.
  np.testing.assert_array_equal(render.rgb[render.instance == 1], plain.rgb[render.instance == 1])
  # The shadowed receiver pixels are exactly those whose light ray meets the occluder (up to the pixel edge).
  rays = camera.pixel_rays(camera.pixel_centres(size, size), K)
  x_at_occluder = rays[..., 0] + 0.375
  y = rays[..., 1]
  expected = (np.abs(x_at_occluder) < 0.1) & (np.abs(y) < 0.1) & (render.instance == 0)
  edge = (np.abs(np.abs(x_at_occluder) - 0.1) < 0.03) | (np.abs(np.abs(y) - 0.1) < 0.03)
  shadowed = (render.rgb == dark).all(axis=-1) & (render.instance == 0)
  np.testing.assert_array_equal(shadowed[~edge], expected[~edge])


def test_mesh_save_load_round_trip(tmp_path):
  texture = np.random.default_rng(0).integers(0, 255, (16, 16, 3)).astype(np.uint8)
  quad = _textured_quad(texture)
  path = os.path.join(tmp_path, 'quad.obj')
  save_mesh(quad, path)
  assert sorted(os.listdir(tmp_path)) == ['quad.mtl', 'quad.obj', 'quad.png']
  loaded = load_mesh(path, scale=10.0)
  np.testing.assert_allclose(loaded.vertices, quad.vertices * 10, atol=1e-6)
  np.testing.assert_array_equal(loaded.texture, texture)
  np.testing.assert_allclose(loaded.uv, quad.uv, atol=1e-6)
  assert loaded.radius == pytest.approx(10 * quad.radius, rel=1e-6)


def test_mesh_errors_name_the_file(tmp_path):
  with pytest.raises(FileNotFoundError, match='missing.ply'):
    load_mesh(os.path.join(tmp_path, 'missing.ply'))
  for name, content in (('empty.obj', ''), ('garbage.ply', 'not a mesh')):
    path = os.path.join(tmp_path, name)
    with open(path, 'w') as handle:
      handle.write(content)
    with pytest.raises(ValueError, match=name):
      load_mesh(path)
  plain = os.path.join(tmp_path, 'plain.ply')
  trimesh.creation.box().export(plain)
  with pytest.warns(UserWarning, match='flat colour'):
    mesh = load_mesh(plain)
  assert mesh.vertex_colors is not None


def test_textured_mesh_covering_many_pixels():
  """More hits than cv2.remap's 32767-row limit on its maps (a near textured object at 640x480)."""
  box = trimesh.creation.box((0.4, 0.4, 0.01))
  texture = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
  uv = (box.vertices[:, :2] / 0.4 + 0.5).astype(np.float32)
  mesh = Mesh(box.vertices.astype(np.float32), box.faces, uv=uv, texture=texture)
  K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
  pose = np.eye(4)
  pose[2, 3] = 0.5
  out = render_scene([mesh], pose[None], K, 480, 640)
  assert (out.instance == 0).sum() > 40000
  assert out.rgb[out.instance == 0].std() > 10  # textured, not flat

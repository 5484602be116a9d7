"""Reference banks: view geometry, compact storage, FPS selection, and direct rendering of selected views."""
import os

import numpy as np
import pytest
import trimesh

from mixri_jax.geometry import camera, rotations
from mixri_jax.geometry.icosphere import icosphere
from mixri_jax.mesh import Mesh
from mixri_jax.datasets.references import RefBank, render_bank, render_views, select_views, view_cameras

SIZE = 64  # small views keep the 162-view bank fast; the geometry does not depend on the size


@pytest.fixture(scope='module')
def sphere():
  """An off-centre sphere with vertex colours: its bounding sphere is (almost exactly) itself."""
  mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
  colours = np.random.default_rng(0).integers(0, 255, (len(mesh.vertices), 4))
  return Mesh.from_trimesh(trimesh.Trimesh(mesh.vertices + [0.01, -0.02, 0.03], mesh.faces,
                                           vertex_colors=colours, process=False))


@pytest.fixture(scope='module')
def bank(sphere):
  return render_bank(sphere, size=SIZE)


def test_bank_views_frame_the_bounding_sphere(sphere, bank):
  assert len(bank) == 162
  assert bank.rgb.shape == (162, SIZE, SIZE, 3) and bank.rgb.dtype == np.uint8
  assert bank.depth.dtype == np.float32 and bank.mask.dtype == bool
  # Each camera sits on its icosphere direction, at 5 radii from the centre, which projects onto the
  # principal point ((size - 1) / 2, (size - 1) / 2): the image centre in the pixel convention.
  directions = icosphere(2)[0]
  centres = rotations.invert_pose(bank.T_m2c.astype(np.float64))[:, :3, 3]
  np.testing.assert_allclose(centres, sphere.centre + 5 * sphere.radius * directions, atol=1e-6)
  in_camera = rotations.transform_points(bank.T_m2c.astype(np.float64), np.broadcast_to(sphere.centre, (162, 1, 3)))
  np.testing.assert_allclose(camera.project(in_camera[:, 0], bank.K[0].astype(np.float64)), (SIZE - 1) / 2,
                             atol=1e-4)
  # The sphere's silhouette touches the four edges of every view and fills the inscribed disc.
  for edge in (bank.mask[:, 0, :], bank.mask[:, -1, :], bank.mask[:, :, 0], bank.mask[:, :, -1]):
    assert edge.any(axis=1).all()
  area = bank.mask.sum(axis=(1, 2))
  assert np.all(np.abs(area - np.pi * (SIZE / 2) ** 2) < 0.02 * np.pi * (SIZE / 2) ** 2)
  assert np.all(bank.rgb[~bank.mask] == 0) and np.all(bank.depth[~bank.mask] == 0)


def test_save_load_round_trip(bank, tmp_path):
  path = os.path.join(tmp_path, 'obj_000001.npz')
  bank.save(path)
  bank.save(path)  # overwrites through a rename, leaving no temporary file behind
  assert os.listdir(tmp_path) == ['obj_000001.npz']
  loaded = RefBank.load(path)
  np.testing.assert_array_equal(loaded.rgb, bank.rgb)
  np.testing.assert_array_equal(loaded.mask, bank.mask)
  np.testing.assert_array_equal(loaded.K, bank.K)
  np.testing.assert_array_equal(loaded.T_m2c, bank.T_m2c)
  # uint16 depth in steps of max / 65535: well under a micrometre for this object.
  assert np.abs(loaded.depth - bank.depth).max() < 0.5 * bank.depth.max() / 65535 + 1e-7
  assert np.all(loaded.depth[~bank.mask] == 0) and np.all(loaded.depth[bank.mask] > 0)
  with np.load(path, allow_pickle=False) as data:
    assert data['depth'].dtype == np.uint16 and data['mask'].size == bank.mask.size // 8


def test_load_errors_name_the_file(tmp_path):
  with pytest.raises(FileNotFoundError, match='missing.npz'):
    RefBank.load(os.path.join(tmp_path, 'missing.npz'))
  broken = os.path.join(tmp_path, 'broken.npz')
  with open(broken, 'wb') as handle:
    handle.write(b'not a zip file')
  with pytest.raises(ValueError, match='broken.npz'):
    RefBank.load(broken)


def test_select_views_is_seeded_and_spread(bank):
  chosen = select_views(bank.T_m2c, 12, np.random.default_rng(7))
  np.testing.assert_array_equal(chosen, select_views(bank.T_m2c, 12, np.random.default_rng(7)))
  assert len(set(chosen.tolist())) == 12
  starts = {int(select_views(bank.T_m2c, 12, np.random.default_rng(seed))[0]) for seed in range(10)}
  assert len(starts) > 5
  R = bank.T_m2c[chosen, :3, :3].astype(np.float64)
  spread = rotations.out_of_plane_distance(R[:, None], R[None, :]) + np.eye(12)
  assert spread.min() * 180 > 45.0
  with pytest.raises(ValueError, match=f'num_refs={len(bank) + 1}: the bank has only {len(bank)} views'):
    select_views(bank.T_m2c, len(bank) + 1, np.random.default_rng(7))
  assert len(bank.take(chosen)) == 12


def test_rendering_selected_views_directly_matches_the_bank(sphere, bank):
  """Deployment renders the S chosen views without a bank: the same cameras and images as the bank's."""
  directions = icosphere(2)[0]
  _, T_m2c = view_cameras(sphere, directions, SIZE)
  chosen = select_views(T_m2c, 12, np.random.default_rng(3))
  np.testing.assert_array_equal(chosen, select_views(bank.T_m2c, 12, np.random.default_rng(3)))
  direct = render_views(sphere, directions[chosen], size=SIZE)
  expected = bank.take(chosen)
  for name in ('rgb', 'depth', 'mask', 'K', 'T_m2c'):
    np.testing.assert_array_equal(getattr(direct, name), getattr(expected, name))
  with pytest.raises(ValueError):
    view_cameras(sphere, directions, SIZE, distance_factor=1.0)

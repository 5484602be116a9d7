"""Scenes closer to photographs and training on user meshes: mesh folders with splits and units, the mix of
scans and generated objects, ground plane, cast shadows, real texture maps, and the query crop's camera
augmentations."""
import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from mixri_jax import mesh as mesh_lib
from mixri_jax.config import load_config
from mixri_jax.datasets.engine import objects, scenes, synthetic
from mixri_jax.datasets.input import augment
from mixri_jax.datasets.preparation import embedded

REPOSITORY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope='module')
def scan_folder(tmp_path_factory):
  """Five 'scans' (generated objects saved as OBJ, in millimetres), one sub-folder each, with objects.json."""
  folder = tmp_path_factory.mktemp('scans')
  rows = []
  for i in range(5):
    mesh = objects.make_object(100 + i, texture_size=16)
    mesh = dataclasses.replace(mesh, vertices=mesh.vertices * np.float32(1000))
    os.makedirs(folder / f'scan_{i}')
    mesh_lib.save_mesh(mesh, str(folder / f'scan_{i}' / 'model.obj'))
    rows.append({'name': f'scan_{i}', 'split': 'test' if i == 4 else 'train'})
  (folder / 'objects.json').write_text(json.dumps(rows))
  return str(folder)


def test_a_mesh_folder_keeps_the_split_objects_json_names_in_the_stated_units(scan_folder):
  train = synthetic.user_meshes(scan_folder, 'train', 'mm', folder_split='train', first_id=7)
  assert sorted(train) == [7, 8, 9, 10]
  assert [os.path.basename(os.path.dirname(m.name)) for m in train.values()] == [f'scan_{i}' for i in range(4)]
  assert max(np.ptp(m.vertices, axis=0).max() for m in train.values()) == pytest.approx(objects.OBJECT_SIZE, rel=1e-3)
  test = synthetic.user_meshes(scan_folder, 'test', 'mm', folder_split='test')
  assert sorted(test) == [synthetic.TEST_START]
  with pytest.raises(ValueError, match='no objects of split'):
    synthetic.user_mesh_paths(scan_folder, 'val')
  with pytest.raises(ValueError, match='units'):
    synthetic.user_meshes(scan_folder, 'train', 'inch')


def test_a_broken_objects_json_or_mesh_is_a_one_line_error_naming_the_file(tmp_path, scan_folder):
  folder = tmp_path / 'bad'
  os.makedirs(folder / 'a')
  (folder / 'a' / 'model.obj').write_text('v 0 0 0\nf 1 2 3\n')  # a face past the vertices
  (folder / 'objects.json').write_text('{"name": "a"}')
  with pytest.raises(ValueError, match='objects.json'):
    synthetic.user_mesh_paths(str(folder), 'train')
  result = subprocess.run([sys.executable, 'data/make_synthetic.py', '--kind', 'bop', '--out', str(tmp_path / 'o'),
                           '--meshes', str(folder)], cwd=REPOSITORY, capture_output=True, text=True)
  assert result.returncode != 0
  lines = result.stderr.strip().splitlines()
  assert len(lines) == 1 and 'model.obj' in lines[0], result.stderr


def test_object_weights_set_the_share_of_scans_in_scenes():
  meshes = {1: None, 2: None, 3: None, 50_001: None}
  weights = synthetic.object_weights(meshes, {50_001}, 0.75)
  assert weights[50_001] == pytest.approx(0.75) and weights[1] == pytest.approx(0.25 / 3)
  assert synthetic.object_weights({1: None}, set(), 0.5) is None
  with pytest.raises(ValueError, match=r'\[0, 1\]'):
    synthetic.object_weights(meshes, {50_001}, 1.5)
  # In scenes of one object, the share of the scan follows its weight.
  generated = synthetic.generated_meshes(0, [1, 2, 3, 50_001], texture_size=16)
  config = scenes.SceneConfig(height=30, width=40, objects=(1, 1), distractors=(0, 0), texture_size=16,
                              object_weights=weights)
  picks = [scenes.render_random_scene(np.random.default_rng(i), generated, 'k', config).instances[0].obj_id
           for i in range(120)]
  assert 0.6 < np.mean(np.array(picks) == 50_001) < 0.9


def _scene(config, seed=3):
  meshes = synthetic.generated_meshes(0, [1, 2, 3], texture_size=16)
  return scenes.render_random_scene(np.random.default_rng(seed), meshes, 'k', config)


def test_shadows_only_darken_and_change_neither_geometry_nor_masks():
  light = scenes.Light(direction=(0.5, -0.3, -0.81), ambient=0.3, diffuse=0.7)
  plain = scenes.SceneConfig(height=90, width=120, objects=(3, 3), distractors=(1, 1), texture_size=16, light=light,
                             ground=1.0)
  lit, shadowed = _scene(plain), _scene(dataclasses.replace(plain, shadows=True))
  np.testing.assert_array_equal(lit.depth, shadowed.depth)
  for a, b in zip(lit.instances, shadowed.instances):
    np.testing.assert_array_equal(a.mask_visib, b.mask_visib)
  difference = shadowed.rgb.astype(int) - lit.rgb.astype(int)
  assert difference.max() <= 0 and (difference < 0).any(axis=-1).mean() > 0.01


def test_the_ground_lies_under_every_object_and_fills_the_bottom_of_the_image():
  config = scenes.SceneConfig(height=90, width=120, objects=(3, 3), distractors=(0, 0), texture_size=16, ground=1.0)
  floating = _scene(dataclasses.replace(config, ground=0.0))
  grounded = _scene(config)
  background = np.all([~i.mask_visib for i in grounded.instances], axis=0)
  # Same objects and poses; the ground is nearer than the wall, and nearer at the bottom than higher up.
  for a, b in zip(floating.instances, grounded.instances):
    np.testing.assert_array_equal(a.T_m2c, b.T_m2c)
  assert (grounded.depth <= floating.depth + 1e-6).all()
  bottom = grounded.depth[-1][background[-1]]
  assert bottom.size and bottom.max() < floating.depth[-1][background[-1]].min()


def test_scan_textures_texture_background_and_distractors():
  pool = (np.full((64, 64, 3), (10, 200, 30), np.uint8),)
  config = scenes.SceneConfig(height=60, width=80, objects=(1, 1), distractors=(2, 2), texture_size=16,
                              texture_pool=pool, light=scenes.Light(ambient=1.0, diffuse=0.0))
  scene = _scene(config)
  background = np.all([~i.mask_visib for i in scene.instances], axis=0)
  colours = scene.rgb[background].reshape(-1, 3)
  assert (np.abs(colours.astype(int) - (10, 200, 30)).max(axis=1) <= 1).mean() > 0.95


def test_the_embedded_set_mixes_the_training_scans_and_validates_on_the_last(scan_folder, tmp_path):
  plain = load_config('configs/tiny.py', {'data.synthetic_dir': str(tmp_path)})
  assert '-scans' not in embedded.scene_name(plain) and '-g' not in embedded.scene_name(plain)
  config = load_config('configs/tiny.py', {'data.synthetic_dir': str(tmp_path), 'data.scan_dir': scan_folder,
                                           'data.scan_units': 'mm', 'data.scan_val_objects': 1,
                                           'data.synthetic_shadows': True, 'data.synthetic_scan_textures': True})
  assert '-scans4x' in embedded.scene_name(config)
  train, scene = embedded.split_meshes(config, 'train', progress=False)
  val, _ = embedded.split_meshes(config, 'val', progress=False)
  first = synthetic.TRAIN_START + synthetic.USER_ID_OFFSET
  assert [i for i in sorted(train) if i >= first] == [first, first + 1, first + 2]
  assert [i for i in sorted(val) if i > synthetic.VAL_START + synthetic.USER_ID_OFFSET - 1] == \
      [synthetic.VAL_START + synthetic.USER_ID_OFFSET]
  textured = [train[i].texture for i in sorted(train) if i >= first and train[i].texture is not None]
  assert textured and len(scene.texture_pool) == len(textured) and scene.shadows
  assert sum(scene.object_weights.values()) == pytest.approx(1)
  assert not embedded.scene_config(config, photographic=False).shadows  # the test set stays as it was
  with pytest.raises(ValueError, match='scan_val_objects'):
    embedded.scan_paths(load_config('configs/tiny.py', {'data.scan_dir': scan_folder, 'data.scan_val_objects': 4}),
                        'val')


def _crop(seed=0):
  rng = np.random.default_rng(seed)
  crop = rng.integers(60, 200, (32, 32, 3)).astype(np.uint8)
  crop[:6] = 0  # masked background
  return crop


def test_camera_augmentations_keep_the_masked_background_and_are_pure_in_their_rng():
  crop = _crop()
  outs = [augment.sensor(crop, np.random.default_rng(i)) for i in range(30)]
  assert all((out[:6] == 0).all() for out in outs)
  assert sum(not np.array_equal(out, crop) for out in outs) > 20
  np.testing.assert_array_equal(augment.sensor(crop, np.random.default_rng(5)), outs[5])


def test_mild_query_augmentations_leave_crops_recognisable_where_gigapose_saturates_them():
  crop = _crop()

  def saturated(out):
    return ((out[6:] == 0) | (out[6:] == 255)).all(axis=-1).mean()
  mild = [saturated(augment.augment_query(crop, np.random.default_rng(i), 1.0, ranges='mild')) for i in range(100)]
  gigapose = [saturated(augment.augment_query(crop, np.random.default_rng(i), 1.0)) for i in range(100)]
  assert max(mild) < 0.05 and max(gigapose) > 0.5

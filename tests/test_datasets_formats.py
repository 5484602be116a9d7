"""Training-data layouts: two-scene fixtures in MegaPose-GSO (BOP) and gso_1M layouts round-trip; bad input
gives one-line errors that name the file."""
import dataclasses
import io
import json
import os
import shutil
import tarfile

import numpy as np
import pytest

from corrupt import store_masks_as_bop_toolkit
from mixri_jax import files
from mixri_jax import mesh as mesh_lib
from mixri_jax.datasets.formats import cnos, gso_1m, megapose_gso, records
from mixri_jax.datasets.engine import objects
from mixri_jax.geometry.rotations import make_pose, matrix_to_quaternion, random_rotation

HEIGHT, WIDTH = 30, 40


def _fixture_scenes(seed=0):
  """Two scenes of two and one instances with random poses, masks, depth and colours."""
  rng = np.random.default_rng(seed)
  result = []
  for index, obj_ids in enumerate([(1, 2), (2,)]):
    K = np.array([[50.0 + index, 0, 19.5], [0, 51.0, 14.5], [0, 0, 1]])
    depth = np.where(rng.uniform(size=(HEIGHT, WIDTH)) < 0.2, 0, rng.uniform(0.3, 2.0, (HEIGHT, WIDTH)))
    instances = []
    for obj_id in obj_ids:
      mask = rng.uniform(size=(HEIGHT, WIDTH)) < 0.4
      mask_visib = mask & (rng.uniform(size=(HEIGHT, WIDTH)) < 0.7)
      pose = make_pose(random_rotation(rng), rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.8])
      instances.append(records.Instance(obj_id, pose, mask_visib, mask_visib.sum() / mask.sum(), mask))
    result.append(records.Scene(key=f'000000_{index:06d}', K=K, depth=depth.astype(np.float32),
                                rgb=rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8), instances=instances))
  return result


def _write_megapose_gso(root, scene_list):
  megapose_gso.write_shard(str(root), 0, scene_list, rgb_extension='.png')
  megapose_gso.write_key_to_shard(str(root), {s.key: 0 for s in scene_list})
  meshes = {obj_id: objects.make_object(objects.object_seed(0, obj_id), texture_size=16) for obj_id in (1, 2)}
  megapose_gso.write_models(str(root), meshes)
  return meshes


def test_megapose_gso_round_trip(tmp_path):
  written = _fixture_scenes()
  meshes = _write_megapose_gso(tmp_path, written)
  dataset = megapose_gso.MegaPoseGSO(str(tmp_path))
  assert dataset.shards == [0] and sorted(dataset.objects) == [1, 2]
  read = list(dataset.iter_shard(0, amodal_masks=True))
  assert [s.key for s in read] == [s.key for s in written]
  for a, b in zip(written, read):
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_allclose(a.K, b.K)
    np.testing.assert_allclose(a.depth, b.depth, atol=0.06e-3)  # 0.1 mm depth units
    assert [i.obj_id for i in a.instances] == [i.obj_id for i in b.instances]
    for x, y in zip(a.instances, b.instances):
      np.testing.assert_allclose(x.T_m2c, y.T_m2c, atol=1e-12)
      np.testing.assert_array_equal(x.mask_visib, y.mask_visib)
      np.testing.assert_array_equal(x.mask, y.mask)
      assert x.visib_fract == pytest.approx(y.visib_fract)
  np.testing.assert_allclose(dataset.read(written[1].key).instances[0].T_m2c, written[1].instances[0].T_m2c)
  loaded = dataset.load_mesh(2)  # normalised on disk (longest side 2), metres after MESH_SCALE
  np.testing.assert_allclose(loaded.vertices, meshes[2].vertices, atol=1e-6)
  assert np.ptp(loaded.vertices, axis=0).max() == pytest.approx(objects.OBJECT_SIZE, rel=1e-5)


def _write_gso_1m(root, scene_list, gso_ids):
  """The fixture in gso_1M's layout: one tar, depth in mm (depth_scale 1000), a segmentation of unique ids."""
  rng = np.random.default_rng(1)
  with open(os.path.join(root, 'infos.json'), 'w') as f:
    json.dump({'depth_scale': 1000}, f)
  samples = []
  for scene in scene_list:
    T_c2w = make_pose(random_rotation(rng), rng.uniform(-1, 1, 3))
    segmentation = np.zeros((HEIGHT, WIDTH), np.uint16)
    datas = []
    for unique_id, instance in enumerate(scene.instances, start=1):
      segmentation[instance.mask_visib] = unique_id
      T_o2w = T_c2w @ instance.T_m2c
      datas.append({'label': f'gso_{gso_ids[instance.obj_id]}', 'unique_id': unique_id,
                    'visib_fract': instance.visib_fract, 'bbox_modal': [0, 0, 1, 1], 'bbox_amodal': [0, 0, 1, 1],
                    'TWO': [matrix_to_quaternion(T_o2w[:3, :3]).tolist(), T_o2w[:3, 3].tolist()]})
    camera = {'K': scene.K.tolist(), 'resolution': [HEIGHT, WIDTH],
              'TWC': [matrix_to_quaternion(T_c2w[:3, :3]).tolist(), T_c2w[:3, 3].tolist()]}
    samples.append((scene.key, {
        'rgb.png': records.encode_image(scene.rgb, '.png'),
        'depth.png': records.encode_image(np.round(scene.depth * 1000).astype(np.uint16), '.png'),
        'segmentation.png': records.encode_image(segmentation, '.png'),
        'infos.json': json.dumps({'scene_id': 0, 'view_id': scene.key}).encode(),
        'object_datas.json': json.dumps(datas).encode(), 'camera_data.json': json.dumps(camera).encode()}))
  records.write_tar_samples(os.path.join(root, '00000000.tar'), samples)


def test_gso_1m_round_trip(tmp_path):
  written = _fixture_scenes(seed=3)
  for scene in written:  # a segmentation map holds one id per pixel: make the visible masks disjoint
    taken = np.zeros((HEIGHT, WIDTH), bool)
    for instance in scene.instances:
      instance.mask_visib &= ~taken
      taken |= instance.mask_visib
  models = tmp_path / 'models_normalized'
  mesh = objects.make_object(0, texture_size=16)
  normalised = dataclasses.replace(mesh, vertices=mesh.vertices * 10)  # longest side 2
  for gso_id in ('alpha', 'beta'):
    os.makedirs(models / gso_id / 'meshes')
    mesh_lib.save_mesh(normalised, str(models / gso_id / 'meshes' / 'model.obj'))
  _write_gso_1m(str(tmp_path), written, {1: 'alpha', 2: 'beta'})  # ids from the sorted folder names
  dataset = gso_1m.Gso1M(str(tmp_path), str(models))
  read = list(dataset.iter_shard(dataset.shards[0]))
  assert [s.key for s in read] == [s.key for s in written]
  for a, b in zip(written, read):
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_allclose(a.K, b.K)
    np.testing.assert_allclose(a.depth, b.depth, atol=0.6e-3)  # mm depth units
    assert [i.obj_id for i in a.instances] == [i.obj_id for i in b.instances]
    for x, y in zip(a.instances, b.instances):
      np.testing.assert_allclose(x.T_m2c, y.T_m2c, atol=1e-9)
      np.testing.assert_array_equal(x.mask_visib, y.mask_visib)
  np.testing.assert_allclose(dataset.load_mesh(2).vertices, mesh.vertices, atol=1e-6)


def test_truncated_tar_names_the_file(tmp_path):
  _write_megapose_gso(tmp_path, _fixture_scenes())
  path = tmp_path / megapose_gso.WEB_DIR / megapose_gso.shard_name(0)
  data = path.read_bytes()
  path.write_bytes(data[:len(data) // 2])
  with pytest.raises(files.FormatError, match=str(path)) as error:
    list(megapose_gso.MegaPoseGSO(str(tmp_path)).iter_shard(0))
  assert '\n' not in str(error.value)


def test_json_without_a_required_key_names_the_file(tmp_path):
  written = _fixture_scenes()
  _write_megapose_gso(tmp_path, written)
  path = tmp_path / megapose_gso.WEB_DIR / megapose_gso.shard_name(0)
  members = dict(records.iter_tar_samples(str(path)))
  first = written[0].key
  camera = json.loads(members[first]['camera.json'])
  del camera['cam_K']
  members[first]['camera.json'] = json.dumps(camera).encode()
  records.write_tar_samples(str(path), list(members.items()))
  with pytest.raises(files.FormatError, match=rf"{path}:{first}.camera.json: missing required key 'cam_K'"):
    list(megapose_gso.MegaPoseGSO(str(tmp_path)).iter_shard(0))
  os.remove(tmp_path / 'gso_models.json')
  web = tmp_path / megapose_gso.WEB_DIR
  with pytest.raises(files.MissingFileError,
                     match=f'^{web / "gso_models.json"}: no such file \\(nor {tmp_path / "gso_models.json"}\\)$'):
    megapose_gso.MegaPoseGSO(str(tmp_path))


def test_missing_mesh_names_the_file(tmp_path):
  _write_megapose_gso(tmp_path, _fixture_scenes())
  dataset = megapose_gso.MegaPoseGSO(str(tmp_path))
  os.remove(dataset.mesh_path(1))
  with pytest.raises(FileNotFoundError, match=dataset.mesh_path(1)) as error:
    dataset.load_mesh(1)
  assert '\n' not in str(error.value)


def test_tar_members_group_by_key(tmp_path):
  path = tmp_path / 'a.tar'
  with tarfile.open(path, 'w') as tar:
    for name in ['k1.rgb.png', 'k1.gt.json', 'k2.rgb.png']:
      info = tarfile.TarInfo(name)
      info.size = 1
      tar.addfile(info, io.BytesIO(b'x'))
  assert [(k, sorted(s)) for k, s in records.iter_tar_samples(str(path))] == [
      ('k1', ['gt.json', 'rgb.png']), ('k2', ['rgb.png'])]


def test_masks_that_bop_toolkit_stored_inverted_are_flipped_back(tmp_path):
  written = _fixture_scenes()
  for scene in written:  # only the first instance touches the top-left corner, as seen and as a whole
    for index, instance in enumerate(scene.instances):
      instance.mask[0, 0] = instance.mask_visib[0, 0] = scene is written[0] and index == 0
  _write_megapose_gso(tmp_path, written)
  shard = tmp_path / megapose_gso.WEB_DIR / megapose_gso.shard_name(0)
  store_masks_as_bop_toolkit(shard)  # as the BOP conversion stores them: the first instance's masks inverted
  stored = json.loads(dict(records.iter_tar_samples(str(shard)))[written[0].key]['mask_visib.json'])
  assert cnos.rle_decode(stored['0'])[0, 0] == 0 and cnos.rle_decode(stored['1'])[0, 0] == 0
  read = list(megapose_gso.MegaPoseGSO(str(tmp_path)).iter_shard(0, amodal_masks=True))
  for a, b in zip(written, read):
    for x, y in zip(a.instances, b.instances):
      np.testing.assert_array_equal(x.mask_visib, y.mask_visib)
      np.testing.assert_array_equal(x.mask, y.mask)
  assert [[i.mask_flipped for i in scene.instances] for scene in read] == [[True, False], [False]]


@pytest.mark.parametrize('layout', ['BOP', "GigaPose's copy"])
@pytest.mark.parametrize('opened_at', ['root', 'train_pbr_web'])
def test_both_hosted_layouts_open_at_either_folder(tmp_path, layout, opened_at):
  written = _fixture_scenes()
  meshes = _write_megapose_gso(tmp_path, written)
  web = tmp_path / megapose_gso.WEB_DIR
  if layout != 'BOP':  # gso_models.json inside train_pbr_web/, the meshes in google_scanned_objects/
    os.rename(tmp_path / 'gso_models.json', web / 'gso_models.json')
    os.makedirs(tmp_path / 'google_scanned_objects')
    os.rename(tmp_path / 'models_normalized', tmp_path / 'google_scanned_objects' / 'models_normalized')
  dataset = megapose_gso.MegaPoseGSO(str(tmp_path if opened_at == 'root' else web))
  assert sorted(dataset.objects) == [1, 2] and not dataset.without_mesh
  np.testing.assert_allclose(dataset.load_mesh(2).vertices, meshes[2].vertices, atol=1e-6)
  assert [s.key for s in dataset.iter_shard(0)] == [s.key for s in written]


def test_objects_of_the_mapping_without_a_mesh_are_left_out_with_one_warning(tmp_path, caplog):
  _write_megapose_gso(tmp_path, _fixture_scenes())
  rows = json.loads((tmp_path / 'gso_models.json').read_text())
  rows += [{'obj_id': 3 + i, 'gso_id': f'never_normalised_{i}'} for i in range(4)]  # as make_gso_ids.py numbers
  (tmp_path / 'gso_models.json').write_text(json.dumps(rows))
  with caplog.at_level('WARNING'):
    dataset = megapose_gso.MegaPoseGSO(str(tmp_path))
  assert sorted(dataset.objects) == [1, 2] and sorted(dataset.without_mesh) == [3, 4, 5, 6]
  warnings = [r.getMessage() for r in caplog.records if r.levelname == 'WARNING']
  assert len(warnings) == 1 and warnings[0].startswith(f'{dataset.models_dir}: 4 of the 6 objects of '
                                                       f'{tmp_path / "gso_models.json"} have no mesh')
  assert '3 (never_normalised_0), 4 (never_normalised_1), 5 (never_normalised_2), ...' in warnings[0]
  with pytest.raises(FileNotFoundError, match=f'{dataset.mesh_path(3)}: no such mesh file'):
    dataset.load_mesh(3)
  for row in rows[:2]:
    shutil.rmtree(tmp_path / 'models_normalized' / row['gso_id'])
  with pytest.raises(files.FormatError, match=f'^{dataset.models_dir}: none of the 6 objects'):
    megapose_gso.MegaPoseGSO(str(tmp_path))


def test_gso_1m_objects_get_the_ids_of_the_hosted_mapping_found_beside_its_models(tmp_path, caplog):
  written = _fixture_scenes(seed=3)
  gso = tmp_path / 'MegaPose-GSO'  # as the BOP download lays it out, numbered from 0 over every scan
  models = gso / 'google_scanned_objects' / 'models_normalized'
  mesh = objects.make_object(0, texture_size=16)
  for gso_id in ('alpha', 'beta'):
    os.makedirs(models / gso_id / 'meshes')
    mesh_lib.save_mesh(dataclasses.replace(mesh, vertices=mesh.vertices * 10), str(models / gso_id / 'meshes' /
                                                                                   'model.obj'))
  mapping = [{'obj_id': 0, 'gso_id': 'beta'}, {'obj_id': 1, 'gso_id': 'aardvark'}, {'obj_id': 2, 'gso_id': 'alpha'}]
  (gso / 'gso_models.json').write_text(json.dumps(mapping))
  root = tmp_path / 'gso_1M'
  os.makedirs(root)
  _write_gso_1m(str(root), written, {1: 'alpha', 2: 'beta'})
  dataset = gso_1m.Gso1M(str(root), str(models))
  assert dataset.objects == {0: 'beta', 2: 'alpha'} and dataset.without_mesh == {1: 'aardvark'}
  read = list(dataset.iter_shard(dataset.shards[0]))
  hosted = {1: 2, 2: 0}  # the written ids 1, 2 are alpha, beta
  assert [[i.obj_id for i in s.instances] for s in read] == [[hosted[i.obj_id] for i in s.instances] for s in written]
  os.remove(gso / 'gso_models.json')
  with caplog.at_level('WARNING'):
    assert gso_1m.Gso1M(str(root), str(models)).objects == {1: 'alpha', 2: 'beta'}  # the sorted folder names
  assert 'object ids are 1, 2, ... over its sorted folder names, not the ids of' in caplog.text

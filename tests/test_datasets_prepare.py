"""Synthetic objects and scenes, and prepared samples: correspondences agree with the pose and with the
pixels; preparation is atomic and resumable."""
import os
import subprocess
import sys

import numpy as np
import pytest
from array_record.python import array_record_module

from mixri_jax.datasets import references
from mixri_jax.config import load_config
from mixri_jax.datasets.engine import objects, scenes, synthetic, textures
from mixri_jax.datasets.formats import shards
from mixri_jax.datasets.preparation import prepare
from mixri_jax.geometry import camera, rotations
from mixri_jax.geometry.rotations import transform_points
from mixri_jax.mesh import Mesh
from mixri_jax.render import Light, render_scene

import gcs_emulator

FLAT = Light(ambient=1.0, diffuse=0.0)  # colour = albedo: the same surface looks the same in every view


def test_objects_are_pure_functions_of_their_seed():
  a, b = (objects.make_object(objects.object_seed(7, 3), texture_size=16) for _ in range(2))
  np.testing.assert_array_equal(a.vertices, b.vertices)
  np.testing.assert_array_equal(a.texture if a.texture is not None else a.vertex_colors,
                                b.texture if b.texture is not None else b.vertex_colors)
  c = objects.make_object(objects.object_seed(7, 4), texture_size=16)
  assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)
  for obj_id in range(1, 9):
    mesh = objects.make_object(objects.object_seed(0, obj_id), texture_size=16)
    assert np.ptp(mesh.vertices, axis=0).max() == pytest.approx(objects.OBJECT_SIZE, rel=1e-5)
    np.testing.assert_allclose(mesh.centre, 0, atol=1e-6)


def test_split_id_ranges_are_disjoint():
  ids = {split: set(synthetic.object_ids(split, 100_000)) for split in ('train', 'val', 'test')}
  assert not ids['train'] & ids['val'] and not ids['train'] & ids['test'] and not ids['val'] & ids['test']
  with pytest.raises(ValueError):
    synthetic.object_ids('train', 100_001)


def test_scene_masks_and_depth_agree_with_a_full_render():
  meshes = synthetic.generated_meshes(0, [1, 2, 3], texture_size=16)
  config = scenes.SceneConfig(height=60, width=80, objects=(3, 3), texture_size=16)
  scene = scenes.render_random_scene(np.random.default_rng(0), meshes, 'k', config)
  assert scene.rgb.shape == (60, 80, 3) and scene.depth.shape == (60, 80)
  for instance in scene.instances:
    alone = render_scene([meshes[instance.obj_id]], instance.T_m2c[None], scene.K, 60, 80)
    np.testing.assert_array_equal(instance.mask, alone.instance == 0)  # the windowed amodal render
    assert not (instance.mask_visib & ~instance.mask).any()
    assert instance.visib_fract == pytest.approx(instance.mask_visib.sum() / max(instance.mask.sum(), 1))
    np.testing.assert_allclose(scene.depth[instance.mask_visib], alone.depth[instance.mask_visib], atol=1e-5)


def _smooth_object():
  """A generated shape with a smooth texture, so that colours can be compared after resampling."""
  mesh = objects.make_object(objects.object_seed(1, 1), texture_size=16)
  while mesh.texture is None:
    mesh = objects.make_object(objects.object_seed(1, mesh.vertices.shape[0]), texture_size=16)
  texture = textures.random_texture(np.random.default_rng(0), 256, 'gradient')
  return Mesh(vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv, texture=texture)


def test_prepared_sample_is_consistent():
  config = load_config('configs/tiny.py', {'image_size': 96, 'data.num_points': 64})
  mesh = _smooth_object()
  scene_config = scenes.SceneConfig(height=120, width=160, objects=(1, 1), distractors=(1, 2), depth=(0.35, 0.4),
                                    light=FLAT)
  scene = scenes.render_random_scene(np.random.default_rng(3), {1: mesh}, 'k', scene_config)
  bank = references.render_bank(mesh, size=config.image_size, light=FLAT)
  record = prepare.make_sample(scene, 0, shards.views_of_bank(bank), config, np.random.default_rng(0))
  visible = record['query_occ'] == 0
  assert visible.sum() >= 10
  # Projecting p with the query pose and K' gives u0.
  in_camera = transform_points(record['T_m2c'].astype(np.float64), record['points'].astype(np.float64))
  uv = camera.project(in_camera, record['K_crop'].astype(np.float64))
  assert np.abs(uv[visible] - record['query_uv'][visible]).max() < 0.5
  assert (record['query_uv'][~visible] == -1).all() or (record['query_occ'][~visible] == 1).all()
  # The query colour at u0 is the reference colour at u for points visible in both.
  query_colour = camera.bilinear_sample(record['query'], record['query_uv'][visible])
  differences = []
  for s, view in enumerate(record['ref_ids']):
    both = visible & (record['ref_occ'][s] == 0)
    reference_colour = camera.bilinear_sample(bank.rgb[view], record['ref_uv'][s][both])
    differences.append(np.abs(query_colour[both[visible]] - reference_colour).max(axis=1))
  differences = np.concatenate(differences)
  assert len(differences) >= 10
  assert np.median(differences) < 12 and np.mean(differences < 30) > 0.9


def _source(tmp_path, num_images=4, images_per_shard=2):
  meshes = synthetic.generated_meshes(0, synthetic.object_ids('train', 2), texture_size=16)
  config = scenes.SceneConfig(height=90, width=120, objects=(2, 2), texture_size=16)
  return synthetic.write_training_set(str(tmp_path / 'source'), meshes, num_images, 0, 'train', config,
                                      images_per_shard, progress=False)


def _same_file(a, b):
  with open(a, 'rb') as file_a, open(b, 'rb') as file_b:
    return file_a.read() == file_b.read()


def test_killed_preparation_leaves_no_partial_shard_and_resumes(tmp_path, monkeypatch):
  config = load_config('configs/tiny.py')
  source = _source(tmp_path)
  out = str(tmp_path / 'prepared')
  real_writer = array_record_module.ArrayRecordWriter
  opened = []

  class KilledOnSecondShard:
    """array_record's writer, killed after the first record of the second shard."""

    def __init__(self, *args):
      self._writer = real_writer(*args)
      opened.append(args[0])

    def write(self, record):
      self._writer.write(record)
      if len(opened) == 2:
        raise KeyboardInterrupt

    def close(self):
      self._writer.close()

  monkeypatch.setattr(array_record_module, 'ArrayRecordWriter', KilledOnSecondShard)
  with pytest.raises(KeyboardInterrupt):
    prepare.prepare_split(source, out, config, progress=False)
  monkeypatch.setattr(array_record_module, 'ArrayRecordWriter', real_writer)
  assert sorted(os.listdir(os.path.join(out, 'train'))) == ['meta.json', 'shard-000000.array_record',
                                                            'shard-000000.banks.json']
  with pytest.raises(ValueError, match='preparation incomplete: 1 of 2 shards'):
    shards.read_index(os.path.join(out, 'train'))
  # A SIGKILL, unlike an exception, leaves its temporary file behind: it must not count as a shard.
  with open(os.path.join(out, 'train', '.shard-000001.array_record.killed.tmp'), 'wb') as f:
    f.write(b'partial bytes')
  first = os.stat(os.path.join(out, 'train', 'shard-000000.array_record')).st_mtime_ns
  assert prepare.prepare_split(source, out, config, progress=False)
  assert os.stat(os.path.join(out, 'train', 'shard-000000.array_record')).st_mtime_ns == first  # skipped
  # The resumed result is the one of an uninterrupted run.
  clean = str(tmp_path / 'clean')
  prepare.prepare_split(source, clean, config, progress=False)
  for name in ('shard-000000.array_record', 'shard-000001.array_record'):
    assert _same_file(os.path.join(out, 'train', name), os.path.join(clean, 'train', name))


def test_split_across_processes_equals_one_process(tmp_path):
  config = load_config('configs/tiny.py')
  source = _source(tmp_path, num_images=6)
  parts = str(tmp_path / 'parts')
  assert not prepare.prepare_split(source, parts, config, shard_index=1, num_shards=2, progress=False)
  assert prepare.prepare_split(source, parts, config, shard_index=0, num_shards=2, progress=False)
  whole = str(tmp_path / 'whole')
  prepare.prepare_split(source, whole, config, progress=False)
  a, b = shards.read_index(os.path.join(parts, 'train')), shards.read_index(os.path.join(whole, 'train'))
  assert [count for _, count in a] == [count for _, count in b]
  for (path_a, _), (path_b, _) in zip(a, b):
    assert _same_file(path_a, path_b)


def test_a_source_on_gs_is_streamed_and_prepares_the_same_shards(tmp_path, monkeypatch):
  """MegaPose-GSO behind a GCS emulator on 127.0.0.1: key_to_shard.json and gso_models.json through etils.epath,
  the tars streamed front to back, the meshes fetched; the shards and banks are those of the local source."""
  config = load_config('configs/tiny.py')
  source = _source(tmp_path)
  local, remote = str(tmp_path / 'local'), str(tmp_path / 'remote')
  assert prepare.prepare_split(source, local, config, progress=False)
  with gcs_emulator.serve(tmp_path, 'mixri-test', monkeypatch) as requests:
    assert prepare.prepare_split('gs://mixri-test/source', remote, config, progress=False)
  tars = [path for _, path, _ in requests if path.endswith('.tar?alt=media')]
  assert len(tars) == 2 and len(set(tars)) == 2  # each shard read once, front to back, in one request
  for name in sorted(os.listdir(os.path.join(local, 'train'))):
    if not name.endswith('meta.json'):
      assert _same_file(os.path.join(local, 'train', name), os.path.join(remote, 'train', name)), name
  for name in sorted(os.listdir(os.path.join(local, 'banks'))):
    if not name.endswith('.key.json'):  # which names the mesh file it was made from
      assert _same_file(os.path.join(local, 'banks', name), os.path.join(remote, 'banks', name)), name


def test_a_preparation_into_gs_writes_the_files_of_a_local_one(tmp_path, monkeypatch):
  """OUT on gs:// (the emulator): every file made locally and uploaded whole; the bucket then holds the files
  of a local preparation, and a second run finds every shard current there."""
  config = load_config('configs/tiny.py')
  source = _source(tmp_path)
  local = str(tmp_path / 'local')
  assert prepare.prepare_split(source, local, config, progress=False)
  bucket = tmp_path / 'bucket'
  bucket.mkdir()
  with gcs_emulator.serve(bucket, 'mixri-test', monkeypatch) as requests:
    assert prepare.prepare_split(source, 'gs://mixri-test/prepared', config, progress=False)
    uploads = sum(method == 'POST' for method, _, _ in requests)
    assert prepare.prepare_split(source, 'gs://mixri-test/prepared', config, progress=False)
    assert sum(method == 'POST' for method, _, _ in requests) == uploads + 2  # meta.json and index.json again
  for top, _, names in os.walk(local):
    for name in names:
      if not name.endswith('.key.json'):  # which names the folder the mesh was read from
        relative = os.path.relpath(os.path.join(top, name), local)
        assert _same_file(os.path.join(top, name), bucket / 'prepared' / relative), relative


@pytest.mark.slow  # two command lines in subprocesses
def test_command_lines_generate_and_prepare(tmp_path):
  repository = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  source, out = str(tmp_path / 'source'), str(tmp_path / 'prepared')
  subprocess.run([sys.executable, 'data/make_synthetic.py', '--kind', 'train', '--out', source, '--num_objects', '2',
                  '--num_images', '2', '--width', '80', '--height', '60', '--texture_size', '16',
                  '--images_per_shard', '1'], cwd=repository, check=True, capture_output=True)
  result = subprocess.run([sys.executable, 'data/prepare.py', '--config', 'configs/tiny.py', '--source', source,
                           '--out', out, '--config.data.num_points=16'], cwd=repository, check=True, capture_output=True,
                          text=True)
  assert f'{out}/train: complete' in result.stdout
  index = shards.read_index(os.path.join(out, 'train'))
  tiny = load_config('configs/tiny.py')
  sixteen = shards.sample_dtype(tiny.image_size, tiny.data.num_refs, 16)
  assert len(index) == 2 and all(shards.check_shard(path, count, sixteen.itemsize) is None for path, count in index)


def test_mixri_plus_trains_on_the_views_around_the_querys_rotation():
  # data.reference_selection = 'nearest': an anchor among the 3 bank views closest to the query's rotation out of plane,
  # then its 3 nearest neighbours, as retrieval gives them at test time; FPS spreads them instead.
  mesh = _smooth_object()
  scene_config = scenes.SceneConfig(height=120, width=160, objects=(1, 1), distractors=(0, 0), depth=(0.35, 0.4),
                                    light=FLAT)
  scene = scenes.render_random_scene(np.random.default_rng(3), {1: mesh}, 'k', scene_config)
  config = load_config('configs/mixri_plus.py:tiny', {'image_size': 64, 'data.num_points': 32})
  bank = references.render_bank(mesh, size=config.image_size, light=FLAT)
  views = shards.views_of_bank(bank)
  R = np.asarray(views['T_m2c'], np.float64)[:, :3, :3]
  to_query = rotations.out_of_plane_distance(scene.instances[0].T_m2c[:3, :3][None], R)
  closest = set(np.argsort(to_query)[:3].tolist())
  spreads = {}
  for choice in ('nearest', 'fps'):
    config.data.reference_selection = choice
    ids = [prepare.make_sample(scene, 0, views, config, np.random.default_rng(seed))['ref_ids'] for seed in range(6)]
    if choice == 'nearest':
      assert all(int(i[0]) in closest for i in ids) and all(np.array_equal(i, references.neighbour_views(
          views['T_m2c'], int(i[0]), 3)) for i in ids)
    spreads[choice] = np.mean([to_query[i].max() for i in ids])
  assert spreads['nearest'] < 0.5 * spreads['fps']

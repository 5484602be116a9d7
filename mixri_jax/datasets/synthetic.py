"""The embedded training set: procedural (or user) objects in MegaPose-like scenes, written as MegaPose-GSO.

Object ids name disjoint ranges, and an object is a pure function of (seed, obj_id), so training, validation
and test objects never overlap: train ids start at TRAIN_START, validation at VAL_START, BOP test sets at
TEST_START. Images are pure functions of (seed, first id of the split, image index), which makes generation
resumable shard by shard.
"""
import os

import numpy as np
import tqdm

from mixri_jax import mesh as mesh_lib
from mixri_jax.datasets import megapose_gso, objects, scenes

TRAIN_START, VAL_START, TEST_START = 1, 100_001, 200_001
SPLIT_START = {'train': TRAIN_START, 'val': VAL_START, 'test': TEST_START}
MESH_EXTENSIONS = ('.obj', '.ply', '.glb')


def object_ids(split, count):
  """The ids of the first `count` objects of a split ('train', 'val' or 'test')."""
  start = SPLIT_START[split]
  if count > 100_000:
    raise ValueError(f'at most 100000 objects per split (ids of a split are {start} .. {start + 99_999})')
  return list(range(start, start + count))


def generated_meshes(seed, ids, texture_size=256, progress=False):
  """{obj_id: Mesh} of procedural objects (metres, longest side 0.2 m)."""
  return {obj_id: objects.make_object(objects.object_seed(seed, obj_id), texture_size, name=f'object {obj_id}')
          for obj_id in tqdm.tqdm(ids, desc='objects', disable=not progress, leave=False)}


def user_mesh_paths(folder):
  """The mesh files of a user folder, sorted: one obj/ply/glb per object directly in `folder`, or one
  sub-folder per object holding one such file (its OBJ's material and texture files beside it)."""
  if not os.path.isdir(folder):
    raise FileNotFoundError(f'{folder}: no such mesh folder')
  paths = []
  for name in sorted(os.listdir(folder)):
    path = os.path.join(folder, name)
    if os.path.isfile(path) and name.lower().endswith(MESH_EXTENSIONS):
      paths.append(path)
    elif os.path.isdir(path):
      inside = sorted(f for f in os.listdir(path) if f.lower().endswith(MESH_EXTENSIONS))
      if len(inside) != 1:
        raise ValueError(f'{path}: expected exactly one .obj/.ply/.glb file per object folder, found {len(inside)}')
      paths.append(os.path.join(path, inside[0]))
  if not paths:
    raise ValueError(f'{folder}: no .obj/.ply/.glb meshes')
  return paths


def user_meshes(folder, split):
  """{obj_id: Mesh} of a user folder (meshes in metres), ids from the split's range in file order."""
  paths = user_mesh_paths(folder)
  return dict(zip(object_ids(split, len(paths)), (mesh_lib.load_mesh(p) for p in paths)))


def image_rng(seed, split, index):
  """The random stream of image `index` of a split: one image never depends on another."""
  return np.random.default_rng([int(seed), SPLIT_START[split], int(index)])


def image_key(index):
  """MegaPose-GSO style key {scene:06d}_{view:06d}, 1000 views per scene."""
  return f'{index // 1000:06d}_{index % 1000:06d}'


def write_training_set(out, meshes, num_images, seed, split='train', scene_config=scenes.SceneConfig(),
                       images_per_shard=100, rgb_extension='.jpg', progress=True):
  """Renders `num_images` scenes of `meshes` ({obj_id: Mesh}) into a MegaPose-GSO dataset at `out`.

  Finished shards are kept (generation resumes where it stopped); key_to_shard.json is written last, so a
  dataset with that file is complete. Returns `out`.
  """
  megapose_gso.write_models(out, meshes)
  num_shards = -(-num_images // images_per_shard)
  key_to_shard = {}
  with tqdm.tqdm(total=num_images, desc=f'scenes {os.path.basename(out)}', disable=not progress) as bar:
    for shard in range(num_shards):
      indices = range(shard * images_per_shard, min((shard + 1) * images_per_shard, num_images))
      key_to_shard.update({image_key(i): shard for i in indices})
      if os.path.exists(os.path.join(out, megapose_gso.WEB_DIR, megapose_gso.shard_name(shard))):
        bar.update(len(indices))
        continue
      rendered = []
      for i in indices:
        rendered.append(scenes.render_random_scene(image_rng(seed, split, i), meshes, image_key(i), scene_config))
        bar.update(1)
      megapose_gso.write_shard(out, shard, rendered, rgb_extension)
  megapose_gso.write_key_to_shard(out, key_to_shard)
  return out

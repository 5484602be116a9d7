"""The embedded default training data: generated and prepared on first use, reused afterwards.

  SYNTHETIC/scenes-{scene name}/{train,val}/   MegaPose-GSO layout (synthetic.write_training_set)
  SYNTHETIC/prepared-{scene name}-{recipe}/    banks/, train/, val/ (prepare.prepare_split)
  SYNTHETIC/bop-{test set name}/               a BOP test set of novel objects + CNOS detections

SYNTHETIC is config.data.synthetic_dir, by default data/synthetic/ in the repository (git-ignored). Folder names
spell every setting that changes the content, so configs that agree share the work. An interrupted training-set
generation or preparation resumes where it stopped; an interrupted test set is made again.
"""
import dataclasses
import hashlib
import json
import os

import jax
from jax.experimental import multihost_utils

from mixri_jax import schema
from mixri_jax.config import flat_fields
from mixri_jax.datasets.engine import bop_synthetic, scenes, synthetic
from mixri_jax.datasets.preparation import prepare

# The repository root: mixri_jax/datasets/preparation/embedded.py -> four folders up.
REPOSITORY = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def synthetic_root(config):
  return config.data.synthetic_dir or os.path.join(REPOSITORY, 'data', 'synthetic')


def scene_config(config, photographic=True):
  """The scene randomisation of a config (scenes.SceneConfig), without the per-split object weights and
  texture pool (`split_meshes`); photographic=False leaves out ground, shadows and highlights (the test set's
  scenes, which stay the same whatever the training scenes are)."""
  data = config.data
  scene = scenes.SceneConfig(height=data.synthetic_height, width=data.synthetic_width,
                             objects=tuple(data.synthetic_objects_per_image),
                             texture_size=max(32, data.synthetic_texture_size // 2))
  if not photographic:
    return scene
  return dataclasses.replace(scene, ground=float(data.synthetic_ground), shadows=bool(data.synthetic_shadows),
                             specular=(0.0, float(data.synthetic_specular)))


def scan_paths(config, split):
  """The scan files of a split of the embedded set: config.data.scan_dir's training objects (objects.json's
  "train" split where the folder has one), the last scan_val_objects of them for 'val', the others for 'train'."""
  d = config.data
  if not d.scan_dir:
    return []
  has_splits = os.path.exists(os.path.join(d.scan_dir, synthetic.SPLITS_FILE))
  paths = synthetic.user_mesh_paths(d.scan_dir, 'train' if has_splits else None)
  if d.scan_val_objects >= len(paths):
    raise ValueError(f'{d.scan_dir}: {len(paths)} training scans, not enough to keep {d.scan_val_objects} for '
                     'validation (config.data.scan_val_objects)')
  cut = len(paths) - d.scan_val_objects
  return paths[:cut] if split == 'train' else paths[cut:]


def split_meshes(config, split, progress=True):
  """({obj_id: Mesh}, SceneConfig) of a split of the embedded training set: generated objects, plus the
  split's scans from config.data.scan_dir (ids USER_ID_OFFSET into the split's range) drawn with chance
  scan_fraction, and the scans' textures as the texture pool when synthetic_scan_textures."""
  d = config.data
  count = d.synthetic_objects if split == 'train' else d.synthetic_val_objects
  meshes = synthetic.generated_meshes(config.seed, synthetic.object_ids(split, count), d.synthetic_texture_size,
                                      progress=progress)
  scene = scene_config(config)
  paths = scan_paths(config, split)
  if not paths:
    return meshes, scene
  scans = synthetic.load_meshes(paths, synthetic.SPLIT_START[split] + synthetic.USER_ID_OFFSET, d.scan_units)
  meshes.update(scans)
  pool = tuple(m.texture for m in scans.values() if m.texture is not None) if d.synthetic_scan_textures else ()
  return meshes, dataclasses.replace(scene, texture_pool=pool,
                                     object_weights=synthetic.object_weights(meshes, set(scans), d.scan_fraction))


def _scan_signature(config):
  """A short digest of the scan files a config reads (names and sizes) and how it mixes them."""
  d = config.data
  paths = scan_paths(config, 'train') + scan_paths(config, 'val')
  digest = hashlib.blake2b(digest_size=4)
  for path in paths:
    digest.update(f'{os.path.relpath(path, d.scan_dir)}:{os.path.getsize(path)};'.encode())
  return f'-scans{len(paths)}x{digest.hexdigest()}-{d.scan_units}-f{d.scan_fraction:g}-sv{d.scan_val_objects}'


def scene_name(config):
  d = config.data
  low, high = d.synthetic_objects_per_image
  name = (f'o{d.synthetic_objects}-i{d.synthetic_images}-vo{d.synthetic_val_objects}-vi{d.synthetic_val_images}'
          f'-{d.synthetic_width}x{d.synthetic_height}-k{low}to{high}-t{d.synthetic_texture_size}'
          f'-p{d.synthetic_images_per_shard}-seed{config.seed}')
  if d.synthetic_ground or d.synthetic_shadows or d.synthetic_specular or d.synthetic_scan_textures:
    name += (f'-g{d.synthetic_ground:g}-sh{int(d.synthetic_shadows)}-sp{d.synthetic_specular:g}'
             f'-st{int(d.synthetic_scan_textures)}')
  return name + (_scan_signature(config) if d.scan_dir else '')


def prepared_name(config):
  """The scenes' name, the crop size and a digest of every field the samples are made with (the role
  schema.RECIPE; the split's meta.json spells them out)."""
  fields = flat_fields(config)
  recipe = json.dumps({name: fields[name] for name in schema.RECIPE_FIELDS}, sort_keys=True)
  return f'{scene_name(config)}-r{config.image_size}-{hashlib.blake2b(recipe.encode(), digest_size=4).hexdigest()}'


def ensure_scenes(config, split, progress=True):
  """Generates (or finishes) the synthetic scenes of a split; returns their MegaPose-GSO folder."""
  d = config.data
  out = os.path.join(synthetic_root(config), f'scenes-{scene_name(config)}', split)
  if os.path.exists(os.path.join(out, 'train_pbr_web', 'key_to_shard.json')):
    return out
  images = d.synthetic_images if split == 'train' else d.synthetic_val_images
  meshes, scene = split_meshes(config, split, progress)
  return synthetic.write_training_set(out, meshes, images, config.seed, split, scene,
                                      d.synthetic_images_per_shard, progress=progress, processes=d.num_workers)


def ensure_synthetic(config, progress=True):
  """The prepared embedded dataset of `config` (train and val splits), made on first use: returns its folder,
  the value config.data.dataset_dir stands for when it is ''."""
  out = os.path.join(synthetic_root(config), f'prepared-{prepared_name(config)}')
  for split in ('train', 'val'):
    if not os.path.exists(os.path.join(out, split, 'index.json')):
      prepare.prepare_split(ensure_scenes(config, split, progress), out, config, split, progress=progress)
  return out


def training_data(config, progress=True):
  """The prepared training data of a run, before it starts (train.py and the demo call it; the trainer and its
  loader read prepared data only): config.data.dataset_dir, or the embedded dataset (`ensure_synthetic`), made
  by process 0 of a job while the others wait, and then found by each."""
  if config.data.dataset_dir:
    return config.data.dataset_dir
  made = ensure_synthetic(config, progress) if jax.process_index() == 0 else None
  multihost_utils.sync_global_devices('mixri_jax embedded data ready')
  return made or ensure_synthetic(config, progress)


def ensure_bop_test_set(config, progress=True):
  """The embedded novel-object BOP test set of `config` (objects from the test id range), made on first use.
  Returns (dataset folder, CNOS detections file)."""
  d = config.data
  name = (f'bop-o{d.synthetic_test_objects}-i{d.synthetic_test_images}-{d.synthetic_width}x{d.synthetic_height}'
          f'-t{d.synthetic_texture_size}-b{d.synthetic_test_box_noise:g}-f{d.synthetic_test_false_positives:g}'
          f'-seed{config.seed}')
  out = os.path.join(synthetic_root(config), name)
  detections = os.path.join(out, bop_synthetic.DETECTIONS_FILE)
  if not os.path.exists(detections):  # written last
    meshes = synthetic.generated_meshes(config.seed, synthetic.object_ids('test', d.synthetic_test_objects),
                                        d.synthetic_texture_size, progress=progress)
    bop_synthetic.write_bop_test_set(out, meshes, d.synthetic_test_images, config.seed, scene_config(config, False),
                                     box_noise=d.synthetic_test_box_noise,
                                     false_positives=d.synthetic_test_false_positives, progress=progress)
  return out, detections

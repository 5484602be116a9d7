"""Scenes + meshes -> prepared training samples (docs/DATA.md): the library behind data/prepare.py.

Per object: one reference bank of 162 views at config.image_size (references.render_bank). Per visible instance
(visib_fract > config.data.min_visib_fract): the query crop around its jittered visible box with the background
masked (the same crop code as evaluation), K' = M K, T_m2c, S bank views chosen by FPS from a random start, and
the correspondences p, u, O (references) and u0, O0 (query, from the scene depth, occluders included).

Source shard j becomes prepared shard j; process I of K takes the shards j with j % K == I, so hosts split the
work without talking to each other. Every sample is a pure function of (config.seed, split, shard, scene,
instance), so a resumed or re-split preparation writes the same bytes. The Beam pipeline (beam.py) runs the
same steps (start_split, BankCache.ensure, write_shard, shards.write_index) on many workers. The source and OUT
may be local folders or gs://... (files.py).
"""
import collections
import os

import numpy as np
import tqdm
from absl import logging

from mixri_jax import correspond, schema
from mixri_jax.config import flat_fields, upgrade_flat
from mixri_jax.datasets import references
from mixri_jax.datasets.formats import gso_1m, megapose_gso
from mixri_jax.datasets.formats import shards
from mixri_jax.files import FormatError, exists, is_local, load_json, remove, write_json
from mixri_jax.geometry import camera
from mixri_jax.geometry.crops import crop_query

SPLIT_CODES = {'train': 0, 'val': 1}


def open_source(root, models_dir=None):
  """The reader of a training dataset: MegaPose-GSO (key_to_shard.json at ROOT or ROOT/train_pbr_web) or
  gso_1M (ROOT/infos.json; its meshes under `models_dir`)."""
  if any(exists(os.path.join(root, *sub, 'key_to_shard.json')) for sub in ((), (megapose_gso.WEB_DIR,))):
    return megapose_gso.MegaPoseGSO(root, models_dir)
  if exists(os.path.join(root, 'infos.json')):
    if models_dir is None:
      raise ValueError(f'{root}: a gso_1M dataset needs --models_dir (models_normalized/)')
    return gso_1m.Gso1M(root, models_dir)
  raise FileNotFoundError(f'{root}: neither a MegaPose-GSO (key_to_shard.json) nor a gso_1M (infos.json) dataset')


def jitter_box(box_xywh, jitter, rng):
  """A box moved by up to `jitter` of its longest side and rescaled by a factor in [1 - jitter, 1 + jitter],
  both uniform (docs/PROTOCOL.md, "Query crop"). box_xywh: BOP box in pixels; returns (x, y, w, h) floats."""
  x, y, w, h = (float(v) for v in box_xywh)
  side = max(w, h)
  scale = 1 + rng.uniform(-jitter, jitter)
  centre_x, centre_y = x + w / 2 + rng.uniform(-jitter, jitter) * side, y + h / 2 + rng.uniform(-jitter, jitter) * side
  return (centre_x - w * scale / 2, centre_y - h * scale / 2, w * scale, h * scale)


def bank_cache(out, source, image_size):
  """The banks of prepared dataset OUT: OUT/banks/obj_<id>.npz and .views.npy (shards.bank_path,
  shards.bank_views_path), keyed by the source's meshes (references.BankCache)."""
  return references.BankCache(os.path.join(out, 'banks'), image_size, source.load_mesh)


def recipe(config, source_root, source):
  """What the samples of a split are made from, as meta.json holds it: {field: value}, the config's fields of
  the role schema.RECIPE (preparing into a folder made with other values is refused rather than mixing two
  recipes under one label). The source is known by its shard count and object ids; its folder is recorded but
  not compared, so that a moved source still fits."""
  fields = flat_fields(config)
  return {'source': os.path.abspath(source_root) if is_local(source_root) else source_root, 'num_shards': len(source.shards),
          'objects': sorted(int(obj_id) for obj_id in source.objects),
          **{name: fields[name] for name in schema.RECIPE_FIELDS}}


def check_recipe(split_dir, wanted):
  """Raises FormatError, naming the differing fields, if SPLIT_DIR/meta.json records another recipe."""
  meta_path = os.path.join(split_dir, 'meta.json')
  if not exists(meta_path):
    return
  stored = load_json(meta_path)
  if not isinstance(stored, dict):
    raise FormatError(f'{meta_path}: expected a JSON object')
  stored = upgrade_flat(stored)  # a split prepared before a field's rename

  def shown(value):
    return f'{len(value)} objects' if isinstance(value, list) else repr(value)
  differing = [f'{name}={shown(stored[name]) if name in stored else "(absent)"} there, {shown(value)} now'
               for name, value in wanted.items() if name != 'source' and stored.get(name) != value]
  if differing:
    raise FormatError(f'{meta_path}: this split was prepared with another config or source '
                      f'({"; ".join(differing)}); prepare into another --out, or delete {split_dir} to prepare '
                      'it again')


def make_sample(scene, instance_index, views, config, rng):
  """One training sample (a record of shards.sample_dtype) for instance `instance_index` of `scene`, with
  references from `views`, the [V] bank views (shards.views_dtype) of its object."""
  size, data = config.image_size, config.data
  instance = scene.instances[instance_index]
  box = jitter_box(instance.bbox_visib, data.box_jitter, rng)
  crop = crop_query(scene.rgb, scene.K, box, instance.mask_visib, size, data.crop_scale, data.mask_background)
  depth = camera.warp_crop(scene.depth, crop.M, size, nearest=True)
  if data.reference_selection == 'nearest':  # MixRI+ (configs/mixri_plus.py): as retrieval chooses them at test time
    ref_ids = references.nearest_views(views['T_m2c'], instance.T_m2c[:3, :3], data.num_refs, rng)
  else:
    ref_ids = references.select_views(views['T_m2c'], data.num_refs, rng)
  chosen = views[ref_ids]
  points, ref_uv, ref_occ = correspond.reference_correspondences(
      chosen['depth'], chosen['depth'] > 0, chosen['K'], chosen['T_m2c'], config.data.num_points, rng,
      data.occlusion_tau, data.erode_iterations)
  query_uv, query_occ = correspond.query_correspondences(points, crop.K_crop, instance.T_m2c, depth, size, size,
                                                         data.occlusion_tau)
  record = np.zeros((), shards.sample_dtype(size, config.data.num_refs, config.data.num_points))
  for name, value in [('query', crop.rgb), ('K_crop', crop.K_crop), ('T_m2c', instance.T_m2c),
                      ('obj_id', instance.obj_id), ('ref_ids', ref_ids), ('points', points), ('ref_uv', ref_uv),
                      ('ref_occ', ref_occ), ('query_uv', query_uv), ('query_occ', query_occ),
                      ('key', scene.key.encode()[:shards.KEY_LENGTH]), ('instance', instance_index)]:
    record[name] = value
  return record


def prepare_shard(source, banks, shard, config, split, tally=None):
  """The samples of one source shard: [n] array of shards.sample_dtype, in scene and instance order, and the
  bank key of each object they use {obj_id: key}. Instances of objects without a mesh (source.without_mesh)
  are skipped. What the reader repaired or left out is counted into `tally` (a collections.Counter, where
  given): 'masks_flipped', the instances whose masks were stored inverted; 'without_mesh', the instances
  skipped."""
  samples, used = [], {}
  tally = collections.Counter() if tally is None else tally
  for position, scene in enumerate(source.iter_shard(shard)):
    for index, instance in enumerate(scene.instances):
      tally['masks_flipped'] += instance.mask_flipped
      if instance.obj_id in source.without_mesh:
        tally['without_mesh'] += 1
        continue
      if instance.visib_fract <= config.data.min_visib_fract or not instance.mask_visib.any():
        continue
      rng = np.random.default_rng([config.seed, SPLIT_CODES[split], shard + 1, position, index])
      samples.append(make_sample(scene, index, banks.views(instance.obj_id), config, rng))
      used[instance.obj_id] = banks.key(instance.obj_id)
  return np.array(samples, shards.sample_dtype(config.image_size, config.data.num_refs, config.data.num_points)), used


def _shard_is_current(path, banks):
  """Whether the shard at `path` exists and was made from the banks that are current now."""
  keys_path = shards.shard_banks_path(path)
  if not (exists(path) and exists(keys_path)):
    return False
  try:
    used = load_json(keys_path)['banks']
    return all(banks.key(int(obj_id)) == key for obj_id, key in used.items())
  except (FormatError, KeyError, TypeError, AttributeError, ValueError):
    return False


def start_split(source_root, out, config, split='train', models_dir=None):
  """Opens the source and records the split's recipe in OUT/{split}/meta.json: (source, split folder, banks).

  Raises FormatError, before writing anything, if OUT/{split} was prepared with another config or source."""
  if split not in SPLIT_CODES:
    raise ValueError(f'split {split!r}: must be one of {sorted(SPLIT_CODES)}')
  source = open_source(source_root, models_dir)
  split_dir = os.path.join(out, split)
  wanted = recipe(config, source_root, source)
  check_recipe(split_dir, wanted)
  write_json(os.path.join(split_dir, 'meta.json'), wanted)
  return source, split_dir, bank_cache(out, source, config.image_size)


def write_shard(source, banks, j, split_dir, config, split, shard_format=shards.RECORDS,
                compression=shards.COMPRESSION, tally=None):
  """Prepares source shard number j (of source.shards) into SPLIT_DIR/shard-j unless it is current (made from
  the banks of now); returns its sample count, or None where it was current and left alone. The reader's
  repairs are counted into `tally` (prepare_shard)."""
  path = os.path.join(split_dir, shards.shard_name(j, shard_format))
  if _shard_is_current(path, banks):
    return None
  index_path = os.path.join(split_dir, 'index.json')
  if exists(index_path):  # the split is no longer complete
    remove(index_path)
  samples, used = prepare_shard(source, banks, source.shards[j], config, split, tally)
  shards.save_shard(path, samples, compression)
  write_json(shards.shard_banks_path(path), {'banks': {str(k): v for k, v in sorted(used.items())}})
  return len(samples)


def prepare_split(source_root, out, config, split='train', shard_index=0, num_shards=1, models_dir=None,
                  progress=True, shard_format=shards.RECORDS, compression=shards.COMPRESSION):
  """Prepares this process's part (source shards j with j % num_shards == shard_index) of a split into
  OUT/{split}/, rendering the banks it needs into OUT/banks/. Shards made from the current banks are skipped;
  a shard made from a bank whose mesh has changed since is made again. Returns whether the whole split is
  complete (index.json written). shard_format: shards.RECORDS (ArrayRecord, records compressed with
  `compression`) or shards.NPY (the earlier memory-mapped arrays). The Beam pipeline (preparation/beam.py)
  runs the same steps on a cluster.

  OUT may be gs://... (anything etils.epath writes): each file is made in a local temporary folder and uploaded
  whole, the banks through a local mirror (BankCache).

  Raises FormatError, before writing anything, if OUT/{split} was prepared with another config or source.
  What the reader repaired in the shards read is reported at the end (report_repairs).
  """
  source, split_dir, banks = start_split(source_root, out, config, split, models_dir)
  own_objects = sorted(source.objects)[shard_index::num_shards]
  for obj_id in tqdm.tqdm(own_objects, desc=f'banks {split}', disable=not progress):
    banks.ensure(obj_id, views=True)
  mine = [j for j in range(len(source.shards)) if j % num_shards == shard_index]
  tally = collections.Counter()
  for j in tqdm.tqdm(mine, desc=f'prepare {split}', disable=not progress):
    write_shard(source, banks, j, split_dir, config, split, shard_format, compression, tally)
  report_repairs(source_root, tally)
  return shards.write_index(split_dir, len(source.shards))


def report_repairs(source_root, tally):
  """Logs, as one warning naming the source, what the reader repaired or left out in the shards prepared: the
  counts of write_shard's `tally`."""
  done = []
  if tally['masks_flipped']:
    done.append(f'{tally["masks_flipped"]} instances had their masks stored inverted (bop_toolkit\'s RLE writer, '
                'for an object touching pixel (0, 0); docs/DATA.md): flipped back')
  if tally['without_mesh']:
    done.append(f'{tally["without_mesh"]} instances of objects without a mesh: skipped')
  if done:
    logging.warning('%s: %s', source_root, '; '.join(done))

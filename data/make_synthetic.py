"""Generates a synthetic dataset of procedural (or your own) objects.

  --kind train: MegaPose-GSO layout (as hosted by BOP) for data/prepare.py:
      python data/make_synthetic.py --kind train --out data/my_train --num_objects 200 --num_images 2000
  --kind bop: a BOP test set of novel objects, with CNOS-format detections (DIR/detections_cnos.json):
      python data/make_synthetic.py --kind bop --out data/my_bop --num_objects 10 --num_images 50

Objects of each kind (and split) come from disjoint id ranges and seeds: a test object is never a training
object. --meshes DIR uses your meshes (obj, ply or glb, in --mesh_units; one file per object directly in DIR,
or one sub-folder per object) instead of generated ones; with --mesh_split only the objects DIR/objects.json
assigns to that split ([{"name": sub-folder or file stem, "split": ...}]), e.g. a BOP test set of held-out scans:
      python data/make_synthetic.py --kind bop --out data/scans_bop --meshes SCANS --mesh_split test \
        --num_images 50 --height 240 --width 320 --box_noise 0.03 --false_positives 0.3
--ground, --shadows and --specular make the scenes closer to photographs, as config.data.synthetic_ground,
synthetic_shadows and synthetic_specular do for the embedded set (all off by default).
"""
import os
import sys

import ml_collections
from absl import app, flags

# The checkout this script is in, not an installed copy of the package (as data/prepare.py).
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mixri_jax import schema, user_errors  # noqa: E402
from mixri_jax.config import broken_rule  # noqa: E402
from mixri_jax.datasets.engine import bop_synthetic, synthetic  # noqa: E402
from mixri_jax.datasets.preparation import embedded  # noqa: E402

_KIND = flags.DEFINE_enum('kind', 'train', ['train', 'bop'], 'Training data (MegaPose-GSO) or a BOP test set.')
_OUT = flags.DEFINE_string('out', None, 'Output folder.', required=True)
_NUM_OBJECTS = flags.DEFINE_integer('num_objects', 20, 'Generated objects (ignored with --meshes).')
_NUM_IMAGES = flags.DEFINE_integer('num_images', 100, 'Rendered images.')
_SEED = flags.DEFINE_integer('seed', 0, 'Seed of objects and scenes.')
_MESHES = flags.DEFINE_string('meshes', None, 'Folder of your meshes (metres) to use instead of generated objects.')
_MESH_UNITS = flags.DEFINE_enum('mesh_units', 'm', ['m', 'mm'], 'Unit of the --meshes files.')
_MESH_SPLIT = flags.DEFINE_string('mesh_split', None, 'Only the --meshes objects that objects.json puts in this split.')
_SPLIT = flags.DEFINE_enum('split', 'train', ['train', 'val'], '--kind train: object id range (train or held-out val).')
_IMAGES_PER_SCENE = flags.DEFINE_integer('images_per_scene', 10, '--kind bop: images per BOP scene folder.')
_BOX_NOISE = flags.DEFINE_float('box_noise', 0.0, '--kind bop: std of detection box sides, fraction of the box.')
_FALSE_POSITIVES = flags.DEFINE_float('false_positives', 0.0, '--kind bop: mean false detections per image.')

def _scene_flag(field: str):
  """The flag of a scene field (schema.SCENE: 'data.synthetic_height' -> --height), with its default and doc."""
  row, name = schema.FIELDS[field], field[len('data.synthetic_'):]
  if isinstance(row.default, bool):
    return flags.DEFINE_bool(name, row.default, row.doc)
  if isinstance(row.default, int):
    return flags.DEFINE_integer(name, row.default, row.doc)
  if isinstance(row.default, float):
    return flags.DEFINE_float(name, row.default, row.doc)
  return flags.DEFINE_list(name, [str(v) for v in row.default], row.doc)


# The scenes' randomisation, as config.data.synthetic_* makes it for the embedded set: one flag per field.
_SCENE = {field: _scene_flag(field) for field in schema.SCENE_FIELDS}


def _scene_values() -> dict:
  """{field: value} of the scene flags, a list flag as a tuple of integers (ValueError naming it otherwise)."""
  values = {}
  for field, flag in _SCENE.items():
    values[field] = flag.value
    if isinstance(flag.value, list):
      try:
        values[field] = tuple(int(v) for v in flag.value)
      except ValueError:
        raise ValueError(f'--{flag.name}={",".join(flag.value)}: must be integers') from None
  return values


def scene_config():
  """The scenes' randomisation of these flags, as the embedded set makes it of a config's data section
  (embedded.scene_config)."""
  data = {field[len('data.'):]: value for field, value in _scene_values().items()}
  return embedded.scene_config(ml_collections.ConfigDict({'data': data}))


def check_flags():
  """ValueError naming the first flag whose size or count cannot make a dataset, before anything is made: the
  scene flags by their config fields' rules (mixri_jax/schema.py), the others here."""
  sizes = {'num_images': _NUM_IMAGES, 'images_per_scene': _IMAGES_PER_SCENE}
  if not _MESHES.value:
    sizes['num_objects'] = _NUM_OBJECTS
  for name, flag in sizes.items():
    if flag.value < 1:
      raise ValueError(f'--{name}={flag.value}: must be at least 1')
  for name, flag in {'box_noise': _BOX_NOISE, 'false_positives': _FALSE_POSITIVES}.items():
    if not flag.value >= 0:  # NaN too
      raise ValueError(f'--{name}={flag.value}: must be a number >= 0')
  broken = broken_rule(_scene_values())
  if broken is not None:
    names, what = broken

    def shown(field):
      value = _SCENE[field].value
      return f'--{_SCENE[field].name}={",".join(value) if isinstance(value, list) else value}'
    raise ValueError(f'{", ".join(shown(name) for name in names)}: must be {what}')


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  check_flags()
  split = _SPLIT.value if _KIND.value == 'train' else 'test'
  if _MESHES.value:
    meshes = synthetic.user_meshes(_MESHES.value, split, _MESH_UNITS.value, _MESH_SPLIT.value)
    synthetic.check_mesh_sizes(meshes, units=_MESH_UNITS.value)  # before anything is written
  else:
    meshes = synthetic.generated_meshes(_SEED.value, synthetic.object_ids(split, _NUM_OBJECTS.value),
                                        _SCENE['data.synthetic_texture_size'].value, progress=True)
  config = scene_config()
  if _KIND.value == 'train':
    synthetic.write_training_set(_OUT.value, meshes, _NUM_IMAGES.value, _SEED.value, split, config,
                                 _SCENE['data.synthetic_images_per_shard'].value)
    print(f'wrote {_NUM_IMAGES.value} images of {len(meshes)} objects to {_OUT.value} (MegaPose-GSO layout)')
  else:
    detections = bop_synthetic.write_bop_test_set(_OUT.value, meshes, _NUM_IMAGES.value, _SEED.value, config,
                                                  _IMAGES_PER_SCENE.value, _BOX_NOISE.value, _FALSE_POSITIVES.value)
    print(f'wrote a BOP test set of {_NUM_IMAGES.value} images, {len(meshes)} objects to {_OUT.value}; '
          f'detections: {detections}')


if __name__ == '__main__':
  user_errors.run(main, 'make_synthetic.py')

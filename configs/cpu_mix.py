"""The cpu recipe trained on real scans mixed with generated objects.

  python train.py --config configs/cpu_mix.py:SCANS --workdir runs/cpu_mix

SCANS is a folder of textured meshes in metres (one sub-folder or file per object; with an objects.json only
its "train" objects are used, and the last 6 of them validate). Half the objects of a scene are scans, half
generated. The switches that bring scenes closer to photographs (a ground plane, shadows, specular highlights,
the scans' textures on backgrounds, ground and distractors, query augmentations and camera degradations) are
off: trained with all of them on, the network did worse on both development sets (docs/RESULTS.md), so the recipe
keeps none. PHOTOREAL lists the values that run used.
The network is configs/cpu.py's, so its parameters load under configs/cpu.py too (docs/RESULTS.md).
"""
from configs import cpu

# The realism switches as the run with all of them on used them (docs/RESULTS.md): --config.data.FIELD=VALUE each.
PHOTOREAL = {'synthetic_ground': 0.5, 'synthetic_shadows': True, 'synthetic_specular': 0.3,
             'synthetic_scan_textures': True, 'augment': True, 'sensor_augment': True}


def get_config(arg=None):
  if not arg:
    raise ValueError('configs/cpu_mix.py needs a folder of meshes: --config configs/cpu_mix.py:FOLDER')
  c = cpu.get_config()
  c.data.scan_dir = arg
  c.data.scan_fraction = 0.5
  c.data.scan_val_objects = 6
  c.data.synthetic_images = 1200          # 60 generated objects as in configs/cpu.py, plus the scans
  c.data.synthetic_val_images = 80
  c.data.augment_ranges = 'mild'          # used only where --config.data.augment=True turns the chain on
  c.data.augment_p = 0.5
  c.total_steps = 9600
  c.keep_checkpoints = 40
  c.validate_every = 400
  return c

"""The cpu recipe trained on real scans mixed with generated objects, in scenes closer to photographs.

  python train.py --config configs/cpu_mix.py:SCANS --workdir runs/cpu_mix

SCANS is a folder of textured meshes in metres (one sub-folder or file per object; with an objects.json only
its "train" objects are used, and the last 6 of them validate). Half the objects of a scene are scans, half
generated; scenes get a ground plane half of the time, shadows, specular highlights, and backgrounds, ground and
distractors textured with the scans' own textures; query crops get mild photometric and camera augmentations.
The network is configs/cpu.py's, so its parameters load under configs/cpu.py too (RESULTS.md).
"""
from configs import cpu


def get_config(arg=None):
  if not arg:
    raise ValueError('configs/cpu_mix.py needs a folder of meshes: --config configs/cpu_mix.py:FOLDER')
  c = cpu.get_config()
  c.data.scan_dir = arg
  c.data.scan_fraction = 0.5
  c.data.scan_val_objects = 6
  c.data.synthetic_images = 1200          # 60 generated objects as in configs/cpu.py, plus the scans
  c.data.synthetic_val_images = 80
  c.data.synthetic_ground = 0.5
  c.data.synthetic_shadows = True
  c.data.synthetic_specular = 0.3
  c.data.synthetic_scan_textures = True
  c.data.augment = True
  c.data.augment_ranges = 'mild'
  c.data.augment_p = 0.5
  c.data.sensor_augment = True
  c.total_steps = 9600
  c.keep_checkpoints = 40
  c.eval_every = 400
  return c

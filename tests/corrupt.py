"""Damage done to files on purpose, for the tests of what survives it."""
import json
import os

import numpy as np

from mixri_jax.datasets.formats import cnos, records


def flip_a_byte_of_the_largest_file(step_dir):
  """Inverts one byte in the middle of the largest array data file under `step_dir` (in a folder `d`, where
  OCDBT keeps the arrays' bytes; the largest file of all where there is none); the file keeps its size. The
  arrays are what the checksums guard: the metadata JSON beside them can be larger when orbax splits the data
  over several files, and a flipped byte there fails the JSON decoder instead."""
  paths = [os.path.join(root, name) for root, _, names in os.walk(step_dir) for name in names]
  data = [path for path in paths if os.path.basename(os.path.dirname(path)) == 'd']
  _flip_the_middle_byte(max(data or paths, key=os.path.getsize))


def flip_a_byte_of_every_file(step_dir):
  """Inverts the middle byte of every file under `step_dir`: a checkpoint no reader can take, whichever of its
  files a partial restore reads (orbax may spread the arrays over several data files, some holding none of them)."""
  for root, _, names in os.walk(step_dir):
    for name in names:
      if os.path.getsize(os.path.join(root, name)):
        _flip_the_middle_byte(os.path.join(root, name))


def _flip_the_middle_byte(path):
  with open(path, 'r+b') as f:
    f.seek(os.path.getsize(path) // 2)
    byte = f.read(1)
    f.seek(-1, os.SEEK_CUR)
    f.write(bytes([byte[0] ^ 0xFF]))


def bop_toolkit_rle(mask):
  """[H, W] bool -> the RLE dict that bop_toolkit's pycoco_utils.binary_mask_to_rle writes for this mask as the
  BOP conversion gave it: a 0/255 image (happypose's bop_calc_masks.py writes 255 * mask). The writer opens
  with an empty run of zeros only where the first pixel equals 1, which 255 never does: a mask holding pixel
  (0, 0) comes out inverted."""
  flat = (255 * np.asarray(mask, np.uint8)).ravel(order='F')
  counts = [0] if flat.size and flat[0] == 1 else []
  changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
  counts += np.diff(np.concatenate([[0], changes, [flat.size]])).tolist() if flat.size else []
  return {'counts': counts, 'size': list(np.shape(mask))}


def store_masks_as_bop_toolkit(shard_path):
  """Rewrites mask.json and mask_visib.json of every key of a MegaPose-GSO shard as the BOP conversion stores
  them (bop_toolkit_rle of each decoded mask)."""
  samples = []
  for key, members in records.iter_tar_samples(str(shard_path)):
    for suffix in ('mask.json', 'mask_visib.json'):
      masks = json.loads(members[suffix])
      members[suffix] = json.dumps({k: bop_toolkit_rle(cnos.rle_decode(v)) for k, v in masks.items()}).encode()
    samples.append((key, members))
  records.write_tar_samples(str(shard_path), samples)

"""The detections to estimate poses for: ground-truth visible boxes (`gt`) or a CNOS-format file (docs/PROTOCOL.md).

Only images and objects listed in the dataset's BOP19 targets are kept (the task gives the objects of each
image). Every input is checked before any work (`check_inputs`): the file's structure, ids, boxes, scores, RLE
sizes and sums, the images' cameras and files, the objects' models; what fails is left out with its reason
(evaluate/failures.py). Masks are decoded when an image is processed, not when detections are read.
"""
import collections
import dataclasses
import os

import numpy as np

from mixri_jax.datasets.formats import bop, cnos
from mixri_jax.evaluate.failures import Failures


@dataclasses.dataclass(frozen=True)
class Detection:
  """One object hypothesis in one image.

  box: (x, y, w, h) pixels, BOP convention; score: detector confidence in [0, 1];
  gt_id: index of the ground-truth instance in scene_gt (gt detections), else None;
  rle: the CNOS segmentation ({counts, size}, column-major RLE), else None.
  """
  scene_id: int
  im_id: int
  obj_id: int
  box: tuple
  score: float
  gt_id: int | None = None
  rle: dict | None = None


def _target_keys(dataset_dir: str) -> set:
  path = os.path.join(dataset_dir, 'test_targets_bop19.json')
  return {(t.scene_id, t.im_id, t.obj_id) for t in bop.read_targets(path)}


def gt_detections(dataset_dir: str, split: str) -> list[Detection]:
  """Every visible ground-truth instance of a target object, boxed by its `bbox_visib`, with score 1."""
  targets = _target_keys(dataset_dir)
  detections = []
  for scene_id in sorted({key[0] for key in targets}):
    scene_path = bop.scene_dir(dataset_dir, split, scene_id)
    scene_gt = bop.read_scene_gt(os.path.join(scene_path, 'scene_gt.json'))
    scene_info = bop.read_scene_gt_info(os.path.join(scene_path, 'scene_gt_info.json'), scene_gt)
    for im_id in sorted(scene_gt):
      for gt_id, (gt, info) in enumerate(zip(scene_gt[im_id], scene_info[im_id])):
        box = tuple(int(v) for v in info['bbox_visib'])
        if (scene_id, im_id, gt.obj_id) in targets and box[2] > 0 and box[3] > 0:
          detections.append(Detection(scene_id, im_id, gt.obj_id, box, 1.0, gt_id=gt_id))
  return detections


def file_detections(dataset_dir: str, path: str, failures: Failures | None = None) -> list[Detection]:
  """The detections of a CNOS-format JSON file that fall on a target (image, object).

  A file that is not a list of detections is a ValueError naming it. With `failures`, a malformed entry
  (missing or non-integer ids, a non-finite box or score, a segmentation without counts and size) and a box
  without area are left out and recorded there; without, they are a ValueError naming the file and the entry.
  """
  targets = _target_keys(dataset_dir)
  invalid = [] if failures is not None else None
  detections = []
  for d in cnos.read_detections(path, invalid):
    if (d.scene_id, d.im_id, d.obj_id) not in targets:
      continue
    if d.bbox[2] <= 0 or d.bbox[3] <= 0:
      reason = (f'the detection of object {d.obj_id} in image {d.scene_id}/{d.im_id} has the empty box '
                f'{d.bbox.tolist()}')
      if failures is None:
        raise ValueError(f'{path}: {reason}')
      failures.add('detection', path, reason)
      continue
    detections.append(Detection(d.scene_id, d.im_id, d.obj_id, tuple(float(v) for v in d.bbox), d.score,
                                rle=d.segmentation))
  for index, reason in invalid or ():
    failures.add('detection', path, f'detection {index}: {reason}')
  return detections


def load_detections(dataset_dir: str, split: str, source: str, failures: Failures | None = None) -> list[Detection]:
  """`source` is 'gt' or the path of a CNOS-format JSON file (see file_detections for `failures`)."""
  if source == 'gt':
    return gt_detections(dataset_dir, split)
  return file_detections(dataset_dir, source, failures)


def check_inputs(dataset_dir: str, split: str, detections: list[Detection], source: str,
                 failures: Failures) -> tuple[list[Detection], dict]:
  """The detections whose inputs are sound, before any work; the rest go to `failures`, one cause at a time.

  Checked: the RLE of each detection (sizes equal to the dataset's image size in camera.json where it has one,
  run lengths adding up, pycocotools' compressed or uncompressed counts); each image's camera (present, finite,
  non-zero focal lengths) and rgb file; each object's model file. Returns (kept detections, {(scene_id, im_id):
  Camera} of their images).
  """
  camera_path = os.path.join(dataset_dir, 'camera.json')
  size = None
  if os.path.exists(camera_path):
    _, width, height, _ = bop.read_camera(camera_path)
    size = (height, width)
  kept = []
  for d in detections:
    if d.rle is not None:
      try:
        rle_size = cnos.check_rle(d.rle)
        if size is not None and rle_size != size:
          raise ValueError(f'RLE size {list(rle_size)} is not the image size {list(size)} of {camera_path}')
      except ValueError as e:
        failures.add('detection', source, f'the detection of object {d.obj_id} in image {d.scene_id}/{d.im_id}: {e}')
        continue
    kept.append(d)

  by_image = {}
  for d in kept:
    by_image.setdefault((d.scene_id, d.im_id), []).append(d)
  cameras, scene_cameras, usable = {}, {}, []
  for (scene_id, im_id), image_detections in sorted(by_image.items()):
    scene_path = bop.scene_dir(dataset_dir, split, scene_id)
    path = os.path.join(scene_path, 'scene_camera.json')
    if scene_id not in scene_cameras:
      invalid = {}
      try:
        scene_cameras[scene_id] = (bop.read_scene_camera(path, invalid), invalid)
      except (OSError, ValueError) as e:  # the whole file: every image of the scene
        scene_cameras[scene_id] = ({}, collections.defaultdict(lambda e=e: str(e)))
    valid, invalid = scene_cameras[scene_id]
    if im_id not in valid:
      reason = invalid[im_id] if im_id in invalid else f'{path}: no camera for image {im_id}'
      file, _, reason = reason.partition(': ') if reason.startswith(path) else (path, '', reason)
      failures.add('camera', file, reason, len(image_detections))
      continue
    try:
      bop.rgb_path(scene_path, im_id)
    except FileNotFoundError as e:
      file, _, reason = str(e).partition(': ')
      failures.add('image', file, reason, len(image_detections))
      continue
    cameras[scene_id, im_id] = valid[im_id]
    usable += image_detections

  missing = collections.Counter(d.obj_id for d in usable if not os.path.exists(bop.model_path(dataset_dir, d.obj_id)))
  for obj_id, count in sorted(missing.items()):
    failures.add('object', bop.model_path(dataset_dir, obj_id), 'no such model file', count)
  return [d for d in usable if d.obj_id not in missing], cameras


def detection_mask(detection: Detection, scene_path: str) -> np.ndarray | None:
  """The detection's segmentation [H, W] bool: the gt instance's mask_visib png, the decoded RLE, or None."""
  if detection.gt_id is not None:
    path = bop.mask_visib_path(scene_path, detection.im_id, detection.gt_id)
    return bop.read_mask(path) if os.path.exists(path) else None
  if detection.rle is not None:
    return cnos.rle_decode(detection.rle)
  return None


def box_iou(a, b) -> float:
  """Intersection over union of two (x, y, w, h) boxes."""
  ax1, ay1, bx1, by1 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
  inter = max(0.0, min(ax1, bx1) - max(a[0], b[0])) * max(0.0, min(ay1, by1) - max(a[1], b[1]))
  union = a[2] * a[3] + b[2] * b[3] - inter
  return inter / union if union > 0 else 0.0


def match_gt(detection: Detection, gts: list, gt_boxes: list, min_iou: float) -> int | None:
  """The gt instance a detection shows: its own for gt detections, else the same-object instance whose visible
  box overlaps it most (IoU >= min_iou), else None.

  gts: the image's [bop.GtInstance]; gt_boxes: their bbox_visib.
  """
  if detection.gt_id is not None:
    return detection.gt_id
  best, best_iou = None, min_iou
  for gt_id, (gt, box) in enumerate(zip(gts, gt_boxes)):
    iou = box_iou(detection.box, box) if gt.obj_id == detection.obj_id else 0.0
    if iou >= best_iou:
      best, best_iou = gt_id, iou
  return best

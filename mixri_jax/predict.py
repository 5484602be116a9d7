"""The pose of your object in your photograph, on MegaPose's example layout (docs/PREDICT.md):

  python -m mixri_jax.predict EXAMPLE [EXAMPLE ...] [--params pretrained/NAME.msgpack | --workdir RUN [--step N]]
    [--config configs/NAME.py] [--mesh_units mm|m] [--nopictures]

EXAMPLE is a folder of MegaPose's layout (datasets/formats/megapose_example.py: image_rgb.png, camera_data.json,
inputs/object_data.json, meshes/LABEL/), or a folder of such folders. Each gets outputs/object_data.json (the
poses as MegaPose writes them, with MixRI's score and inliers beside) and visualizations/: detections.png,
contour_overlay.png, mesh_overlay.png, all_results.png (the three side by side) and matches_INDEX_LABEL.png
per detection (the query crop and references with the matched points, and the pose). All examples share one
PoseEstimator (evaluate/estimator.py): the network compiles once, each mesh is onboarded once.

A detection that cannot be estimated (no mesh folder for its label, two meshes in it, an empty or unreadable
mesh, a box without area or outside the image, a missing mask) is skipped with a warning naming it and
counted; the others are estimated. An example whose image, camera or detection file is broken, or in which
nothing could be estimated, is one line naming the file, and nothing is written to its outputs/. The exit
status is non-zero when any example failed.
"""
import dataclasses
import os
import sys
import time

import numpy as np
from absl import logging

from mixri_jax import compilation, pretrained, user_errors, vis
from mixri_jax.datasets.formats import bop
from mixri_jax.datasets.formats import megapose_example as example_format
from mixri_jax.evaluate import detections as detections_lib
from mixri_jax.evaluate.estimator import Box, Observation, PoseEstimator
from mixri_jax.evaluate.network import load_params
from mixri_jax.evaluate.setup import needs_network


@dataclasses.dataclass
class Outcome:
  """What one example gave: its input labels, the poses (estimator.Pose or None per input entry), the skipped
  entries [(index, label, reason)], and the files written."""
  example: str
  labels: list
  poses: list
  skipped: list
  outputs: str = ''
  pictures: list = dataclasses.field(default_factory=list)


def example_folders(paths) -> list[str]:
  """The example folders of `paths`: each path itself where it is an example, else its sub-folders that are
  (sorted); a path that is neither is a FileNotFoundError naming it."""
  folders = []
  for path in paths:
    if example_format.is_example(path):
      folders.append(path)
      continue
    found = sorted(os.path.join(path, name) for name in os.listdir(path)) if os.path.isdir(path) else []
    found = [folder for folder in found if example_format.is_example(folder)]
    if not found:
      raise FileNotFoundError(f'{example_format.camera_path(path)}: no such file (neither an example folder '
                              'nor a folder of them)')
    folders += found
  return folders


def object_id(label: str) -> int | None:
  """The BOP object id of a label named as BOP names its models (obj_000005 -> 5), else None: such an object
  gets the references the BOP evaluation gives it (onboarding.object_rng)."""
  stem = label[4:] if label.startswith('obj_') else ''
  return int(stem) if stem.isdigit() else None


def _reason(error: BaseException) -> str:
  """The one line of bad input that skips a detection; an error raised inside a library is a bug and is raised
  again, with its traceback (user_errors.message)."""
  line = user_errors.message(error)
  if line is None:
    raise error
  return line


class Predictor:
  """The examples' objects onboarded on first use and kept (by mesh file), over one PoseEstimator."""

  def __init__(self, estimator: PoseEstimator, mesh_units: str = 'mm'):
    self.estimator, self.mesh_units = estimator, mesh_units
    self._onboarded = {}  # {mesh path: estimator label, or the reason it cannot be onboarded}

  def _onboard(self, example: str, label: str) -> tuple[str, str]:
    """(the estimator's label of EXAMPLE's object `label`, '') or ('', why it cannot be estimated)."""
    try:
      path = os.path.abspath(example_format.mesh_file(example, label))
    except user_errors.USER_ERRORS as error:
      return '', _reason(error)
    if path not in self._onboarded:
      try:
        warning = self.estimator.onboard(path, path, self.mesh_units, obj_id=object_id(label))
        if warning:
          logging.warning('%s', warning)
        self._onboarded[path] = (path, '')
      except user_errors.USER_ERRORS as error:
        self._onboarded[path] = ('', _reason(error))
    return self._onboarded[path]

  def boxes(self, example: str, inputs) -> tuple[list, list]:
    """([Box] of the entries that can be estimated, [(index, label, reason)] of the others)."""
    boxes, skipped = [], []
    for index, item in enumerate(inputs):
      key, reason = self._onboard(example, item.label)
      mask = None
      if not reason and item.mask_path is not None:
        try:
          mask = example_format.read_mask(example, item.mask_path)
        except user_errors.USER_ERRORS as error:
          reason = _reason(error)
      if reason:
        skipped.append((index, item.label, reason))
        boxes.append(None)
      else:
        boxes.append(Box(key, item.box, mask, item.score))
    return boxes, skipped

  def run(self, example: str, pictures: bool = True) -> Outcome:
    """Estimates the poses of one example and writes its outputs (see the module's docstring)."""
    K, resolution = example_format.read_camera(example)
    rgb = example_format.read_image(example, resolution)
    inputs = example_format.read_inputs(example)
    boxes, skipped = self.boxes(example, inputs)
    kept = [box for box in boxes if box is not None]
    [estimated] = self.estimator.estimate([Observation(rgb, K, tuple(kept))]) if kept else [[]]
    estimated = iter(estimated)
    poses = [None if box is None else next(estimated) for box in boxes]
    skipped += [(i, inputs[i].label, pose.skipped) for i, pose in enumerate(poses) if pose is not None and pose.skipped]
    for index, label, reason in skipped:
      logging.warning('%s: skipped detection %d (%s): %s', example_format.inputs_path(example), index, label, reason)
    if all(pose is None or pose.skipped for pose in poses):
      raise ValueError(f'{example_format.inputs_path(example)}: nothing could be estimated '
                       f'({len(inputs)} detections, {len(skipped)} skipped'
                       + (f'; the first: {skipped[0][2]}' if skipped else '') + ')')
    found = [(inputs[i].label, pose) for i, pose in enumerate(poses) if pose is not None and pose.T_m2c is not None]
    outcome = Outcome(example, [item.label for item in inputs], poses, sorted(skipped))
    outcome.outputs = example_format.write_outputs(example, [
        (label, pose.T_m2c, {'score': pose.score, 'num_inliers': pose.num_inliers, 'num_points': pose.num_points,
                             'pose_from': pose.estimate.choice or 'pnp',
                             **({'refiner': pose.estimate.refined} if pose.estimate.refined else {})})
        for label, pose in found])
    if pictures:
      outcome.pictures = self.draw(example, rgb, K, inputs, poses)
    return outcome

  def draw(self, example: str, rgb, K, inputs, poses) -> list[str]:
    """Writes the pictures of an example's estimates into EXAMPLE/visualizations; returns their paths."""
    folder = os.path.join(example, 'visualizations')
    for name in os.listdir(folder) if os.path.isdir(folder) else ():  # a former run's detections
      if name.startswith('matches_') and name.endswith('.png'):
        os.remove(os.path.join(folder, name))
    meshes = {label: self.estimator.objects[obj_id].mesh for label, obj_id in self.estimator.ids.items()}
    posed = [(meshes[pose.label], pose.T_m2c) for pose in poses if pose is not None and pose.T_m2c is not None]
    detections = vis.draw_boxes(rgb, [(item.box, item.label) for item in inputs])
    contours = vis.scene_contours(rgb, K, posed)
    overlay = vis.mesh_overlay(rgb, K, posed)
    written = []
    for name, image in (('detections', detections), ('contour_overlay', contours), ('mesh_overlay', overlay),
                        ('all_results', np.concatenate([detections, contours, overlay], axis=1))):
      written.append(os.path.join(folder, f'{name}.png'))
      vis.write_image(written[-1], image)
    config = self.estimator.config
    for index, (item, pose) in enumerate(zip(inputs, poses)):
      if pose is None or pose.estimate is None:
        continue
      refs = pose.estimate.references
      written.append(os.path.join(folder, f'matches_{index}_{item.label}.png'))
      vis.draw_estimate(written[-1], image=rgb, K=K, mesh=meshes[pose.label], crop=pose.crop.rgb,
                        refs=None if refs is None else refs.rgb, ref_uv=None if refs is None else refs.uv,
                        ref_occ=None if refs is None else refs.occ, pred_uv=pose.estimate.uv,
                        pred_occ_prob=pose.estimate.occ_prob, tau_occ=config.test.tau_occ, T_pred=pose.T_m2c,
                        box=item.box, seed=config.seed, title=f'{item.label} (detection {index})')
    return written


def write_bop_example(dataset_dir: str, detections: str, scene_id: int, im_id: int, out: str,
                      split: str = 'test') -> str:
  """Writes image `im_id` of scene `scene_id` of a BOP dataset as an example folder `out`: its image and camera,
  its detections of `detections` ('gt' or a CNOS-format file, read as the BOP evaluation reads them, masks
  included) and the models of their objects as meshes/obj_ID/obj_ID.ply. Returns `out`."""
  chosen = [d for d in detections_lib.load_detections(dataset_dir, split, detections)
            if (d.scene_id, d.im_id) == (scene_id, im_id)]
  if not chosen:
    raise ValueError(f'{dataset_dir}: no detection of {detections} in image {scene_id}/{im_id}')
  scene_path = bop.scene_dir(dataset_dir, split, scene_id)
  camera = bop.read_scene_camera(os.path.join(scene_path, 'scene_camera.json'), invalid={})[im_id]
  rgb = bop.read_rgb(bop.rgb_path(scene_path, im_id))
  inputs = [example_format.ObjectInput(f'obj_{d.obj_id:06d}', d.box, d.score) for d in chosen]
  masks = [detections_lib.detection_mask(d, scene_path) for d in chosen]
  meshes = {f'obj_{d.obj_id:06d}': bop.model_path(dataset_dir, d.obj_id) for d in chosen}
  example_format.write_example(out, rgb, camera.K, inputs, meshes, masks)
  return out


def format_outcome(outcome: Outcome) -> str:
  """The lines printed for one example: a table of its detections, then where its files went."""
  lines = [f'{outcome.example}: {len(outcome.poses)} detections, '
           f'{sum(p is not None and p.T_m2c is not None for p in outcome.poses)} poses, {len(outcome.skipped)} skipped',
           f'  {"#":>2s} {"label":24s} {"score":>6s} {"inliers":>9s}  {"translation (m)":21s}  pose from']
  reasons = {index: reason for index, _, reason in outcome.skipped}
  for index, (label, pose) in enumerate(zip(outcome.labels, outcome.poses)):
    if index in reasons:
      lines.append(f'  {index:2d} {label:24s} skipped: {reasons[index]}')
    elif pose.T_m2c is None:
      lines.append(f'  {index:2d} {label:24s} no pose (too few matches)')
    else:
      inliers = '-' if pose.num_points is None else f'{pose.num_inliers}/{pose.num_points}'
      t = ' '.join(f'{v:+.3f}' for v in pose.T_m2c[:3, 3])
      source = (pose.estimate.choice or 'pnp') if pose.estimate is not None else ''
      lines.append(f'  {index:2d} {label:24s} {pose.score:6.3f} {inliers:>9s}  {t:21s}  {source}')
  lines.append(f'  poses: {outcome.outputs}')
  if outcome.pictures:
    lines.append(f'  pictures: {os.path.dirname(outcome.pictures[0])}/ ({len(outcome.pictures)} files)')
  return '\n'.join(lines)


def main(paths, config, params_path=None, workdir=None, step=None, mesh_units='mm', pictures=True) -> int:
  """Runs every example of `paths`; prints each one's table; returns the number of examples that failed."""
  examples = example_folders(paths)
  # The network's params (none where config.test's method needs none): a params file or a training run's.
  params = load_params(workdir or params_path, config, step)[0] if needs_network(config) else None
  estimator = PoseEstimator(config, params)
  predictor = Predictor(estimator, mesh_units)
  failed = 0
  for example in examples:
    began = time.perf_counter()
    try:
      outcome = predictor.run(example, pictures)
    except user_errors.USER_ERRORS as error:  # bad input: its one line, and on to the next example
      line = user_errors.message(error)
      if line is None:  # raised inside a library: a bug, with its traceback
        raise
      print(f'mixri_jax.predict: {line}', file=sys.stderr, flush=True)
      failed += 1
      continue
    print(format_outcome(outcome) + f'\n  {time.perf_counter() - began:.1f} s', flush=True)
  return failed


if __name__ == '__main__':
  from absl import app, flags
  from ml_collections import config_flags

  _CONFIG = config_flags.DEFINE_config_file('config', 'configs/cpu.py', 'Experiment config file.', lock_config=True)
  _PARAMS = flags.DEFINE_string('params', None, 'Params file (PATH.msgpack, PATH.json beside it); default the '
                                'params shipped for --config, pretrained/NAME.msgpack.')
  _WORKDIR = flags.DEFINE_string('workdir', None, 'A training run whose checkpoint gives the params instead.')
  _STEP = flags.DEFINE_integer('step', None, 'With --workdir: the checkpoint step (default the newest readable).')
  _MESH_UNITS = flags.DEFINE_enum('mesh_units', 'mm', ['mm', 'm'], 'Units of the meshes (MegaPose: mm).')
  _PICTURES = flags.DEFINE_bool('pictures', True, 'Write EXAMPLE/visualizations/ (--nopictures: poses only).')
  flags.mark_flags_as_mutual_exclusive(['params', 'workdir'])

  def _main(argv):
    if len(argv) < 2:
      raise app.UsageError('give at least one EXAMPLE folder (or a folder of them)')
    compilation.use_persistent_cache()
    config_file = config_flags.get_config_filename(flags.FLAGS['config'])
    params = _PARAMS.value or (None if _WORKDIR.value else pretrained.default_path(config_file))
    sys.exit(1 if main(argv[1:], _CONFIG.value, params, _WORKDIR.value, _STEP.value, _MESH_UNITS.value,
                       _PICTURES.value) else 0)

  user_errors.run(_main, 'mixri_jax.predict')

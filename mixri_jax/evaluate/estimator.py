"""The pose of one's own objects in one's own images: `PoseEstimator`, the Python API behind
`python -m mixri_jax.predict` (docs/PREDICT.md).

  estimator = PoseEstimator(config, load_params(PATH, config)[0])   # the params loaded once (network.load_params)
  estimator.onboard('mug', 'meshes/mug/mug.ply')            # once per object: bank (cached on disk), references
  [[pose]] = estimator.estimate([Observation(rgb, K, [Box('mug', (x, y, w, h))])])
  pose.T_m2c, pose.score, pose.num_inliers

It runs the BOP evaluation's own code, not a copy: objects are onboarded by onboarding.prepare, the boxes of
consecutive images fill the padded jitted batches together (grouping.pipeline, config.test.batch_sizes), and
config.test chooses the method and its switches (test.refiner among them: evaluate/refining.py); only where the images, cameras and meshes come from differs.
The network compiles every batch size of config.test.batch_sizes on the first call of `estimate`, once for
the life of the estimator: later images, objects and calls compile nothing, whatever their number of boxes.
"""
import dataclasses
import math

import ml_collections
import numpy as np

from mixri_jax import mesh as mesh_lib
from mixri_jax.config import check_values
from mixri_jax.datasets import references
from mixri_jax.evaluate import methods, onboarding, refining, scenes
from mixri_jax.evaluate.detections import Detection
from mixri_jax.evaluate.grouping import pipeline
from mixri_jax.evaluate.network import Network
from mixri_jax.evaluate.setup import needs_network
from mixri_jax.geometry import camera
from mixri_jax.geometry.crops import QueryCrop

MAX_BOXES = 1 << 16  # boxes per observation, for the seeds of test.fps_per_query

# A mesh whose bounding sphere is outside these diameters (metres) is likely read in the wrong units.
PLAUSIBLE_DIAMETER_M = (0.005, 5.0)


@dataclasses.dataclass(frozen=True)
class Box:
  """One detection to estimate: the onboarded object `label`, its box (x, y, w, h) in image pixels (BOP's
  convention: x, y of the top-left corner, w, h > 0), optionally its mask [H, W] bool (the crop's background
  is then zeroed, config.data.mask_background) and the detector's score in [0, 1]."""
  label: str
  box: tuple
  mask: np.ndarray | None = None
  score: float = 1.0


@dataclasses.dataclass(frozen=True)
class Observation:
  """One image: rgb [H, W, 3] uint8, its camera K [3, 3] (pixels) and the boxes to estimate in it."""
  rgb: np.ndarray
  K: np.ndarray
  boxes: tuple


@dataclasses.dataclass(frozen=True)
class Pose:
  """The outcome of one Box. T_m2c: [4, 4] float64, object to camera, metres, or None (no pose, or `skipped`);
  score: the CSV score of the BOP evaluation (config.test.score: detection score x RANSAC inlier ratio; with
  test.mask_choice, detection score x the silhouette's IoU with the mask);
  num_inliers / num_points: RANSAC's inliers among the points PnP used (None without a PnP pose);
  skipped: why the box was not estimated ('' when it was); estimate: the method's methods.Estimate (matches,
  references) and crop: the query crop, for pictures."""
  label: str
  box: tuple
  T_m2c: np.ndarray | None
  score: float
  num_inliers: int | None = None
  num_points: int | None = None
  skipped: str = ''
  estimate: methods.Estimate | None = None
  crop: QueryCrop | None = None


def check_mesh_size(mesh: mesh_lib.Mesh, path: str, units: str) -> str:
  """A one-line warning naming `path` where the mesh's diameter is implausible for `units` ('' where not)."""
  diameter = 2 * mesh.radius
  low, high = PLAUSIBLE_DIAMETER_M
  if low <= diameter <= high:
    return ''
  other = 'm' if units == 'mm' else 'mm'
  return (f'{path}: the mesh is {diameter:.4g} m across when read in {units}; if its units are {other}, say '
          f'--mesh_units {other}')


def box_problem(box, shape) -> str:
  """Why a box (x, y, w, h) cannot be estimated in an image of `shape` [H, W, ...] ('' where it can)."""
  if len(box) != 4 or not all(isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v)
                              for v in box):
    return f'the box {list(box)} is not 4 finite numbers'
  x, y, w, h = (float(v) for v in box)
  if w <= 0 or h <= 0:
    return f'the box {list(box)} has no area'
  height, width = shape[:2]
  if x >= width or y >= height or x + w <= 0 or y + h <= 0:
    return f'the box {list(box)} lies outside the {width} x {height} image'
  return ''


class PoseEstimator:
  """MixRI (or config.test's method) on one's own meshes and images.

  config: an experiment config (configs/NAME.py), checked once; params: the network's weights for its model
  (network.load_params of a params file or a training run); None for a method that needs
  none.
  bank_cache: where the 162-view banks of the meshes are kept (default config.test.bank_cache, else
  references.default_cache_root()), one folder per mesh content.
  """

  def __init__(self, config: ml_collections.ConfigDict, params=None, bank_cache: str | None = None):
    check_values(config)
    if config.test.method == 'oracle':
      raise ValueError("test.method='oracle' needs ground-truth poses; use 'network' or 'retrieval'")
    self.config = config
    self.network = None
    if needs_network(config):
      if params is None:
        raise ValueError(f'test.method={config.test.method!r} needs the network\'s params')
      self.network = Network(config, params)
    self.refiner = refining.load_refiner(config)  # test.refiner's network, or None
    self.bank_cache = config.test.bank_cache if bank_cache is None else bank_cache
    self.objects = {}  # {key: onboarding.OnboardedObject}; its obj_id is the one `onboard` was given
    self.ids = {}  # {label: key}
    self._warm = False

  def onboard(self, label: str, mesh, units: str = 'mm', obj_id: int | None = None) -> str:
    """Makes object `label` ready: its mesh (a Mesh in metres, or an obj/ply/glb file in `units`, 'mm' or
    'm'), its bank (rendered once per mesh content, then read from the cache), references and, with a network,
    the bank's descriptors. obj_id seeds the object's reference choice (onboarding.object_rng: BOP's object id
    gives the BOP evaluation's references); default the object's number in onboarding order, from 1. Returns a
    warning where the mesh's size is implausible for its units ('' otherwise); raises FileNotFoundError or
    ValueError naming the file for a missing, unreadable or empty mesh."""
    if units not in ('mm', 'm'):
      raise ValueError(f'mesh units {units!r} are not one of (\'mm\', \'m\')')
    warning = ''
    if not isinstance(mesh, mesh_lib.Mesh):
      path = str(mesh)
      mesh = mesh_lib.load_mesh(path, scale=1e-3 if units == 'mm' else 1.0)
      warning = check_mesh_size(mesh, path, units)
    key = self.ids.get(label) or max(self.objects, default=0) + 1
    bank = references.mesh_bank(mesh, self.bank_cache, self.config.image_size)
    self.objects[key] = onboarding.prepare(key if obj_id is None else obj_id, mesh, bank, self.config, self.network)
    self.ids[label] = key
    return warning

  def _problem(self, box: Box, rgb) -> str:
    if box.label not in self.ids:
      return f'no object {box.label!r} is onboarded'
    problem = box_problem(box.box, rgb.shape)
    if not problem and box.mask is not None and np.shape(box.mask) != rgb.shape[:2]:
      problem = f'its mask is {list(np.shape(box.mask))}, the image {list(rgb.shape[:2])}'
    if not problem and not 0 <= box.score <= 1:
      problem = f'its score {box.score} is not in [0, 1]'
    return problem

  def estimate(self, observations) -> list[list[Pose]]:
    """The poses of every box of every observation, in their order: [[Pose] per observation]. A box that
    cannot be estimated (an object not onboarded, a box without area or outside its image, a mask of another
    size) gets a Pose with `skipped` saying why; the others are estimated. An image that is not
    [H, W, 3] uint8 or whose camera is not a pinhole matrix is a ValueError."""
    images, results, pending = [], [], {}
    for number, observation in enumerate(observations):
      rgb = np.asarray(observation.rgb)
      if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f'observation {number}: the image is {rgb.dtype} {list(rgb.shape)}, not [H, W, 3] uint8')
      if camera.intrinsics_problem(observation.K):
        raise ValueError(f'observation {number}: {camera.intrinsics_problem(observation.K)}')
      poses, kept, pending[number] = [], [], []
      for slot, box in enumerate(observation.boxes):
        problem = self._problem(box, rgb)
        poses.append(Pose(box.label, tuple(box.box), None, 0.0, skipped=problem) if problem else None)
        if not problem:
          detection = Detection(0, number, self.ids[box.label], tuple(float(v) for v in box.box), float(box.score))
          # The seed of test.fps_per_query's references: the box's place in this call, not the estimator's history.
          seed = number * MAX_BOXES + slot
          kept.append((seed, detection, None if box.mask is None else np.asarray(box.mask, bool)))
          pending[number].append((slot, box.label))
      results.append(poses)
      if kept:
        images.append(scenes.Image(0, number, rgb, np.asarray(observation.K, np.float64), None, kept,
                                   [None] * len(kept)))

    def record(group, estimates, seconds):
      del seconds
      estimates = iter(estimates)
      for image in group:
        for (_, d, _), crop, (slot, label) in zip(image.detections, image.crops, pending[image.im_id]):
          estimate = next(estimates)
          inliers = None if estimate.inliers is None else int(np.sum(estimate.inliers))
          T = None if estimate.T_m2c is None else np.asarray(estimate.T_m2c, np.float64)
          results[image.im_id][slot] = Pose(label, d.box, T, float(estimate.score), inliers, estimate.num_points,
                                            estimate=estimate, crop=crop)
    if images and not self._warm:
      for size in self.config.test.batch_sizes:  # every padded shape now, so that no later image compiles
        methods.warm_up(self.network, size, self.config)
        if self.refiner is not None:
          self.refiner.warm_up(size)
      self._warm = True
    pipeline(images, self.config, self.network, self.objects, np.random.default_rng([self.config.seed, 1]), record,
             self.refiner)
    return results

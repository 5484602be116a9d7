"""test.refiner: every pose the method found, refined by render and compare (the paper's Table 5; the refiner
of mixri_jax/refine/ with the params file test.refiner, ours or MegaPose's converted, for
test.refiner_iterations iterations). Off ('') in configs/paper.py's Table 1 pipeline.

The refinement runs on the group's full images after the method's poses (and test.mask_choice's choice) are
known, inside the group's timed part, so the BOP CSV's times include it. A pose the refiner cannot take (behind
the camera, rendering empty, an update that is not finite) keeps its unrefined pose; Estimate.refined says which
happened and the summary counts the kept ones.

Each iteration builds every hypothesis' input on the host (refine/views.py: crop, K renders), runs the refiner
network over all of them at once (jitted, padded to the fixed batch sizes of evaluate/batching.PaddedJit, so a
new count of detections never recompiles), and applies the pose update (refine/update.py) about the reference
point, the object's origin under the hypothesis, as MegaPose does. A hypothesis that fails at any iteration
keeps its input pose and records why: never a crash of the batch, never a silently different pose.
"""
import dataclasses

import jax
import numpy as np
from etils import epath

from mixri_jax.evaluate.batching import PaddedJit
from mixri_jax.refine import params as refiner_params
from mixri_jax.refine import views
from mixri_jax.refine.network import Refiner, input_channels
from mixri_jax.refine.update import update_poses
from mixri_jax.run_store import RunStore

REFINED = 'refined'


@dataclasses.dataclass(frozen=True)
class Hypothesis:
  """One pose to refine: the full image [H, W, 3] uint8, its camera K [3, 3], the object's mesh (metres) and
  the pose T_m2c [4, 4]."""
  image: np.ndarray
  K: np.ndarray
  mesh: object
  T_m2c: np.ndarray


@dataclasses.dataclass(frozen=True)
class Refined:
  """The outcome for one hypothesis: T_m2c [4, 4] float64 (the input pose where `failure` is set) and failure
  ('' or why it kept its input pose)."""
  T_m2c: np.ndarray
  failure: str


def _steps(poses: np.ndarray, cameras: np.ndarray, outputs: np.ndarray) -> np.ndarray:
  """The updated poses [B, 4, 4] float64 on the host, each about its reference point t_ref = its translation,
  their rotations made orthonormal again (MegaPose's normalize_T before each iteration)."""
  moved = np.array(update_poses(poses.astype(np.float32), cameras.astype(np.float32), outputs,
                                poses[:, :3, 3].astype(np.float32)), np.float64)
  for T in moved:
    if np.isfinite(T).all():
      u, _, vt = np.linalg.svd(T[:3, :3])
      T[:3, :3] = u @ vt
  return moved


def _valid(T: np.ndarray) -> str:
  if not np.isfinite(T).all():
    return 'the update is not finite'
  if T[2, 3] <= views.MIN_DEPTH_M:
    return 'the update puts the object behind the camera'
  return ''


def _float32(variables):
  return jax.tree.map(lambda x: np.asarray(x, np.float32), variables)


class PoseRefiner:
  """The refiner network of `config.refiner` with `variables` ({'params', 'batch_stats'}, refine/params.load),
  jitted for config.test.batch_sizes."""

  def __init__(self, config, variables):
    self.config = config.refiner
    model = Refiner(self.config)
    # The network runs as MegaPose's inference (model.eval(): BatchNorm's running statistics).
    self._apply = PaddedJit(lambda v, x: model.apply(v, x, train=False), _float32(variables),
                            config.test.batch_sizes)
    self._points = {}

  def set_variables(self, variables) -> None:
    """Other weights of the same network: nothing recompiles."""
    self._apply.set_params(_float32(variables))

  def warm_up(self, count: int) -> None:
    """Compiles the batch sizes `count` hypotheses use (outside any timed part)."""
    height, width = self.config.input_size
    self._apply.prepare(count, np.zeros((1, height, width, input_channels(self.config)), np.float32))

  def _object_points(self, mesh):
    if id(mesh) not in self._points:
      self._points[id(mesh)] = (mesh, views.object_points(mesh))
    return self._points[id(mesh)][1]

  def refine(self, hypotheses: list, iterations: int) -> list:
    """[Refined] for `hypotheses` after `iterations` rounds of render and compare (module docstring)."""
    poses = [np.asarray(h.T_m2c, np.float64) for h in hypotheses]
    failures = [''] * len(hypotheses)
    for _ in range(iterations):
      active, inputs, cameras = [], [], []
      for i, h in enumerate(hypotheses):
        if failures[i]:
          continue
        try:
          x, K_crop = views.refiner_input(h.image, h.K, h.mesh, self._object_points(h.mesh), poses[i], self.config)
        except views.HypothesisError as error:
          failures[i] = str(error)
          continue
        active.append(i)
        inputs.append(x)
        cameras.append(K_crop)
      if not active:
        break
      moved = _steps(np.stack([poses[i] for i in active]), np.stack(cameras), self._apply(np.stack(inputs)))
      for i, T in zip(active, moved):
        failures[i] = _valid(T)
        if not failures[i]:
          poses[i] = T
    return [Refined(np.asarray(h.T_m2c, np.float64) if failure else T, failure)
            for h, T, failure in zip(hypotheses, poses, failures)]


def load_refiner(config, shared: dict | None = None) -> PoseRefiner | None:
  """The PoseRefiner of config.test.refiner (None without one): a refiner params file, or a refiner training
  run's folder (its refiner.msgpack, written when the run ends; run_store), its params checked against
  config.refiner (a one-line ValueError naming the file otherwise); one per file and batch sizes in `shared`."""
  path = config.test.refiner
  if not path:
    return None
  if epath.Path(path).is_dir():
    params = RunStore(path).refiner_params
    if not params.exists():
      raise FileNotFoundError(f'{params}: test.refiner names a refiner run without its params file (written when '
                              'the run ends; train_refiner.py --export writes its newest checkpoint as one)')
    path = str(params)
  shared = {} if shared is None else shared
  key = ('refiner', path, config.refiner.to_json(), tuple(config.test.batch_sizes))
  if key not in shared:
    shared[key] = PoseRefiner(config, refiner_params.load(path, config.refiner))
  return shared[key]


def refine_estimates(refiner: PoseRefiner, objects: dict, group, estimates: list, config) -> list:
  """The group's estimates (in its detections' order) with each pose refined (module docstring)."""
  hypotheses, where = [], []
  detections = [d for image in group for _, d, _ in image.detections]
  images = [image for image in group for _ in image.detections]
  for i, (image, d, estimate) in enumerate(zip(images, detections, estimates)):
    if estimate.T_m2c is not None:
      hypotheses.append(Hypothesis(image.rgb, image.K, objects[d.obj_id].mesh, estimate.T_m2c))
      where.append(i)
  out = list(estimates)
  if hypotheses:
    for i, result in zip(where, refiner.refine(hypotheses, config.test.refiner_iterations)):
      out[i] = dataclasses.replace(out[i], T_m2c=result.T_m2c, refined=result.failure or REFINED)
  return out

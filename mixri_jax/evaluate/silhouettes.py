"""Poses the detection agrees with: the translation its box implies (test.box_translation) and the hypothesis
whose silhouette best matches its mask (test.mask_choice). Both are test-time deviations from the paper, off in
configs/paper.py (docs/PROTOCOL.md, "Pose"; docs/RESULTS.md measures them on photographs).

- test.box_translation: a PnP pose keeps its rotation and takes the translation of the box
  (methods.box_translation: the object's origin on the ray through the crop centre, at the distance at which it
  fills the crop as it fills its references), as MegaPose initialises depth for every rotation it tries and
  GigaPose and Gen6D take it from the crop's scale.
- test.mask_choice: the hypotheses are the PnP pose (with the box's translation where test.box_translation
  is on) and, for each view of test.retrieval_among (the S references, or the 162 bank views) at
  test.inplane_steps in-plane angles, the pose that view implies (baseline.pose_from_reference); the one whose
  silhouette in the query crop has the highest IoU with the detection's mask is kept. A view's silhouette at an
  angle is its own crop mask rotated about the crop centre (the query-crop rule frames both alike), so the
  templates cost no render; the PnP pose is rendered once. Masks are compared at 1/MASK_GRID of the crop side.
  A detection without a mask keeps the PnP pose, and is counted.
- test.silhouette_refine = n > 0 (with test.mask_choice): the chosen pose is then adjusted for n rounds so that
  its silhouette matches the mask better (`refine_to_mask`, a render-and-compare search that needs no training).
"""
import dataclasses

import cv2
import numpy as np

from mixri_jax.evaluate import baseline
from mixri_jax.evaluate.onboarding import reference_crop
from mixri_jax.geometry import camera, rotations
from mixri_jax.render import render_instances

MASK_GRID = 4  # masks are compared at crop side / MASK_GRID pixels


def downsample(mask: np.ndarray, size: int) -> np.ndarray:
  """[R, R] bool -> [size, size] bool: the cells at least half covered."""
  return cv2.resize(mask.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA) >= 0.5


def angles(steps: int) -> np.ndarray:
  """The in-plane angles tried: [steps] radians, 0 included, evenly spaced."""
  return np.arange(steps) * 2 * np.pi / steps


def view_templates(obj, views, config) -> np.ndarray:
  """[V, A, s, s] bool: the crop mask of each bank view of `views` rotated by each of `angles`, at
  s = config.image_size / MASK_GRID; kept on the object (OnboardedObject.silhouettes) by views."""
  key = (tuple(int(v) for v in views), config.test.inplane_steps, config.image_size)
  if key not in obj.silhouettes:
    size, cells = config.image_size, config.image_size // MASK_GRID
    templates = np.zeros((len(views), config.test.inplane_steps, cells, cells), bool)
    for i, view in enumerate(views):
      mask = reference_crop(obj.bank, int(view), config).mask.astype(np.float32)
      for j, angle in enumerate(angles(config.test.inplane_steps)):
        rotated = cv2.warpAffine(mask, baseline.inplane_map(angle, size), (size, size), flags=cv2.INTER_LINEAR)
        templates[i, j] = downsample(rotated >= 0.5, cells)
    obj.silhouettes[key] = templates
  return obj.silhouettes[key]


def iou(query: np.ndarray, masks: np.ndarray) -> np.ndarray:
  """IoU of the [s, s] bool query mask with each of `masks` [..., s, s] bool -> [...] float64 (0 where both are
  empty)."""
  inter = np.logical_and(masks, query).sum(axis=(-2, -1))
  union = np.logical_or(masks, query).sum(axis=(-2, -1))
  return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def rendered_silhouette(mesh, T_m2c: np.ndarray, crop, size: int, samples: int = MASK_GRID) -> np.ndarray:
  """[s, s] bool: the object's silhouette under T_m2c in the crop camera, s = size / MASK_GRID, rendered with
  samples x samples rays per cell (MASK_GRID: the crop's own pixels) and downsampled as the masks are."""
  cells = size // MASK_GRID
  K = camera.resize_map(cells * samples / size) @ crop.K_crop
  mask = render_instances([mesh], np.asarray(T_m2c, np.float64)[None], K, cells * samples, cells * samples) >= 0
  return downsample(mask, cells)


# test.silhouette_refine's first steps: rotation about the camera axes (radians), the object's image position
# (crop pixels) and its depth (log); each is halved when no move improves the IoU.
REFINE_STEPS = (0.15, 4.0, 0.08)
REFINE_SAMPLES = 2  # rays per cell and side in the search's renders: a quarter of the crop's pixels


def _moved(T: np.ndarray, dof: int, amount: float, K_crop: np.ndarray) -> np.ndarray:
  """T moved along one of its 6 degrees of freedom: 0-2 a rotation about the camera's x, y, z axes through the
  object's origin, 3-4 the origin's image position in x, y (pixels), 5 its depth (log)."""
  T = np.array(T, np.float64)
  if dof < 3:
    axis = np.zeros(3)
    axis[dof] = amount
    T[:3, :3] = rotations.axis_angle_to_matrix(axis) @ T[:3, :3]
  elif dof < 5:
    T[dof - 3, 3] += amount * T[2, 3] / K_crop[dof - 3, dof - 3]
  else:
    T[:3, 3] *= np.exp(amount)
  return T


def refine_to_mask(mesh, T_m2c: np.ndarray, crop, iterations: int, size: int) -> tuple[np.ndarray, float]:
  """test.silhouette_refine: a pose adjusted so that its silhouette matches the detection's mask, by
  `iterations` rounds of a pattern search over its 6 degrees of freedom (`_moved`, REFINE_STEPS): each round
  renders the 12 moves of the current steps and takes the best if it raises the IoU, else halves the steps.
  Returns (T_m2c [4, 4] float64, its IoU). Needs no training: it is render-and-compare with the mask as the
  observation."""
  query = downsample(crop.mask, size // MASK_GRID)
  best = np.array(T_m2c, np.float64)
  render = lambda T: rendered_silhouette(mesh, T, crop, size, REFINE_SAMPLES)
  best_iou = float(iou(query, render(best)))
  steps = np.repeat(REFINE_STEPS, (3, 2, 1)).astype(np.float64)
  for _ in range(iterations):
    moves = [_moved(best, dof, sign * steps[dof], crop.K_crop) for dof in range(6) for sign in (1, -1)]
    scores = [float(iou(query, render(T))) for T in moves]
    if max(scores) > best_iou:
      best, best_iou = moves[int(np.argmax(scores))], max(scores)
    else:
      steps /= 2
  return best, best_iou


@dataclasses.dataclass(frozen=True)
class Choice:
  """The pose kept for one detection: T_m2c [4, 4]; iou: its silhouette's agreement with the mask (None without
  a mask); source: 'pnp' ('pnp, box translation'), 'view V at A deg', either with ', refined' after
  test.silhouette_refine, or 'no mask' (test.mask_choice without a mask to compare)."""
  T_m2c: np.ndarray | None
  iou: float | None
  source: str


def choose(obj, T_pnp, crop, refs, t_box, config) -> Choice:
  """The pose of one detection under test.box_translation and test.mask_choice (module docstring).

  T_pnp: [4, 4] PnP pose or None; crop: its QueryCrop (its .mask the detection's, or None); refs: its
  References; t_box: [3] the box-implied translation (methods.box_translation; None where test.box_translation
  is off)."""
  c = config.test
  pnp = 'pnp'
  if T_pnp is not None and c.box_translation:
    T_pnp = np.array(T_pnp, np.float64)
    T_pnp[:3, 3] = t_box
    pnp = 'pnp, box translation'
  if not c.mask_choice:
    return Choice(T_pnp, None, pnp)
  if crop.mask is None or not crop.mask.any():
    return Choice(T_pnp, None, 'no mask')
  size = config.image_size
  query = downsample(crop.mask, size // MASK_GRID)
  best = Choice(T_pnp, float(iou(query, rendered_silhouette(obj.mesh, T_pnp, crop, size))), pnp) \
      if T_pnp is not None else Choice(None, -1.0, pnp)
  views = np.arange(len(obj.bank)) if c.retrieval_among == 'bank' else refs.views
  scores = iou(query, view_templates(obj, views, config))
  i, j = np.unravel_index(np.argmax(scores), scores.shape)
  if scores[i, j] > best.iou:
    view = int(views[i])
    view_crop = reference_crop(obj.bank, view, config)
    angle = angles(c.inplane_steps)[j]
    T = baseline.pose_from_reference(np.asarray(obj.bank.T_m2c[view], np.float64), view_crop.K_crop, crop.K_crop,
                                     angle, size)
    best = Choice(T, float(scores[i, j]), f'view {view} at {np.degrees(angle):.0f} deg')
  if c.silhouette_refine and best.T_m2c is not None:
    T, score = refine_to_mask(obj.mesh, best.T_m2c, crop, c.silhouette_refine, size)
    best = Choice(T, score, best.source + ', refined')
  return best

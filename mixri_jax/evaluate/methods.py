"""The three ways eval.py turns the crops of a group of detections into poses (config.test.method):

- 'network': MixRI predicts u_{0,k} and O_{0,k} from the query and the references, then PnP (paper 3.3; docs/PROTOCOL.md, "Pose");
- 'oracle': the ground-truth u_{0,k}, O_{0,k} (optionally with pixel noise) go into the same PnP: the upper
  bound of the pipeline for these references and points;
- 'retrieval': the baseline, the pose of the most similar view (evaluate/baseline.py), chosen among the
  object's S references (config.test.retrieval_among = 'references', what MixRI sees) or all its bank views
  ('bank': a template baseline with 162 views).
References are config.test.reference_selection: 'fps' (MixRI, fixed per object, or drawn per query with
test.fps_per_query) or 'retrieval' (MixRI+, per query).

config.test.pose_fallback = 'retrieval' (a deviation from the paper, off in configs/paper.py) makes MixRI robust
to a failing network: a PnP pose that RANSAC supports with too few inliers, or whose translation disagrees with
the one the detection box implies, or no pose at all, is refused and replaced by the retrieval baseline's pose
among the same references (`check_poses`).
"""
import dataclasses
import glob
import hashlib
import os

import ml_collections
import numpy as np
from absl import logging

from mixri_jax import pose
from mixri_jax.files import atomic_write
from mixri_jax.evaluate import baseline, descriptors, silhouettes
from mixri_jax.evaluate.onboarding import (box_distance, num_points, per_query_references, reference_crop,
                                           retrieved_references)
from mixri_jax.datasets.references import References
from mixri_jax.geometry import camera

FALLBACKS = ('none', 'retrieval')


@dataclasses.dataclass(frozen=True)
class Estimate:
  """The outcome of one detection. T_m2c: [4, 4] metres or None (no pose); score: for the CSV;
  references: the references used (None for the baseline); uv [N, 2], occ_prob [N]: the matches PnP saw;
  inliers [N] bool: RANSAC's inliers, and num_points: the points PnP used (None without a PnP pose); choice:
  where test.box_translation or test.mask_choice put the pose (silhouettes.Choice.source; '' when both are off);
  refined: '' (no test.refiner), 'refined', or why the refiner kept the unrefined pose (evaluate/refining.py)."""
  T_m2c: np.ndarray | None
  score: float
  references: References | None = None
  uv: np.ndarray | None = None
  occ_prob: np.ndarray | None = None
  inliers: np.ndarray | None = None
  num_points: int | None = None
  choice: str = ''
  refined: str = ''


def num_references(config: ml_collections.ConfigDict) -> int:
  """S of the network's input: test.num_refs with FPS, 1 + retrieval_neighbours with MixRI+ retrieval."""
  if config.test.reference_selection == 'retrieval':
    return 1 + config.test.retrieval_neighbours
  return config.test.num_refs


def warm_up(network, count: int, config: ml_collections.ConfigDict) -> None:
  """Compiles every batch size that `count` detections will use, so that no image's time includes it."""
  if network is None or count == 0:
    return
  size, num_refs, points = config.image_size, num_references(config), num_points(config)
  crops = np.zeros((1, size, size, 3), np.uint8)
  c = config.test
  if c.reference_selection == 'retrieval' or c.method == 'retrieval' or c.pose_fallback != 'none':
    network.encode.prepare(count, crops)
  if c.method == 'network' and c.cache_reference_features:
    cells = size // 8
    network.match.prepare(count, crops, np.zeros((1, num_refs, cells, cells, config.model.dim), np.float32),
                          np.zeros((1, num_refs, points, 2), np.float32), np.zeros((1, num_refs, points), np.float32))
  elif c.method == 'network':
    network.predict.prepare(count, crops, np.zeros((1, num_refs, size, size, 3), np.uint8),
                            np.zeros((1, num_refs, points, 2), np.float32),
                            np.zeros((1, num_refs, points), np.float32))


def select_references(network, objects: dict, detections, crops, config, seeds=None) -> list[References]:
  """The references of each detection: its object's FPS set, or, with test.fps_per_query, an FPS set drawn for
  this detection (the paper's "for each inference": a start drawn from (config.seed, obj_id, seed of the
  detection)), or (MixRI+) the views around the bank view retrieved by global descriptor from the query crop."""
  if config.test.reference_selection == 'fps' and config.test.fps_per_query:
    return [per_query_references(objects[d.obj_id], seed, config) for d, seed in zip(detections, seeds)]
  if config.test.reference_selection == 'fps':
    return [objects[d.obj_id].fps for d in detections]
  _, anchors, _ = retrieve_views(network, objects, detections, crops, among='bank')
  return [retrieved_references(objects[d.obj_id], anchor, config) for d, anchor in zip(detections, anchors)]


def retrieve_views(network, objects: dict, detections, crops, among: str, references=None):
  """The view of each detection's object most similar to its crop by global descriptor, among its bank views
  (`among` = 'bank') or its FPS references ('references'), or, with `references` ([References] per detection),
  among each detection's own references.

  Returns the crops' feature maps [B, R/8, R/8, D], the views' bank indices [B] and their cosine similarities [B].
  """
  maps = network.encode(np.stack([crop.rgb for crop in crops]))
  anchors, similarities = [], []
  for i, (d, descriptor) in enumerate(zip(detections, descriptors.global_descriptors(maps))):
    bank = objects[d.obj_id].descriptors
    if references is not None:
      views = references[i].views
    else:
      views = np.arange(len(bank)) if among == 'bank' else objects[d.obj_id].fps.views
    anchor = int(views[descriptors.retrieve(descriptor[None], bank[views])[0]])
    anchors.append(anchor)
    similarities.append(float(descriptor @ bank[anchor]))
  return maps, anchors, similarities


def check_depth(T_m2c: np.ndarray, distance: float, tolerance: float) -> np.ndarray:
  """test.depth_check: T_m2c unchanged where its distance |t| is within a factor (1 + tolerance) of the box's
  `distance` (metres), else moved along its ray to that distance (rotation and the image point of the object's
  origin kept). Returns [4, 4] float64."""
  T = np.array(T_m2c, np.float64)
  norm = np.linalg.norm(T[:3, 3])
  if tolerance > 0 and norm > 0 and abs(np.log(norm / distance)) > np.log1p(tolerance):
    T[:3, 3] *= distance / norm
  return T


def box_translation(obj, refs: References, crop, config: ml_collections.ConfigDict) -> np.ndarray:
  """The translation [3] (metres) the detection box implies: the object's origin on the ray through the crop's
  centre, at the distance at which it would fill the crop as it fills its references (`box_distance`)."""
  centre = np.full(2, (config.image_size - 1) / 2)
  ray = camera.pixel_rays(centre, crop.K_crop)
  return box_distance(obj, refs, crop, config) * ray / np.linalg.norm(ray)


def pose_is_supported(estimate: Estimate, t_box: np.ndarray, config: ml_collections.ConfigDict) -> bool:
  """test.pose_fallback's test of a PnP pose: it exists, at least test.fallback_min_inlier_ratio of the
  points PnP used are RANSAC inliers, and its translation lies within test.fallback_translation_tolerance x the
  box's distance of the box-implied translation `t_box`."""
  c = config.test
  if estimate.T_m2c is None or not estimate.num_points:
    return False
  if np.sum(estimate.inliers) / estimate.num_points < c.fallback_min_inlier_ratio:
    return False
  offset = np.linalg.norm(np.asarray(estimate.T_m2c)[:3, 3] - t_box)
  return bool(offset <= c.fallback_translation_tolerance * np.linalg.norm(t_box))


def check_poses(network, objects: dict, detections, crops, references, estimates, config) -> list[Estimate]:
  """test.pose_fallback = 'retrieval' (a deviation from the paper): each estimate that `pose_is_supported`
  refuses is replaced by the retrieval baseline's pose among its own references (`retrieval_estimates`), scored
  detection score x similarity x test.fallback_min_inlier_ratio, so that it ranks below a supported pose of an
  equally scored detection; its references, matches and inliers stay the network's for the error report. The
  other estimates are returned as they are."""
  refused = [i for i, (d, refs, crop, estimate) in enumerate(zip(detections, references, crops, estimates))
             if not pose_is_supported(estimate, box_translation(objects[d.obj_id], refs, crop, config), config)]
  if not refused:
    return list(estimates)
  retrieved = retrieval_estimates(network, objects, [detections[i] for i in refused], [crops[i] for i in refused],
                                  config, [references[i] for i in refused])
  checked = list(estimates)
  for i, fallback in zip(refused, retrieved):
    checked[i] = dataclasses.replace(estimates[i], T_m2c=fallback.T_m2c,
                                     score=fallback.score * config.test.fallback_min_inlier_ratio,
                                     choice='retrieval fallback')
  return checked


def solve_all(references, uvs, occ_probs, detections, crops, config, pool=None, objects=None) -> list[Estimate]:
  """PnP per detection: `pose.solve_pose` on its references' points p_k [N, 3] and the matches u_{0,k} [N, 2]
  with occlusion probabilities [N], in its crop camera K', with config.test's tau_occ and RANSAC settings; on
  the threads of `pool` (a concurrent.futures executor) where given: a solve depends on its inputs alone, so
  the poses do not depend on the threads.

  The CSV score (config.test.score, checked by config.check_values) is the detection score x the RANSAC inlier
  ratio ('det_x_inliers') or the detection score alone ('det'); a detection without a pose scores 0. With
  config.test.depth_check > 0 (a deviation from the paper, off in its config), a pose whose distance disagrees
  with the detection box's (`box_distance`, from `objects`) is moved to it (`check_depth`). config.test.pnp_refine
  = 'lm' (a deviation, off in the paper's config) refines each pose on its inliers (`pose.solve_pose`).
  """
  c = config.test
  if c.depth_check > 0 and objects is None:
    raise ValueError('test.depth_check needs the onboarded objects')

  def solve(refs, uv, occ_prob, d, crop):
    solved = pose.solve_pose(refs.points, uv, occ_prob, crop.K_crop, tau_occ=c.tau_occ,
                             reproj_px=c.ransac_reproj_px, iters=c.ransac_iters, min_points=c.min_points,
                             refine=c.pnp_refine)
    if solved is None:
      return Estimate(None, 0.0, refs, uv, occ_prob)
    ratio = solved.inlier_ratio if c.score == 'det_x_inliers' else 1.0
    T = solved.T_m2c
    if c.depth_check > 0:
      T = check_depth(T, box_distance(objects[d.obj_id], refs, crop, config), c.depth_check)
    return Estimate(T, d.score * ratio, refs, uv, occ_prob, solved.inliers, solved.num_points)
  return list((pool.map if pool is not None else map)(solve, references, uvs, occ_probs, detections, crops))


def agreeing_poses(objects: dict, detections, crops, references, estimates, config) -> list[Estimate]:
  """test.box_translation and test.mask_choice (deviations from the paper, evaluate/silhouettes.py): each pose
  given the box's translation and/or replaced by the hypothesis whose silhouette agrees best with the
  detection's mask. With test.mask_choice, every pose compared with a mask (PnP's kept or a view's) is scored
  detection score x its silhouette IoU; the matches and inliers stay the network's for the error report."""
  chosen = []
  for d, crop, refs, estimate in zip(detections, crops, references, estimates):
    obj = objects[d.obj_id]
    t_box = box_translation(obj, refs, crop, config) if config.test.box_translation else None
    choice = silhouettes.choose(obj, estimate.T_m2c, crop, refs, t_box, config)
    score = estimate.score if choice.iou is None else d.score * max(choice.iou, 0.0)
    source = choice.source if estimate.choice == '' else f'{estimate.choice}; {choice.source}'
    chosen.append(dataclasses.replace(estimate, T_m2c=choice.T_m2c, score=score, choice=source))
  return chosen


def reference_features(network, obj, refs: References, folder: str = '') -> np.ndarray:
  """config.test.cache_reference_features: f_enc of the references `refs` of object `obj` [S, R/8, R/8, D]
  float32, encoded once with the current weights and kept on the object (OnboardedObject.features) and, with
  `folder` (config.test.reference_feature_dir), on disk: FOLDER/obj_ID_VIEWS_WEIGHTS_IMAGES.npy, named by the
  object, its reference views, the network's model and weights (Network.digest) and a digest of the reference
  images themselves (what the encoder reads: a changed mesh or bank changes them), so other weights or another
  mesh never read them. A file of the same object, views and weights made from other images is removed with a
  warning and encoded again; so is an unreadable one."""
  key = tuple(refs.views.tolist())
  if key in obj.features:
    return obj.features[key]
  kept = refs is obj.fps or any(refs is r for r in obj.retrieved.values())
  path = None
  if folder and kept:
    views = hashlib.blake2b(np.asarray(refs.views, np.int64).tobytes(), digest_size=6).hexdigest()
    images = hashlib.blake2b(np.ascontiguousarray(refs.rgb).tobytes(), digest_size=6).hexdigest()
    stem = f'obj_{obj.obj_id:06d}_{views}_{network.digest}'
    path = os.path.join(folder, f'{stem}_{images}.npy')
    if os.path.exists(path):
      try:
        obj.features[key] = np.load(path, allow_pickle=False)
        return obj.features[key]
      except (OSError, ValueError) as e:
        logging.warning('%s: unreadable reference features (%s); encoding them again', path, e)
    for stale in sorted(glob.glob(os.path.join(glob.escape(folder), f'{stem}_*.npy'))):
      if stale != path:
        logging.warning('%s: reference features of other reference images of object %d (its mesh or bank '
                        'changed); encoding them again', stale, obj.obj_id)
        os.remove(stale)
  features = np.asarray(network.encode(refs.rgb), np.float32)
  if not kept:
    return features  # a set drawn for one query (test.fps_per_query): nothing to reuse, nothing kept
  obj.features[key] = features
  if path is not None:
    os.makedirs(folder, exist_ok=True)
    atomic_write(path, lambda f: np.save(f, features, allow_pickle=False))
  return features


def submit_network_estimates(network, objects: dict, detections, crops, config, seeds, pool=None):
  """MixRI: padded batches over the detections, dispatched to the devices at once; returns the function that
  waits for them and solves PnP per detection (on `pool`). With config.test.cache_reference_features the
  references' features come from the object's cache and only the queries are encoded (MixRI.match); without,
  each detection encodes its references again, as the paper does."""
  references = select_references(network, objects, detections, crops, config, seeds)
  queries = np.stack([crop.rgb for crop in crops])
  uv, occ = np.stack([r.uv for r in references]), np.stack([r.occ for r in references])
  if config.test.cache_reference_features:
    folder = config.test.reference_feature_dir
    features = np.stack([reference_features(network, objects[d.obj_id], r, folder)
                         for d, r in zip(detections, references)])
    pending = network.match.submit(queries, features, uv, occ)
  else:
    pending = network.predict.submit(queries, np.stack([r.rgb for r in references]), uv, occ)

  def collect():
    outputs = pending()
    estimates = solve_all(references, outputs['uv'], outputs['occ_prob'], detections, crops, config, pool, objects)
    if config.test.pose_fallback == 'retrieval':
      estimates = check_poses(network, objects, detections, crops, references, estimates, config)
    if config.test.box_translation or config.test.mask_choice:
      estimates = agreeing_poses(objects, detections, crops, references, estimates, config)
    return estimates
  return collect


def oracle_estimates(network, objects: dict, detections, crops, truth, config, seeds, pool=None) -> list[Estimate]:
  """The oracle: truth(i, points) gives (u0 [N, 2], O0 [N]) of detection i for its references' points [N, 3],
  or None where the detection shows no ground-truth instance (a false positive gets no pose)."""
  references = select_references(network, objects, detections, crops, config, seeds)
  matches = [truth(i, refs.points) for i, refs in enumerate(references)]  # in order: the noise is one stream
  solvable = [i for i, m in enumerate(matches) if m is not None]
  solved = solve_all([references[i] for i in solvable], [matches[i][0] for i in solvable],
                     [matches[i][1] for i in solvable], [detections[i] for i in solvable],
                     [crops[i] for i in solvable], config, pool, objects)
  estimates = [Estimate(None, 0.0, refs) for refs in references]
  for i, estimate in zip(solvable, solved):
    estimates[i] = estimate
  return estimates


def retrieval_estimates(network, objects: dict, detections, crops, config, references=None) -> list[Estimate]:
  """The baseline: the most similar reference (or bank view, config.test.retrieval_among; or, with
  `references`, among each detection's own references) by global descriptor, the in-plane angle that best aligns
  its feature map with the query's, and the translation from the box (evaluate/baseline.py). Score: detection
  score x descriptor similarity (clipped at 0)."""
  query_maps, anchors, similarities = retrieve_views(network, objects, detections, crops,
                                                     config.test.retrieval_among, references)
  view_crops = [reference_crop(objects[d.obj_id].bank, anchor, config) for d, anchor in zip(detections, anchors)]
  # Encoded again here rather than kept from onboarding: a bank's maps would take 130 MB per object at the
  # paper's 224 px and D = 256, its descriptors take 166 kB.
  view_maps = network.encode(np.stack([view.rgb for view in view_crops]))
  estimates = []
  for i, d in enumerate(detections):
    angle, _ = descriptors.inplane_angle(query_maps[i], view_maps[i], config.test.inplane_steps)
    T_view = np.asarray(objects[d.obj_id].bank.T_m2c[anchors[i]], np.float64)
    T = baseline.pose_from_reference(T_view, view_crops[i].K_crop, crops[i].K_crop, angle, config.image_size)
    estimates.append(Estimate(T, d.score * max(similarities[i], 0.0)))
  return estimates

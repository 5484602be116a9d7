"""A params file on BOP sets under several methods in one process, and where its correspondences break.

  python bench/accuracy/photo_eval.py --config configs/cpu160.py --params pretrained/cpu160.msgpack \
    --dataset_dir data/lmo_dev --dataset_dir data/lmo_dev_render --out results/photo \
    --methods network,retrieval,oracle --diagnose [--detections gt] [--config.test.num_refs=12 ...]

For each dataset and method (config.test.method; the other settings as the config and its overrides give them)
the same BopEvaluator as eval.py writes OUT/DATASET/METHOD/mixri_DATASET-test.csv and its errors.jsonl, and one
line of scores and error medians is printed. `--dataset_dir` may be given several times, e.g. the LM-O
development set and its rendered copy (bench/accuracy/lmo_devset.py --rendered): the same objects in the same
poses, so the difference between the two is what the photographs' appearance costs.

With --diagnose, for the network method, per detection that shows a gt instance (it needs the gt poses):
- the 2D error of the predicted u_{0,k} against the gt pose projected into the crop, over the points visible
  there (in the crop's bounds and not hidden by the object itself or the other annotated objects: a z-buffer
  test against a render of the image's annotated objects, as the oracle's depth test), in crop pixels; the
  share within one feature cell (8 px) and within 2 cells;
- the visibility: the share of the points whose predicted occlusion (sigmoid > 0.5) agrees with the truth,
  and the share of the visible points that PnP keeps (occ_prob <= test.tau_occ);
- retrieval among the same S references with the network's encoder (global descriptors, as the retrieval
  baseline): the share of detections whose retrieved reference is the one nearest the gt viewing direction,
  and the median out-of-plane angle between the gt and the retrieved view (and the nearest one's, the best
  a choice among these S can do).
Printed per dataset and written to OUT/DATASET/diagnosis.json.

With --fallback RATIO:TOLERANCE,... (and both the network and the retrieval method run), test.pose_fallback =
'retrieval' is replayed at each setting of test.fallback_min_inlier_ratio and
test.fallback_translation_tolerance from the two runs' estimates, without running the network again: the
network's pose where methods.pose_is_supported accepts it (against methods.box_translation), else the
retrieval pose among the same references scored as methods.check_poses scores it; written as
OUT/DATASET/fallback/R_T/mixri_DATASET-test.csv and scored. (The retrieval run retrieves among the object's FPS
references, which are the network's with test.reference_selection = 'fps' and without test.fps_per_query.)
The last line is one JSON object of everything.
"""
import json
import os
import sys
import types

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import numpy as np  # noqa: E402

from mixri_jax import user_errors  # noqa: E402
from mixri_jax.bop import csv_io  # noqa: E402
from mixri_jax.bop.score import score_results  # noqa: E402
from mixri_jax.datasets.formats import bop  # noqa: E402
from mixri_jax.evaluate import descriptors, methods, oracle  # noqa: E402
from mixri_jax.evaluate.detections import detection_mask  # noqa: E402
from mixri_jax.evaluate.network import load_params  # noqa: E402
from mixri_jax.evaluate.run import BopEvaluator  # noqa: E402
from mixri_jax.evaluate.sweep import Setting, evaluate_settings  # noqa: E402
from mixri_jax.config import check_values  # noqa: E402
from mixri_jax.files import write_json  # noqa: E402
from mixri_jax.geometry import camera  # noqa: E402
from mixri_jax.geometry.crops import crop_query  # noqa: E402
from mixri_jax.geometry.rotations import out_of_plane_distance  # noqa: E402
from mixri_jax.mesh import load_mesh  # noqa: E402
from mixri_jax.render.scene import render_scene  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Evaluation config (configs/NAME.py[:arg]).')
_PARAMS = flags.DEFINE_string('params', None, 'Params file exported by mixri_jax.pretrained.')
_DATASET_DIRS = flags.DEFINE_multi_string('dataset_dir', None, 'BOP dataset folder (several: each in turn).')
_DETECTIONS = flags.DEFINE_string('detections', 'gt', "'gt' or a CNOS-format JSON (of every dataset).")
_OUT = flags.DEFINE_string('out', None, 'Output folder.')
_METHODS = flags.DEFINE_list('methods', ['network', 'retrieval', 'oracle'], 'config.test.method values.')
_FALLBACK = flags.DEFINE_list('fallback', [], 'RATIO:TOLERANCE settings of test.pose_fallback to replay.')
_DIAGNOSE = flags.DEFINE_bool('diagnose', False, 'Also the 2D error, visibility and retrieval of the network.')
CELL_PX = 8  # the encoder's output stride: one feature cell


def _name(dataset_dir: str) -> str:
  """The dataset's name in the CSV's name (METHOD_DATASET-SPLIT.csv): its folder's letters and digits."""
  return ''.join(ch for ch in os.path.basename(os.path.normpath(dataset_dir)) if ch.isalnum())


def score_line(method: str, scores: dict) -> dict:
  e = scores['errors']['overall']
  return {'method': method, 'AR': scores['AR'], 'AR_MSSD': scores['AR_MSSD'], 'AR_MSPD': scores['AR_MSPD'],
          'mean_MSSD_MSPD': (scores['AR_MSSD'] + scores['AR_MSPD']) / 2, 'AR_VSD': scores['AR_VSD'],
          'rot_deg_median': e['rot_deg_median'], 'rot_within_15deg': e['rot_within_15deg'],
          'xy_mm_median': e['xy_mm_median'], 'z_mm_median': e['z_mm_median'], 'no_pose': scores['num_failed'],
          'detections': scores['num_detections'], 'seconds_per_image': scores['seconds_per_image']}


class _Scene:
  """The gt of the images of one dataset, read once; the depth of each image's annotated objects rendered once."""

  def __init__(self, dataset_dir: str):
    self.dataset_dir, self.gt, self.cameras, self.meshes, self.depths = dataset_dir, {}, {}, {}, {}

  def pose(self, d):
    key = d.scene_id
    if key not in self.gt:
      path = bop.scene_dir(self.dataset_dir, 'test', key)
      self.gt[key] = bop.read_scene_gt(os.path.join(path, 'scene_gt.json'))
      self.cameras[key] = bop.read_scene_camera(os.path.join(path, 'scene_camera.json'))
    return self.gt[key][d.im_id][d.gt_id].T_m2c

  def depth(self, d, height, width):
    key = (d.scene_id, d.im_id)
    if key not in self.depths:
      gts = self.gt[d.scene_id][d.im_id]
      for gt in gts:
        if gt.obj_id not in self.meshes:
          self.meshes[gt.obj_id] = load_mesh(bop.model_path(self.dataset_dir, gt.obj_id), scale=bop.MM)
      self.depths = {key: render_scene([self.meshes[gt.obj_id] for gt in gts], [gt.T_m2c for gt in gts],
                                       self.cameras[d.scene_id][d.im_id].K, height, width).depth}
    return self.depths[key]


def retrieval_check(network, objects: dict, batch, cache: dict):
  """Retrieval among each detection's S references by the encoder's global descriptors (the baseline's), for
  `batch` [(detection, crop, references, T_gt)]; the references' descriptors are kept in `cache`. Returns
  [(whether it retrieved the reference nearest the gt viewing direction, the retrieved one's out-of-plane angle,
  the nearest one's), degrees] per detection."""
  queries = descriptors.global_descriptors(network.encode(np.stack([crop.rgb for _, crop, _, _ in batch])))
  found = []
  for (d, _, refs, T_gt), query in zip(batch, queries):
    key = (d.obj_id, tuple(refs.views.tolist()))
    if key not in cache:
      cache[key] = descriptors.global_descriptors(network.encode(refs.rgb))
    anchor = refs.views[int(np.argmax(cache[key] @ query))]
    bank = np.asarray(objects[d.obj_id].bank.T_m2c)
    # out_of_plane_distance is the angle between the optical axes in the object frame, over pi.
    angles = 180 * out_of_plane_distance(T_gt[:3, :3], bank[refs.views, :3, :3])
    retrieved = 180 * float(out_of_plane_distance(T_gt[:3, :3], bank[anchor, :3, :3]))
    found.append((retrieved <= angles.min() + 1e-6, retrieved, float(angles.min())))
  return found


def diagnose(evaluator: BopEvaluator, params, estimates, config) -> dict:
  """The network's matches against the gt, and retrieval among its references (see the module docstring)."""
  scene = _Scene(evaluator.dataset_dir)
  network = evaluator.network(params)
  errors, within1, within2, agree, kept, retrieval = [], [], [], [], [], []
  images, reference_descriptors, batch = {}, {}, []
  size, tau = config.image_size, config.data.occlusion_tau

  for d, estimate in estimates:
    if d.gt_id is None or estimate.uv is None:
      continue
    T_gt = scene.pose(d)
    path = bop.scene_dir(evaluator.dataset_dir, 'test', d.scene_id)
    if (d.scene_id, d.im_id) not in images:
      images = {(d.scene_id, d.im_id): bop.read_rgb(bop.rgb_path(path, d.im_id))}
    rgb = images[d.scene_id, d.im_id]
    K = scene.cameras[d.scene_id][d.im_id].K
    crop = crop_query(rgb, K, d.box, detection_mask(d, path), size, config.data.crop_scale,
                      config.data.mask_background)
    refs = estimate.references
    uv, occ = oracle.query_truth(refs.points, T_gt, crop.K_crop, crop.M, scene.depth(d, *rgb.shape[:2]), size, tau)
    visible = occ < 0.5
    if visible.sum():
      error = np.linalg.norm(estimate.uv[visible] - uv[visible], axis=-1)
      errors.append(float(np.median(error)))
      within1.append(float(np.mean(error <= CELL_PX)))
      within2.append(float(np.mean(error <= 2 * CELL_PX)))
      kept.append(float(np.mean(estimate.occ_prob[visible] <= config.test.tau_occ)))
    agree.append(float(np.mean((estimate.occ_prob > 0.5) == ~visible)))
    batch.append((d, crop, refs, T_gt))
    if len(batch) == 64:
      retrieval += retrieval_check(network, evaluator.objects, batch, reference_descriptors)
      batch = []
  if batch:
    retrieval += retrieval_check(network, evaluator.objects, batch, reference_descriptors)
  retrieved_right, retrieved_deg, best_deg = zip(*retrieval) if retrieval else ((), (), ())
  return {'detections': len(errors), 'uv_error_px_median': float(np.median(errors)),
          'within_1_cell': float(np.mean(within1)), 'within_2_cells': float(np.mean(within2)),
          'visibility_agreement': float(np.mean(agree)), 'visible_points_kept': float(np.mean(kept)),
          'retrieval_among_S_top1': float(np.mean(retrieved_right)),
          'retrieval_chance': 1.0 / config.test.num_refs,
          'retrieved_out_of_plane_deg_median': float(np.median(retrieved_deg)),
          'nearest_reference_out_of_plane_deg_median': float(np.median(best_deg))}


def replay_fallback(evaluator: BopEvaluator, network_estimates, retrieval_estimates, config, setting: str,
                    output: str) -> dict:
  """test.pose_fallback = 'retrieval' at `setting` ('RATIO:TOLERANCE') from a network and a retrieval run of the
  same detections (see the module docstring); returns the scores and the share of refused poses."""
  ratio, tolerance = (float(v) for v in setting.split(':'))
  c = config.copy_and_resolve_references()
  c.test.pose_fallback, c.test.fallback_min_inlier_ratio, c.test.fallback_translation_tolerance = \
      'retrieval', ratio, tolerance
  check_values(c)
  rows, refused, cameras = [], 0, {}
  for (d, net), (d_ret, ret) in zip(network_estimates, retrieval_estimates):
    if d != d_ret:
      raise ValueError(f'{output}: the network and retrieval runs list other detections ({d} against {d_ret})')
    if d.scene_id not in cameras:
      path = bop.scene_dir(evaluator.dataset_dir, 'test', d.scene_id)
      cameras[d.scene_id] = bop.read_scene_camera(os.path.join(path, 'scene_camera.json'))
    M = camera.crop_map(d.box, c.data.crop_scale, c.image_size)
    crop = types.SimpleNamespace(K_crop=camera.crop_intrinsics(cameras[d.scene_id][d.im_id].K, M))
    t_box = methods.box_translation(evaluator.objects[d.obj_id], net.references, crop, c)
    if methods.pose_is_supported(net, t_box, c):
      rows.append((d.scene_id, d.im_id, d.obj_id, net.score, net.T_m2c, 0.0))
    else:
      refused += 1
      rows.append((d.scene_id, d.im_id, d.obj_id, ret.score * ratio, ret.T_m2c, 0.0))
  csv_io.write_results(output, csv_io.make_estimates(rows))
  scores = score_results(evaluator.dataset_dir, output, progress=False)
  return {'method': f'network, pose_fallback {setting}', 'AR_MSSD': scores['AR_MSSD'], 'AR_MSPD': scores['AR_MSPD'],
          'mean_MSSD_MSPD': (scores['AR_MSSD'] + scores['AR_MSPD']) / 2, 'AR_VSD': scores['AR_VSD'],
          'AR': scores['AR'], 'refused': refused / max(len(rows), 1)}


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  params = load_params(_PARAMS.value, config)[0]
  shared, everything = {}, {}
  for dataset_dir in _DATASET_DIRS.value:
    name = _name(dataset_dir)
    lines, runs, settings = [], {}, []
    for method in _METHODS.value:
      run_config = config.copy_and_resolve_references()
      run_config.test.method = method
      settings.append(Setting(method, run_config, os.path.join(_OUT.value, name, method, f'mixri_{name}-test.csv'),
                              params))
    for done in evaluate_settings(settings, dataset_dir, _DETECTIONS.value, progress=False, shared=shared,
                                  keep_going=False):
      method = done.setting.name
      runs[method] = done
      lines.append(score_line(method, done.scores))
      print(f'{name} {method}: ' + ' '.join(f'{k} {v:.4g}' if isinstance(v, float) else f'{k} {v}'
                                           for k, v in lines[-1].items() if k != 'method'), flush=True)
      if _DIAGNOSE.value and method == 'network':
        found = diagnose(done.evaluator, params, list(done.estimates), done.setting.config)
        write_json(os.path.join(_OUT.value, name, 'diagnosis.json'), found)
        print(f'{name} diagnosis: ' + ' '.join(f'{k} {v:.4g}' for k, v in found.items()), flush=True)
        lines.append({'method': 'diagnosis', **found})
    for setting in _FALLBACK.value:
      network = runs['network']
      output = os.path.join(_OUT.value, name, 'fallback', setting.replace(':', '_'), f'mixri_{name}-test.csv')
      lines.append(replay_fallback(network.evaluator, network.estimates, runs['retrieval'].estimates,
                                   network.setting.config, setting, output))
      print(f'{name} ' + ' '.join(f'{k} {v:.4g}' if isinstance(v, float) else f'{k} {v}'
                                  for k, v in lines[-1].items()), flush=True)
    everything[name] = lines
  print(json.dumps(everything))


if __name__ == '__main__':
  flags.mark_flags_as_required(['config', 'params', 'dataset_dir', 'out'])
  user_errors.run(main, 'photo_eval.py')

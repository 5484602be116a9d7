"""Where a pose's error comes from: rotation, translation across the image and in depth, and how well the
RANSAC inliers fit, per detection and summarised per object (eval.py writes OUTPUT.errors.jsonl).

No symmetry handling: the rotation error of a symmetric object counts the symmetry as error (the BOP errors,
bop/errors.py, are the symmetry-aware ones). Lengths come in metres and go out in millimetres; translation
errors are also given as % of the object's diameter. Reprojection errors are in crop pixels (the pixels of
the crop camera K' that RANSAC's threshold test.ransac_reproj_px is in) and in full-image pixels.
"""
import json

import numpy as np

from mixri_jax.evaluate import tables
from mixri_jax.files import atomic_write, read_json_lines

ROTATION_WITHIN_DEG = 15.0
# Detection kinds: a pose and a gt instance; a gt instance but no pose; no gt instance (pose or not).
OK, NO_POSE, NO_GT = 'ok', 'no_pose', 'no_gt'
SUMMARY_FIELDS = ('num_detections', 'num_ok', 'num_no_pose', 'num_no_gt', 'rot_deg_median',
                  'rot_within_15deg', 'xy_mm_median', 'z_mm_median', 't_mm_median', 'xy_pct_median',
                  'z_pct_median', 'inliers_median', 'inlier_ratio_median', 'reproj_px_median')


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
  """Geodesic angle between two rotations [3, 3], degrees in [0, 180]: atan2(sin, cos) of R_est^T R_gt,
  accurate near 0 and near 180 alike."""
  R = np.asarray(R_est, np.float64).T @ np.asarray(R_gt, np.float64)
  cos = (np.trace(R) - 1.0) / 2.0
  sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
  return float(np.degrees(np.arctan2(sin, cos)))


def translation_errors_mm(t_est: np.ndarray, t_gt: np.ndarray) -> tuple[float, float, float]:
  """Camera-frame translations [3] metres -> (xy, z, norm) in mm: xy = ||(t_est - t_gt)[:2]|| (across the
  image plane), z = (t_est - t_gt)[2] (signed: > 0 is too far), norm = ||t_est - t_gt||."""
  d = (np.asarray(t_est, np.float64).reshape(3) - np.asarray(t_gt, np.float64).reshape(3)) * 1000.0
  return float(np.hypot(d[0], d[1])), float(d[2]), float(np.linalg.norm(d))


def reprojection_errors_px(points: np.ndarray, uv: np.ndarray, T_m2c: np.ndarray, K: np.ndarray) -> np.ndarray:
  """||pi(K T p_k) - u_k|| per point: points [N, 3] metres, uv [N, 2] pixels of camera K [3, 3] -> [N] pixels."""
  points = np.asarray(points, np.float64).reshape(-1, 3)
  cam = points @ np.asarray(T_m2c, np.float64)[:3, :3].T + np.asarray(T_m2c, np.float64)[:3, 3]
  projected = cam @ np.asarray(K, np.float64).T
  projected = projected[:, :2] / projected[:, 2:3]
  return np.linalg.norm(projected - np.asarray(uv, np.float64).reshape(-1, 2), axis=1)


def crop_scale(M: np.ndarray) -> float:
  """Crop pixels per image pixel of a crop map M [3, 3] (full image -> crop; a scale and a shift)."""
  return float(np.sqrt(abs(np.linalg.det(np.asarray(M, np.float64)[:2, :2]))))


def detection_errors(T_est: np.ndarray | None, T_gt: np.ndarray | None, diameter: float | None) -> dict:
  """The pose errors of one detection: {'kind', 'rot_deg', 'xy_mm', 'z_mm', 't_mm', 'xy_pct', 'z_pct'}.

  T_est, T_gt: [4, 4] metres or None; diameter: metres or None (then the % are None). kind is OK, NO_POSE or
  NO_GT; the errors are None unless it is OK. z_mm is signed, z_pct is |z| as % of the diameter.
  """
  record = dict.fromkeys(('rot_deg', 'xy_mm', 'z_mm', 't_mm', 'xy_pct', 'z_pct'))
  if T_gt is None:
    return {'kind': NO_GT, **record}
  if T_est is None:
    return {'kind': NO_POSE, **record}
  T_est, T_gt = np.asarray(T_est, np.float64), np.asarray(T_gt, np.float64)
  xy, z, norm = translation_errors_mm(T_est[:3, 3], T_gt[:3, 3])
  record.update(rot_deg=rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]), xy_mm=xy, z_mm=z, t_mm=norm)
  if diameter:
    record.update(xy_pct=100.0 * xy / (1000.0 * diameter), z_pct=100.0 * abs(z) / (1000.0 * diameter))
  return {'kind': OK, **record}


def inlier_stats(points, uv, inliers, T_m2c, K_crop, M) -> dict:
  """{'num_inliers', 'reproj_px', 'reproj_image_px'}: RANSAC's inlier count and the inliers' mean
  reprojection error under the solved pose, in crop pixels (camera K_crop) and in image pixels (through the
  crop map M). points [N, 3], uv [N, 2] crop pixels, inliers [N] bool; all None where `inliers` is None."""
  if inliers is None or T_m2c is None:
    return {'num_inliers': None, 'reproj_px': None, 'reproj_image_px': None}
  inliers = np.asarray(inliers, bool)
  if not inliers.any():
    return {'num_inliers': 0, 'reproj_px': None, 'reproj_image_px': None}
  mean = float(reprojection_errors_px(np.asarray(points)[inliers], np.asarray(uv)[inliers], T_m2c, K_crop).mean())
  return {'num_inliers': int(inliers.sum()), 'reproj_px': mean, 'reproj_image_px': mean / crop_scale(M)}


def _median(values):
  values = [v for v in values if v is not None]
  return float(np.median(values)) if values else None


def summarise(records: list[dict]) -> dict:
  """The summary (SUMMARY_FIELDS) of per-detection records (detection_errors + inlier_stats + 'num_points').

  Counts every detection by kind; the medians and the fraction of rotation errors within 15 degrees are over
  the OK detections only (None where there are none); z_mm_median is the median |z|; inliers_median and
  reproj_px_median are over the detections with a pose and a gt instance too, in crop pixels.
  """
  ok = [r for r in records if r['kind'] == OK]
  rotations = [r['rot_deg'] for r in ok]
  summary = {'num_detections': len(records), 'num_ok': len(ok),
             'num_no_pose': sum(r['kind'] == NO_POSE for r in records),
             'num_no_gt': sum(r['kind'] == NO_GT for r in records),
             'rot_deg_median': _median(rotations),
             'rot_within_15deg': float(np.mean(np.array(rotations) <= ROTATION_WITHIN_DEG)) if ok else None,
             'xy_mm_median': _median([r['xy_mm'] for r in ok]),
             'z_mm_median': _median([abs(r['z_mm']) for r in ok]),
             't_mm_median': _median([r['t_mm'] for r in ok]),
             'xy_pct_median': _median([r['xy_pct'] for r in ok]),
             'z_pct_median': _median([r['z_pct'] for r in ok]),
             'inliers_median': _median([r.get('num_inliers') for r in ok]),
             'inlier_ratio_median': _median([r['num_inliers'] / r['num_points'] for r in ok
                                             if r.get('num_inliers') is not None and r.get('num_points')]),
             'reproj_px_median': _median([r.get('reproj_px') for r in ok])}
  return summary


def report(records: list[dict]) -> dict:
  """{'overall': summarise(all), 'per_object': {obj_id (str, as JSON keys are): summarise(its records)},
  'reproj_unit': 'crop px'}: what eval.py adds to its scores as 'errors'."""
  objects = sorted({r['obj_id'] for r in records})
  return {'overall': summarise(records),
          'per_object': {str(o): summarise([r for r in records if r['obj_id'] == o]) for o in objects},
          'reproj_unit': 'crop px'}


def errors_path(output: str) -> str:
  """The per-detection file beside a results CSV: DIR/METHOD_DATASET-SPLIT.errors.jsonl."""
  return output[:-len('.csv')] + '.errors.jsonl' if output.endswith('.csv') else output + '.errors.jsonl'


def write_records(path: str, records: list[dict]) -> None:
  """One JSON object per line, atomically."""
  text = ''.join(json.dumps(r) + '\n' for r in records)
  atomic_write(path, lambda f: f.write(text.encode()))


def read_records(path: str) -> list[dict]:
  """The records of a file written by write_records: written whole, so a line that is not JSON is a FormatError
  naming the file and the line."""
  return read_json_lines(path)


# The report's columns: (header, summary field, decimals).
COLUMNS = (('ok', 'num_ok', 0), ('detections', 'num_detections', 0), ('no pose', 'num_no_pose', 0),
           ('no gt', 'num_no_gt', 0), ('rot deg', 'rot_deg_median', 2), ('<=15deg', 'rot_within_15deg', 3),
           ('xy mm', 'xy_mm_median', 1), ('xy %', 'xy_pct_median', 1), ('z mm', 'z_mm_median', 1),
           ('z %', 'z_pct_median', 1), ('inliers', 'inliers_median', 0), ('reproj px', 'reproj_px_median', 2))


def format_summary(summary: dict, name: str = 'all') -> str:
  """A summary as a one-row table under its header."""
  return tables.format_table([(name, summary)], COLUMNS, 'detections of')


def format_report(errors: dict) -> str:
  """The per-object rows and the overall one (medians over detections with a pose and a gt instance)."""
  rows = [(f'obj {o}', s) for o, s in errors['per_object'].items()] + [('all', errors['overall'])]
  return '\n'.join(['errors (medians over detections with a pose and a gt instance; no symmetry handling; '
                    'reprojection in crop pixels):', tables.format_table(rows, COLUMNS, '')])

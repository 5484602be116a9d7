"""The error report (evaluate/error_report.py): rotation, xy and depth errors against float64 references worked
out by hand, the RANSAC inlier mask that pose.solve_pose exposes without changing its pose, the summary's
counts and medians, and the per-detection file and summary that an oracle evaluation and a noise sweep write."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval_bop_dataset import small_bop_dataset
from mixri_jax.evaluate import error_report
from mixri_jax.evaluate import sweep as sweep_lib
from mixri_jax.config import check_values, load_config
from mixri_jax.evaluate.run import evaluate, format_scores
from mixri_jax.pose import solve_pose

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
K_CROP = np.array([[1150.0, 0, 111.5], [0, 1150.0, 111.5], [0, 0, 1]])


def _pose(rotvec=(0.0, 0.0, 0.0), t=(0.01, -0.02, 0.8)):
  T = np.eye(4)
  T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
  T[:3, 3] = t
  return T


def _project(points, T, K):
  cam = points @ T[:3, :3].T + T[:3, 3]
  return cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]


@pytest.mark.parametrize('degrees', [0.0, 1e-6, 0.5, 30.0, 90.0, 179.0, 180.0])
def test_a_known_rotation_about_any_axis_gives_its_angle(degrees):
  axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
  R_gt = Rotation.from_rotvec([0.3, 0.2, -1.1]).as_matrix()
  R_est = R_gt @ Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix()
  assert error_report.rotation_error_deg(R_est, R_gt) == pytest.approx(degrees, abs=1e-9)
  assert error_report.rotation_error_deg(R_gt, R_est) == pytest.approx(degrees, abs=1e-9)  # symmetric


def test_a_pure_depth_offset_has_no_xy_error_and_a_pure_shift_across_the_image_no_depth_error():
  T_gt = _pose([0.4, -0.1, 0.2], [0.01, -0.02, 0.8])
  deeper = T_gt.copy()
  deeper[2, 3] += 0.012  # 12 mm too far
  record = error_report.detection_errors(deeper, T_gt, diameter=0.15)
  assert record['kind'] == error_report.OK
  assert record['rot_deg'] == pytest.approx(0.0, abs=1e-9)
  assert record['xy_mm'] == pytest.approx(0.0, abs=1e-9) and record['xy_pct'] == pytest.approx(0.0, abs=1e-9)
  assert record['z_mm'] == pytest.approx(12.0) and record['z_pct'] == pytest.approx(8.0)  # 12 / 150
  nearer = T_gt.copy()
  nearer[2, 3] -= 0.003
  assert error_report.detection_errors(nearer, T_gt, 0.15)['z_mm'] == pytest.approx(-3.0)  # signed
  assert error_report.detection_errors(nearer, T_gt, 0.15)['z_pct'] == pytest.approx(2.0)  # |z|
  shifted = T_gt.copy()
  shifted[:2, 3] += [0.003, -0.004]  # a 3-4-5 triangle
  record = error_report.detection_errors(shifted, T_gt, diameter=0.1)
  assert record['xy_mm'] == pytest.approx(5.0) and record['xy_pct'] == pytest.approx(5.0)
  assert record['z_mm'] == pytest.approx(0.0, abs=1e-9) and record['t_mm'] == pytest.approx(5.0)


def test_a_detection_without_gt_or_pose_has_no_errors_and_no_diameter_no_percentages():
  T = _pose()
  assert error_report.detection_errors(T, None, 0.1)['kind'] == error_report.NO_GT
  assert error_report.detection_errors(None, None, 0.1)['kind'] == error_report.NO_GT
  no_pose = error_report.detection_errors(None, T, 0.1)
  assert no_pose['kind'] == error_report.NO_POSE and no_pose['rot_deg'] is None
  unknown = error_report.detection_errors(T, T, None)
  assert unknown['xy_mm'] == 0.0 and unknown['xy_pct'] is None


def test_reprojection_error_in_crop_and_image_pixels():
  rng = np.random.default_rng(0)
  points = rng.uniform(-0.05, 0.05, (50, 3))
  T = _pose([0.5, -0.8, 0.3])
  uv = _project(points, T, K_CROP)
  np.testing.assert_allclose(error_report.reprojection_errors_px(points, uv, T, K_CROP), 0.0, atol=1e-9)
  moved = uv + [3.0, -4.0]
  np.testing.assert_allclose(error_report.reprojection_errors_px(points, moved, T, K_CROP), 5.0, rtol=1e-12)
  M = np.array([[2.0, 0, -10], [0, 2.0, -20], [0, 0, 1]])  # a crop that magnifies twice
  inliers = np.zeros(50, bool)
  inliers[:30] = True
  moved[30:] += 100.0  # outliers do not count
  stats = error_report.inlier_stats(points, moved, inliers, T, K_CROP, M)
  assert stats == {'num_inliers': 30, 'reproj_px': pytest.approx(5.0), 'reproj_image_px': pytest.approx(2.5)}
  assert error_report.inlier_stats(points, moved, None, T, K_CROP, M)['num_inliers'] is None


def test_solve_pose_exposes_its_inliers_and_its_pose_is_opencvs_own():
  rng = np.random.default_rng(1)
  points = rng.uniform(-0.05, 0.05, (120, 3))
  T = _pose([0.5, -0.8, 0.3])
  uv = _project(points, T, K_CROP) + rng.normal(0, 0.5, (120, 2))
  uv[:20] = rng.uniform(0, 224, (20, 2))  # outliers
  occ = np.zeros(120)
  occ[100:] = 0.95  # occluded: not used, never inliers
  result = solve_pose(points, uv, occ, K_CROP)
  assert result.inliers.shape == (120,) and result.inliers.dtype == bool
  assert result.inliers.sum() == result.num_inliers and result.num_points == 100
  assert not result.inliers[100:].any()
  # OpenCV's inliers are those of the best minimal-sample model, not of the refit pose: nearly all true matches
  # and nearly no outliers, each within a little more than the 8 px threshold of the refit pose.
  assert result.inliers[20:100].mean() > 0.95 and result.inliers[:20].sum() <= 2
  errors = error_report.reprojection_errors_px(points, uv, result.T_m2c, K_CROP)
  assert np.median(errors[result.inliers]) < 1.0 and errors[result.inliers].max() < 12.0
  # The same call as before the mask existed: the pose is bit for bit OpenCV's, seeded alike.
  cv2.setRNGSeed(7)
  _, rvec, tvec, inliers = cv2.solvePnPRansac(points[:100], uv[:100], K_CROP, None, iterationsCount=200,
                                              reprojectionError=8.0, confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
  np.testing.assert_array_equal(result.T_m2c[:3, :3], cv2.Rodrigues(rvec)[0])
  np.testing.assert_array_equal(result.T_m2c[:3, 3], tvec.reshape(3))
  np.testing.assert_array_equal(np.flatnonzero(result.inliers), np.sort(inliers.reshape(-1)))


def _record(obj_id, kind, rot=None, xy=None, z=None, inliers=None, points=100):
  record = {'obj_id': obj_id, 'kind': kind, 'rot_deg': rot, 'xy_mm': xy, 'z_mm': z, 't_mm': None if z is None
            else float(np.hypot(xy, z)), 'xy_pct': None if xy is None else xy, 'z_pct': None if z is None
            else abs(z), 'num_inliers': inliers, 'num_points': points, 'reproj_px': None if inliers is None
            else 1.0}
  return record


def test_summary_counts_failures_and_averages_only_detections_with_a_pose_and_a_gt_instance():
  records = [_record(1, 'ok', 10.0, 2.0, -4.0, 80), _record(1, 'ok', 20.0, 4.0, 6.0, 60),
             _record(1, 'ok', 5.0, 6.0, 1.0, 90), _record(2, 'ok', 100.0, 50.0, 30.0, 10),
             _record(2, 'no_pose'), _record(2, 'no_gt', inliers=40), _record(3, 'no_gt')]
  report = error_report.report(records)
  overall = report['overall']
  assert (overall['num_detections'], overall['num_ok'], overall['num_no_pose'], overall['num_no_gt']) == (7, 4, 1, 2)
  assert overall['rot_deg_median'] == 15.0 and overall['rot_within_15deg'] == 0.5
  assert overall['xy_mm_median'] == 5.0 and overall['z_mm_median'] == 5.0  # medians of |z|: 1, 4, 6, 30
  assert overall['inliers_median'] == 70.0 and overall['inlier_ratio_median'] == 0.7
  one = report['per_object']['1']
  assert one['rot_deg_median'] == 10.0 and one['rot_within_15deg'] == pytest.approx(2 / 3)
  assert report['per_object']['3'] == {**dict.fromkeys(error_report.SUMMARY_FIELDS), 'num_detections': 1,
                                       'num_ok': 0, 'num_no_pose': 0, 'num_no_gt': 1}
  json.dumps(report, allow_nan=False)  # None, not NaN, where nothing is averaged
  assert 'obj 1' in error_report.format_report(report)


def test_errors_path_sits_beside_the_results():
  assert error_report.errors_path('out/mixri_lmo-test.csv') == 'out/mixri_lmo-test.errors.jsonl'


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  return small_bop_dataset(tmp_path_factory)


def _oracle(**overrides):
  return load_config('configs/tiny.py', {'test.method': 'oracle', 'test.batch_sizes': (4,), **overrides})


def test_an_oracle_evaluation_writes_one_record_per_detection_and_its_summary_into_the_scores(dataset, tmp_path):
  output = str(tmp_path / 'oracle_synth-test.csv')
  scores = evaluate(_oracle(), '', dataset, os.path.join(dataset, 'detections_cnos.json'), output,
                    progress=False)
  assert scores['errors_file'] == str(tmp_path / 'oracle_synth-test.errors.jsonl')
  records = error_report.read_records(scores['errors_file'])
  assert len(records) == scores['num_detections'] - scores['num_left_out']
  overall = scores['errors']['overall']
  assert overall['num_no_gt'] >= 1  # the file's false positives
  assert overall['num_ok'] + overall['num_no_pose'] + overall['num_no_gt'] == len(records)
  ok = [r for r in records if r['kind'] == 'ok']
  assert len(ok) == overall['num_ok'] > 0
  # Exact correspondences: the poses are the ground truth, every used point an inlier that reprojects exactly.
  assert max(r['rot_deg'] for r in ok) < 0.05 and max(abs(r['z_mm']) for r in ok) < 0.5
  assert all(r['num_inliers'] == r['num_points'] and r['reproj_px'] < 1e-2 for r in ok)
  assert all(r['diameter_mm'] > 0 for r in ok) and overall['rot_within_15deg'] == 1.0
  printed = format_scores(scores).splitlines()
  assert json.loads(printed[-1])['errors'] == json.loads(json.dumps(scores['errors']))
  assert any(line.strip().startswith('all') for line in printed)


def test_a_noise_sweep_carries_the_error_summary_and_the_picture_compares_its_settings(dataset, tmp_path):
  output = str(tmp_path / 'sweep' / 'oracle_synth-test.csv')
  settings = sweep_lib.parse_sweeps(_oracle(), ['test.oracle_noise_px=1,8'])
  rows = sweep_lib.sweep(_oracle(), '', dataset, 'gt', output, settings, progress=False)
  assert [r['setting'] for r in rows] == ['test.oracle_noise_px=1.0', 'test.oracle_noise_px=8.0']
  assert all(field in rows[0] for field in sweep_lib.ERROR_FIELDS)
  assert rows[0]['rot_deg_median'] < rows[1]['rot_deg_median']
  assert rows[0]['reproj_px_median'] < rows[1]['reproj_px_median']
  assert 'rot deg' in sweep_lib.format_summary(rows)
  files = [error_report.errors_path(r['csv']) for r in rows]
  picture = str(tmp_path / 'errors.png')
  result = subprocess.run([sys.executable, 'bench/accuracy/error_report.py', '--out', picture, *files], cwd=ROOT,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, 'PYTHONPATH': ROOT})
  assert result.returncode == 0, result.stderr[-2000:]
  assert 'test.oracle_noise_px=8.0' in result.stdout and os.path.getsize(picture) > 10_000


def test_lm_refinement_fits_the_oracle_poses_closer_to_their_noisy_inliers(dataset, tmp_path):
  """test.pnp_refine='lm' reaches pose.solve_pose from the config: the same RANSAC inliers, and their mean
  reprojection error lower on the whole than under the SQPnP refit."""
  records = {}
  for refine in ('none', 'lm'):
    output = str(tmp_path / refine / 'oracle_synth-test.csv')
    scores = evaluate(_oracle(**{'test.oracle_noise_px': 4.0, 'test.pnp_refine': refine}), '', dataset, 'gt',
                      output, progress=False)
    records[refine] = [r for r in error_report.read_records(scores['errors_file']) if r['kind'] == 'ok']
  assert len(records['lm']) == len(records['none']) > 0
  pairs = [(a['reproj_px'], b['reproj_px']) for a, b in zip(records['none'], records['lm'])]
  assert all(a['num_inliers'] == b['num_inliers'] for a, b in zip(records['none'], records['lm']))
  assert sum(after for _, after in pairs) < sum(before for before, _ in pairs)


def test_an_unknown_pnp_refinement_stops_before_any_work():
  with pytest.raises(ValueError, match="test.pnp_refine: 'gauss'"):
    check_values(_oracle(**{'test.pnp_refine': 'gauss'}))

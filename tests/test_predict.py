"""Poses of one's own meshes in one's own images: the PoseEstimator API and `python -m mixri_jax.predict` on
MegaPose's example layout. The pose of an example made from a BOP test image is the BOP evaluation's pose of the
same detection; outputs/object_data.json follows MegaPose's documented conventions; bad input is skipped (one
detection) or refused (the example) with the file named, and a failed example writes no outputs/."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval_bop_dataset import small_bop_dataset
from mixri_jax import checkpoint_format, predict
from mixri_jax.config import load_config
from mixri_jax.datasets.formats import bop
from mixri_jax.datasets.formats import megapose_example as example_format
from mixri_jax.evaluate.detections import load_detections
from mixri_jax.evaluate.estimator import Box, Observation, PoseEstimator, box_problem, check_mesh_size
from mixri_jax.evaluate.network import init_params
from mixri_jax.evaluate.run import BopEvaluator
from mixri_jax.mesh import load_mesh

pytestmark = pytest.mark.usefixtures('fast_compiles')
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# MegaPose's README, "Run inference on an example": the documented camera, input and output of barbecue-sauce.
MEGAPOSE_CAMERA = ('{"K": [[605.9547119140625, 0.0, 319.029052734375], [0.0, 605.006591796875, 249.67617797851562],'
                   ' [0.0, 0.0, 1.0]], "resolution": [480, 640]}')
MEGAPOSE_INPUTS = '[{"label": "barbecue-sauce", "bbox_modal": [384, 234, 522, 455]}]'
MEGAPOSE_OUTPUTS = ('[{"label": "barbecue-sauce", "TWO": [[0.5453961536730983, 0.6226545207599095, '
                    '-0.43295293693197473, 0.35692612413663855], [0.10723329335451126, 0.07313819974660873, '
                    '0.45735278725624084]]}]')


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  return small_bop_dataset(tmp_path_factory)


@pytest.fixture(scope='module')
def config(tmp_path_factory):
  return load_config('configs/tiny.py', {'test.batch_sizes': (4,),
                                         'test.bank_cache': str(tmp_path_factory.mktemp('banks'))})


@pytest.fixture(scope='module')
def params(config):
  return init_params(config)


@pytest.fixture(scope='module')
def predictor(config, params):
  return predict.Predictor(PoseEstimator(config, params))


def _image_with_most_detections(dataset):
  counts = {}
  for d in load_detections(dataset, 'test', 'gt'):
    counts[d.scene_id, d.im_id] = counts.get((d.scene_id, d.im_id), 0) + 1
  return max(counts, key=counts.get)


def test_example_pose_is_the_bop_evaluations_pose(dataset, config, params, predictor, tmp_path):
  scene_id, im_id = _image_with_most_detections(dataset)
  evaluated, _ = BopEvaluator(config, dataset, 'gt', progress=False).run(params, str(tmp_path / 'mixri_synth-test.csv'))
  expected = [(d, e) for d, e in evaluated if (d.scene_id, d.im_id) == (scene_id, im_id)]
  example = predict.write_bop_example(dataset, 'gt', scene_id, im_id, str(tmp_path / 'example'))
  outcome = predictor.run(example, pictures=False)
  assert len(outcome.poses) == len(expected) >= 2 and not outcome.skipped
  posed = 0
  for (detection, estimate), label, pose in zip(expected, outcome.labels, outcome.poses):
    assert label == f'obj_{detection.obj_id:06d}'
    assert (estimate.T_m2c is None) == (pose.T_m2c is None)
    if pose.T_m2c is not None:
      posed += 1
      np.testing.assert_allclose(pose.T_m2c, estimate.T_m2c, rtol=0, atol=1e-6)
      assert pose.score == pytest.approx(estimate.score, abs=1e-6)
  assert posed >= 1
  written = example_format.read_outputs(outcome.outputs)
  assert [label for label, _ in written] == [l for l, p in zip(outcome.labels, outcome.poses) if p.T_m2c is not None]
  for (_, T), pose in zip(written, [p for p in outcome.poses if p.T_m2c is not None]):
    np.testing.assert_allclose(T, pose.T_m2c, atol=1e-9)


def test_second_example_compiles_nothing_and_pictures_are_written(dataset, predictor, tmp_path):
  first = predict.write_bop_example(dataset, 'gt', 0, 0, str(tmp_path / 'a'))
  second = predict.write_bop_example(dataset, 'gt', 0, 1, str(tmp_path / 'b'))
  predictor.run(first, pictures=False)
  network = predictor.estimator.network
  compiled = (network.predict.num_compiled, network.encode.num_compiled, network.match.num_compiled)
  outcome = predictor.run(second)
  assert (network.predict.num_compiled, network.encode.num_compiled, network.match.num_compiled) == compiled
  names = {os.path.basename(p) for p in outcome.pictures}
  assert {'detections.png', 'contour_overlay.png', 'mesh_overlay.png', 'all_results.png'} <= names
  assert any(name.startswith('matches_') for name in names)
  assert all(os.path.getsize(p) > 0 for p in outcome.pictures)


def test_megapose_documented_example_reads_and_round_trips(tmp_path):
  example = tmp_path / 'barbecue-sauce'
  (example / 'inputs').mkdir(parents=True)
  (example / 'camera_data.json').write_text(MEGAPOSE_CAMERA)
  (example / 'inputs' / 'object_data.json').write_text(MEGAPOSE_INPUTS)
  K, resolution = example_format.read_camera(str(example))
  assert resolution == (480, 640) and K[0, 0] == 605.9547119140625 and K[1, 2] == 249.67617797851562
  [item] = example_format.read_inputs(str(example))
  assert item.label == 'barbecue-sauce' and item.box == (384, 234, 138, 221) and item.mask_path is None
  outputs = tmp_path / 'outputs.json'
  outputs.write_text(MEGAPOSE_OUTPUTS)
  [(label, T)] = example_format.read_outputs(str(outputs))
  documented = json.loads(MEGAPOSE_OUTPUTS)[0]['TWO']
  # MegaPose's Transform reads [qx, qy, qz, qw] as Eigen's coefficients: scipy's scalar-last order.
  np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(documented[0]).as_matrix(), atol=1e-12)
  np.testing.assert_allclose(T[:3, 3], documented[1], atol=0)
  path = example_format.write_outputs(str(example), [(label, T, {})])
  [entry] = json.loads(open(path).read())
  assert entry['label'] == 'barbecue-sauce'
  np.testing.assert_allclose(entry['TWO'][0], documented[0], atol=1e-12)  # qw > 0 there: the same sign
  np.testing.assert_allclose(entry['TWO'][1], documented[1], atol=0)


def _one_object_example(dataset, tmp_path, name='ex'):
  """An example of the image with most detections, reduced to two of its detections."""
  scene_id, im_id = _image_with_most_detections(dataset)
  example = predict.write_bop_example(dataset, 'gt', scene_id, im_id, str(tmp_path / name))
  entries = json.loads(open(example_format.inputs_path(example)).read())[:2]
  with open(example_format.inputs_path(example), 'w') as f:
    json.dump(entries, f)
  return example, entries


def test_bad_example_inputs_refused_with_the_file_and_nothing_written(dataset, predictor, tmp_path):
  example, _ = _one_object_example(dataset, tmp_path, 'no_image')
  os.remove(os.path.join(example, 'image_rgb.png'))
  with pytest.raises(FileNotFoundError, match='image_rgb.png: no such image'):
    predictor.run(example)
  example, _ = _one_object_example(dataset, tmp_path, 'resolution')
  camera = json.loads(open(example_format.camera_path(example)).read())
  camera['resolution'] = [camera['resolution'][0] + 1, camera['resolution'][1]]
  with open(example_format.camera_path(example), 'w') as f:
    json.dump(camera, f)
  with pytest.raises(ValueError, match='image_rgb.png: the image is .* but .*camera_data.json says resolution'):
    predictor.run(example)
  example, entries = _one_object_example(dataset, tmp_path, 'all_bad')
  for entry in entries:
    entry['bbox_modal'] = [10, 10, 10, 30]  # no area
  with open(example_format.inputs_path(example), 'w') as f:
    json.dump(entries, f)
  with pytest.raises(ValueError, match='object_data.json: nothing could be estimated .* has no area'):
    predictor.run(example)
  for name in ('no_image', 'resolution', 'all_bad'):
    assert not os.path.exists(tmp_path / name / 'outputs')
    assert not os.path.exists(tmp_path / name / 'visualizations')


@pytest.mark.parametrize('flaw', ['no_mesh_folder', 'two_meshes', 'empty_mesh', 'box_outside', 'box_no_area',
                                  'missing_mask'])
def test_one_bad_detection_is_skipped_named_and_the_other_estimated(dataset, predictor, tmp_path, flaw):
  example, entries = _one_object_example(dataset, tmp_path)
  label = entries[0]['label']
  folder = os.path.join(example, 'meshes', label)
  expected = {'no_mesh_folder': 'no mesh folder', 'two_meshes': '2 meshes', 'empty_mesh': 'empty mesh',
              'box_outside': 'lies outside', 'box_no_area': 'has no area', 'missing_mask': 'no such mask file'}[flaw]
  if flaw == 'no_mesh_folder':
    entries[0]['label'] = 'unknown-object'
  elif flaw == 'two_meshes':
    mesh = next(n for n in os.listdir(folder) if n.endswith('.ply'))
    with open(os.path.join(folder, mesh), 'rb') as src, open(os.path.join(folder, 'copy.obj'), 'wb') as dst:
      dst.write(src.read())
  elif flaw == 'empty_mesh':
    mesh = next(n for n in os.listdir(folder) if n.endswith('.ply'))
    with open(os.path.join(folder, mesh), 'w') as f:
      f.write('ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nproperty list uchar int vertex_indices\n'
              'end_header\n')
  elif flaw == 'box_outside':
    entries[0]['bbox_modal'] = [1000, 1000, 1100, 1100]
  elif flaw == 'box_no_area':
    entries[0]['bbox_modal'] = [50, 50, 80, 50]
  else:
    entries[0]['mask'] = 'inputs/masks/missing.png'
  if entries[1]['label'] == label and flaw in ('two_meshes', 'empty_mesh'):
    pytest.skip('both detections show the same object')
  with open(example_format.inputs_path(example), 'w') as f:
    json.dump(entries, f)
  outcome = predictor.run(example, pictures=False)
  [(index, _, reason)] = outcome.skipped
  assert index == 0 and expected in reason
  assert outcome.poses[1] is not None and not outcome.poses[1].skipped
  written = json.loads(open(outcome.outputs).read())
  assert all(entry['label'] != entries[0]['label'] or flaw == 'no_mesh_folder' for entry in written)
  assert 'skipped' in predict.format_outcome(outcome)


def test_api_boxes_and_mesh_units(config, params, dataset):
  assert box_problem((0, 0, 10, 10), (240, 320)) == ''
  assert 'no area' in box_problem((0, 0, 0, 10), (240, 320))
  assert 'outside' in box_problem((-20, 0, 10, 10), (240, 320))
  assert 'finite' in box_problem((0, float('nan'), 10, 10), (240, 320))
  model = bop.model_path(dataset, load_detections(dataset, 'test', 'gt')[0].obj_id)
  assert check_mesh_size(load_mesh(model, scale=1e-3), model, 'mm') == ''
  warning = check_mesh_size(load_mesh(model, scale=1.0), model, 'm')
  assert warning.startswith(model) and '--mesh_units mm' in warning
  estimator = PoseEstimator(config, params)
  with pytest.raises(ValueError, match='not one of'):
    estimator.onboard('x', model, units='cm')
  assert estimator.onboard('x', model) == ''
  rgb = np.zeros((240, 320, 3), np.uint8)
  K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
  [[unknown, outside]] = estimator.estimate([Observation(rgb, K, (Box('y', (0, 0, 10, 10)),
                                                                   Box('x', (400, 0, 10, 10))))])
  assert 'no object' in unknown.skipped and 'outside' in outside.skipped and outside.T_m2c is None
  with pytest.raises(ValueError, match='not a 3 x 3 pinhole'):
    estimator.estimate([Observation(rgb, np.eye(3) * 0, ())])
  with pytest.raises(ValueError, match='oracle'):
    PoseEstimator(load_config('configs/tiny.py', {'test.method': 'oracle'}), params)


@pytest.mark.slow  # the command in a subprocess, compiling the network
def test_command_on_a_folder_of_examples_goes_past_a_broken_one(dataset, params, tmp_path, command_env):
  params_file = tmp_path / 'tiny.msgpack'
  params_file.write_bytes(checkpoint_format.params_bytes(params))
  good = predict.write_bop_example(dataset, 'gt', 0, 0, str(tmp_path / 'examples' / 'a'))
  broken = str(tmp_path / 'examples' / 'b')
  shutil.copytree(good, broken)
  os.remove(os.path.join(broken, 'image_rgb.png'))
  result = subprocess.run([sys.executable, '-m', 'mixri_jax.predict', str(tmp_path / 'examples'), '--config',
                           'configs/tiny.py', '--params', str(params_file), '--nopictures',
                           f'--config.test.bank_cache={tmp_path / "banks"}'], cwd=ROOT, capture_output=True,
                          text=True, env=command_env, timeout=600)
  assert result.returncode == 1, result.stderr[-2000:]
  errors = [line for line in result.stderr.splitlines() if line.startswith('mixri_jax.predict:')]
  assert errors == [f'mixri_jax.predict: {broken}/image_rgb.png: no such image']
  assert f'{good}: ' in result.stdout and 'poses:' in result.stdout
  assert os.path.isfile(example_format.outputs_path(good))
  assert not os.path.exists(os.path.join(broken, 'outputs'))


def test_mask_choice_and_refinement_reach_the_outputs(dataset, params, tmp_path):
  config = load_config('configs/tiny.py', {'test.batch_sizes': (4,), 'test.bank_cache': str(tmp_path / 'banks'),
                                           'test.mask_choice': True, 'test.silhouette_refine': 2})
  example = predict.write_bop_example(dataset, 'gt', 0, 0, str(tmp_path / 'example'))
  outcome = predict.Predictor(PoseEstimator(config, params)).run(example, pictures=False)
  written = json.loads(open(outcome.outputs).read())
  assert written and all(entry['pose_from'].endswith(', refined') for entry in written)
  assert all(0 <= entry['score'] <= 1 for entry in written)
  table = predict.format_outcome(outcome)
  assert 'refined' in table and 'None/None' not in table

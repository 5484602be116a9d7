"""Render and compare for the refiner (refine/views.py, evaluate/refining.py): MegaPose's crop, its views and
their renders checked against geometry worked out by hand, the refinement loop's updates and failures, and
test.refiner in the BOP evaluation."""
import json

import jax
import numpy as np
import pytest
import trimesh

from eval_bop_dataset import small_bop_dataset
from mixri_jax.config import load_config
from mixri_jax.evaluate.network import init_params
from mixri_jax.evaluate.refining import Hypothesis, PoseRefiner, load_refiner
from mixri_jax.evaluate.run import BopEvaluator
from mixri_jax.geometry import camera, rotations
from mixri_jax.mesh import Mesh
from mixri_jax.refine import params as refiner_params
from mixri_jax.refine import views
from mixri_jax.refine.network import POSE_OUTPUTS, init_variables, input_channels

pytestmark = pytest.mark.usefixtures('fast_compiles')
K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
IDENTITY_UPDATE = np.array([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])  # 6D identity, no image motion, depth ratio 1


def _box(extents=(0.06, 0.04, 0.02)) -> Mesh:
  box = trimesh.creation.box(extents=extents)
  return Mesh.from_trimesh(trimesh.Trimesh(box.vertices, box.faces, face_colors=[200, 100, 50, 255], process=False))


def _pose(rotvec=(0.3, -0.2, 0.1), t=(0.02, -0.01, 0.5)):
  return rotations.make_pose(rotations.axis_angle_to_matrix(np.array(rotvec)), np.array(t))


@pytest.fixture(scope='module')
def config():
  return load_config('configs/tiny.py')


def test_crop_centres_the_origin_and_frames_the_object_with_megapose_margin():
  mesh, T, size = _box(), _pose(), (48, 64)
  points = views.object_points(mesh)
  M = views.crop_map(points, T, K, size)
  uv = camera.project(rotations.transform_points(T, points), M @ K)
  centre = camera.project(T[None, :3, 3], M @ K)[0]
  np.testing.assert_allclose(centre, [(64 - 1) / 2, (48 - 1) / 2], atol=1e-9)
  # The farther side of the object reaches 1 / LAMBDA of the half-extent on the limiting axis.
  reach = np.abs(uv - centre).max(axis=0) / (np.array([64, 48]) / 2)
  assert reach.max() == pytest.approx(1 / views.LAMBDA, rel=1e-9)
  assert np.all(reach <= 1 / views.LAMBDA + 1e-9)


def test_crop_refuses_a_hypothesis_behind_the_camera():
  with pytest.raises(views.HypothesisError, match='behind the camera'):
    views.crop_map(views.object_points(_box()), _pose(t=(0.0, 0.0, -0.5)), K, (48, 64))


def test_front_views_look_at_the_origin_from_45_degrees():
  T = _pose(t=(0.1, -0.05, 0.6))
  poses = views.view_poses(T, 6)
  np.testing.assert_allclose(poses[0], T)
  distance = np.linalg.norm(T[:3, 3])
  for pose in poses[1:]:
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    # The object's origin on each view's optical axis.
    np.testing.assert_allclose(pose[:2, 3], 0.0, atol=1e-12)
  assert poses[1][2, 3] == pytest.approx(distance)  # view 1: the camera aimed at the origin, not moved
  for side in poses[2:]:
    assert side[2, 3] == pytest.approx(np.sqrt(2) * distance)  # moved by |t| sideways, aimed back at it
  # Right and left views see the object turned by +-45 degrees (exactly, about the camera's y axis, for an
  # object on the optical axis; the up direction is kept, so off the axis nearly).
  def angle(a, b):
    relative = a[:3, :3] @ b[:3, :3].T
    return np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
  assert angle(poses[2], poses[3]) == pytest.approx(90.0, abs=0.5)
  on_axis = views.view_poses(_pose(t=(0.0, 0.0, 0.6)), 4)
  assert angle(on_axis[2], on_axis[0]) == pytest.approx(45.0) and angle(on_axis[3], on_axis[0]) == pytest.approx(45.0)
  np.testing.assert_allclose((on_axis[2][:3, :3] @ on_axis[0][:3, :3].T)[1], [0.0, 1.0, 0.0], atol=1e-12)
  with pytest.raises(ValueError, match='num_views=7'):
    views.view_poses(T, 7)


def test_renders_colour_and_megapose_normals_of_a_face_seen_head_on():
  mesh, size = _box(), (48, 64)
  T = rotations.make_pose(np.eye(3), np.array([0.0, 0.0, 0.4]))
  M = views.crop_map(views.object_points(mesh), T, K, size)
  out = views.render_views(mesh, T[None], (M @ K)[None], size, normals=True)
  centre = out[24, 32]
  np.testing.assert_allclose(centre[:3], np.array([200, 100, 50]) / 255.0, atol=1e-6)  # ambient light: the colour
  # The face towards the camera: OpenCV normal (0, 0, -1) is OpenGL (0, 0, 1), coloured (0.5, 0.5, 1).
  np.testing.assert_allclose(centre[3:], [0.5, 0.5, 1.0], atol=1e-6)
  assert np.all(out[0, 0] == 0)  # the background


def test_observed_crop_resamples_the_image_through_the_map():
  image = np.zeros((480, 640, 3), np.uint8)
  image[200:280, 300:340] = 255
  M = np.array([[0.5, 0.0, -100.0], [0.0, 0.5, -80.0], [0.0, 0.0, 1.0]])
  crop = views.observed_crop(image, M, (48, 64))
  # Image pixel (x, y) lands at (0.5 x - 100, 0.5 y - 80): the bright block covers x 50..69, y 20..39 there.
  assert crop[30, 60].tolist() == [1.0, 1.0, 1.0] and crop[10, 10].tolist() == [0.0, 0.0, 0.0]


def _variables_with_bias(refiner_config, bias):
  """Weights whose every output is `bias`: the trunk zeroed, the head's bias set."""
  variables = jax.tree.map(np.zeros_like, jax.tree.map(np.asarray, init_variables(refiner_config)))
  variables['batch_stats'] = jax.tree.map(np.ones_like, variables['batch_stats'])
  variables['params']['pose_fc']['bias'] = np.asarray(bias, np.float32)
  return variables


@pytest.fixture(scope='module')
def pose_refiner(config):
  """One compiled refiner for the module's tests; each sets its own weights (nothing recompiles)."""
  return PoseRefiner(config, _variables_with_bias(config.refiner, IDENTITY_UPDATE))


def _refiner_with_bias(refiner, config, bias):
  refiner.set_variables(_variables_with_bias(config.refiner, bias))
  return refiner


def test_refinement_applies_the_update_and_keeps_a_failed_hypothesis(config, pose_refiner):
  assert config.refiner.num_views <= views.MAX_VIEWS
  image = np.full((480, 640, 3), 90, np.uint8)
  mesh, T = _box(), _pose()
  ok = Hypothesis(image, K, mesh, T)
  behind = Hypothesis(image, K, mesh, _pose(t=(0.0, 0.0, -0.4)))
  same = _refiner_with_bias(pose_refiner, config, IDENTITY_UPDATE).refine([ok, behind], iterations=2)
  np.testing.assert_allclose(same[0].T_m2c, T, atol=1e-6)
  assert same[0].failure == '' and 'behind the camera' in same[1].failure
  np.testing.assert_array_equal(same[1].T_m2c, behind.T_m2c)
  # vx = 8 crop pixels: the origin moves right by 8 / scale image pixels at the same depth; vz = 1.1: depth x 1.1.
  bias = IDENTITY_UPDATE.copy()
  bias[6], bias[8] = 8.0, 1.1
  moved = _refiner_with_bias(pose_refiner, config, bias).refine([ok], iterations=1)[0]
  scale = views.crop_map(views.object_points(mesh), T, K, tuple(config.refiner.input_size))[0, 0]
  before, after = camera.project(T[None, :3, 3], K)[0], camera.project(moved.T_m2c[None, :3, 3], K)[0]
  np.testing.assert_allclose(after - before, [8.0 / scale, 0.0], atol=1e-3)
  assert moved.T_m2c[2, 3] == pytest.approx(1.1 * T[2, 3], rel=1e-6)
  np.testing.assert_allclose(moved.T_m2c[:3, :3], T[:3, :3], atol=1e-6)
  assert POSE_OUTPUTS == len(bias) and input_channels(config.refiner) > 3


def test_refinement_records_an_update_that_is_not_finite(config, pose_refiner):
  bias = IDENTITY_UPDATE.copy()
  bias[8] = np.nan
  T = _pose()
  hypothesis = Hypothesis(np.zeros((480, 640, 3), np.uint8), K, _box(), T)
  refined = _refiner_with_bias(pose_refiner, config, bias).refine([hypothesis], 1)
  assert refined[0].failure == 'the update is not finite'
  np.testing.assert_array_equal(refined[0].T_m2c, T)


def _write_refiner(config, bias, path, **layout):
  refiner = config.refiner.copy_and_resolve_references()
  for name, value in layout.items():
    setattr(refiner, name, value)
  info = {'refiner': refiner_params.refiner_fields(refiner)}
  refiner_params.save(str(path), _variables_with_bias(refiner, bias), info)
  return str(path)


def test_evaluation_refines_every_pose_and_records_it(tmp_path_factory, tmp_path):
  dataset = small_bop_dataset(tmp_path_factory)
  config = load_config('configs/tiny.py', {'test.batch_sizes': (4,), 'test.bank_cache': str(tmp_path / 'banks')})
  params = init_params(config)
  shared = {}
  plain, plain_scores = BopEvaluator(config, dataset, 'gt', progress=False, shared=shared).run(
      params, str(tmp_path / 'plain_synth-test.csv'))
  bias = IDENTITY_UPDATE.copy()
  bias[8] = 1.25  # every refined pose 1.25 times as far, per iteration
  config.test.refiner = _write_refiner(config, bias, tmp_path / 'refiner.msgpack')
  config.test.refiner_iterations = 2
  refined, scores = BopEvaluator(config, dataset, 'gt', progress=False, shared=shared).run(
      params, str(tmp_path / 'refined_synth-test.csv'))
  posed = 0
  for (d0, e0), (d1, e1) in zip(plain, refined):
    assert d0 == d1 and (e0.T_m2c is None) == (e1.T_m2c is None)
    if e0.T_m2c is None:
      assert e1.refined == ''
      continue
    posed += 1
    assert e1.refined == 'refined'
    np.testing.assert_allclose(e1.T_m2c[:3, 3], 1.25 ** 2 * e0.T_m2c[:3, 3], rtol=1e-5)
    np.testing.assert_allclose(e1.T_m2c[:3, :3], e0.T_m2c[:3, :3], atol=1e-5)
  assert posed > 0 and scores['num_refine_kept'] == 0 == plain_scores['num_refine_kept']
  errors = [json.loads(line) for line in open(scores['errors_file'])]
  assert sum(record.get('refined') == 'refined' for record in errors) == posed


def test_a_refiner_file_of_another_layout_is_one_line_naming_it(tmp_path, config):
  path = _write_refiner(config, IDENTITY_UPDATE, tmp_path / 'wide.msgpack', width=16)
  config = config.copy_and_resolve_references()
  config.test.refiner = path
  with pytest.raises(ValueError, match=r'wide\.json: the params are of a refiner with width=16, '
                                       r'config\.refiner\.width is 8'):
    load_refiner(config)

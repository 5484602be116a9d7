"""test.box_translation and test.mask_choice (evaluate/silhouettes.py): a view's rotated crop mask is the
silhouette of the pose it implies; the hypothesis chosen for a query that is a bank view is that view, in its
pose; a detection without a mask keeps the PnP pose and is counted; the box's translation replaces PnP's."""
import numpy as np
import pytest

from mixri_jax.datasets import references
from mixri_jax.config import check_values, load_config
from mixri_jax.datasets.engine import synthetic
from mixri_jax.evaluate import baseline, methods, onboarding, silhouettes
from mixri_jax.evaluate.detections import Detection
from mixri_jax.evaluate.onboarding import reference_crop
from mixri_jax.geometry.crops import QueryCrop


@pytest.fixture(scope='module')
def obj():
  config = load_config('configs/tiny.py')
  mesh = synthetic.generated_meshes(0, synthetic.object_ids('test', 1), texture_size=16)
  mesh = next(iter(mesh.values()))
  return onboarding.prepare(1, mesh, references.render_bank(mesh, size=config.image_size), config)


def _config(**test):
  return load_config('configs/tiny.py', {f'test.{k}': v for k, v in test.items()})


@pytest.mark.parametrize('angle_deg', [0, 90, 150])
def test_a_rotated_view_mask_is_the_silhouette_of_the_pose_it_implies(obj, angle_deg):
  config = _config(inplane_steps=12)
  view = int(obj.fps.views[1])
  crop = reference_crop(obj.bank, view, config)
  angle = np.radians(angle_deg)
  T = baseline.pose_from_reference(np.asarray(obj.bank.T_m2c[view], np.float64), crop.K_crop, crop.K_crop, angle,
                                   config.image_size)
  rendered = silhouettes.rendered_silhouette(obj.mesh, T, crop, config.image_size)
  template = silhouettes.view_templates(obj, [view], config)[0, round(angle_deg / 30)]
  assert silhouettes.iou(rendered, template) > 0.85
  other = silhouettes.view_templates(obj, [view], config)[0, (round(angle_deg / 30) + 3) % 12]
  assert silhouettes.iou(rendered, other) < silhouettes.iou(rendered, template)


def test_mask_choice_finds_the_view_a_query_shows_and_keeps_pnp_without_a_mask(obj):
  config = _config(mask_choice=True, retrieval_among='bank', inplane_steps=12)
  view = int(obj.fps.views[2])
  query = reference_crop(obj.bank, view, config)
  wrong = np.asarray(obj.bank.T_m2c[(view + 40) % len(obj.bank)], np.float64)
  choice = silhouettes.choose(obj, wrong, query, obj.fps, np.zeros(3), config)
  assert choice.source.startswith(f'view {view} at 0 deg') and choice.iou > 0.99
  np.testing.assert_allclose(choice.T_m2c, obj.bank.T_m2c[view], atol=1e-5)
  unmasked = QueryCrop(query.rgb, query.K_crop, query.M, None)
  kept = silhouettes.choose(obj, wrong, unmasked, obj.fps, np.zeros(3), config)
  assert kept.source == 'no mask' and kept.T_m2c is wrong


def test_box_translation_keeps_the_rotation_and_takes_the_box_translation(obj):
  config = _config(box_translation=True)
  query = reference_crop(obj.bank, int(obj.fps.views[0]), config)
  T = np.asarray(obj.bank.T_m2c[5], np.float64).copy()
  t_box = methods.box_translation(obj, obj.fps, query, config)
  choice = silhouettes.choose(obj, T, query, obj.fps, t_box, config)
  np.testing.assert_array_equal(choice.T_m2c[:3, :3], T[:3, :3])
  np.testing.assert_array_equal(choice.T_m2c[:3, 3], t_box)


def test_agreeing_poses_scores_by_the_silhouette_and_records_the_choice(obj):
  config = _config(mask_choice=True, retrieval_among='bank', inplane_steps=12)
  view = int(obj.fps.views[2])
  query = reference_crop(obj.bank, view, config)
  d = Detection(0, 0, 1, (0, 0, 10, 10), 0.5)
  estimate = methods.Estimate(np.asarray(obj.bank.T_m2c[(view + 40) % 162], np.float64), 0.4, obj.fps)
  [chosen] = methods.agreeing_poses({1: obj}, [d], [query], [obj.fps], [estimate], config)
  assert chosen.choice.startswith(f'view {view}') and chosen.score == pytest.approx(0.5, abs=0.01)


def test_silhouette_refinement_recovers_a_perturbed_pose_from_the_mask(obj):
  config = _config(inplane_steps=12)
  view = int(obj.fps.views[3])
  query = reference_crop(obj.bank, view, config)
  truth = np.asarray(obj.bank.T_m2c[view], np.float64)
  start = silhouettes._moved(silhouettes._moved(truth, 1, 0.25, query.K_crop), 4, 3.0, query.K_crop)
  before = silhouettes.iou(silhouettes.downsample(query.mask, config.image_size // silhouettes.MASK_GRID),
                           silhouettes.rendered_silhouette(obj.mesh, start, query, config.image_size))
  refined, after = silhouettes.refine_to_mask(obj.mesh, start, query, 12, config.image_size)
  assert after > before + 0.1 and after > 0.9
  assert np.linalg.norm(refined[:3, 3] - truth[:3, 3]) < np.linalg.norm(start[:3, 3] - truth[:3, 3])


def test_silhouette_refinement_needs_the_mask_choice():
  with pytest.raises(ValueError, match='test.silhouette_refine .* test.mask_choice=True'):
    check_values(_config(silhouette_refine=3))
  check_values(_config(silhouette_refine=3, mask_choice=True))


def test_a_mask_that_disagrees_with_its_box_falls_back_to_pnp_and_is_counted_as_without_a_mask(obj):
  from mixri_jax.geometry.crops import crop_query
  config = _config(mask_choice=True, silhouette_refine=2, inplane_steps=4)
  image = np.full((120, 160, 3), 100, np.uint8)
  mask = np.zeros((120, 160), bool)
  mask[5:20, 5:20] = True  # the detection's mask, wholly outside its box
  K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
  crop = crop_query(image, K, (90, 60, 40, 40), mask, config.image_size, 1.0, True)
  T = np.asarray(obj.bank.T_m2c[3], np.float64)
  kept = silhouettes.choose(obj, T, crop, obj.fps, np.zeros(3), config)
  assert kept.source == 'no mask' and kept.T_m2c is T and kept.iou is None

"""Training the refiner (mixri_jax/train/refiner.py): MegaPose's disentangled loss against poses worked out by
hand, the draws a pure function of the step, an exact resume, and the exported params refining in an
evaluation's refiner."""
import jax
import numpy as np
import pytest

from mixri_jax.config import load_config
from mixri_jax.datasets.engine import scenes, synthetic
from mixri_jax.evaluate.refining import load_refiner
from mixri_jax.geometry import rotations
from mixri_jax.refine import params as refiner_params
from mixri_jax.train import refiner as refiner_training

pytestmark = pytest.mark.usefixtures('fast_compiles')
K_CROP = np.array([[[100.0, 0.0, 31.5], [0.0, 110.0, 23.5], [0.0, 0.0, 1.0]]])


def _exact_update(T_in, T_gt, K):
  """The 9 outputs that take T_in to T_gt about T_in's origin (refine/update.py inverted)."""
  dR = T_gt[:3, :3] @ T_in[:3, :3].T
  t_in, t_gt = T_in[:3, 3], T_gt[:3, 3]
  v = [K[0, 0] * (t_gt[0] / t_gt[2] - t_in[0] / t_in[2]), K[1, 1] * (t_gt[1] / t_gt[2] - t_in[1] / t_in[2]),
       t_gt[2] / t_in[2]]
  return np.concatenate([dR[:, 0], dR[:, 1], v])


def test_disentangled_loss_is_zero_at_the_exact_update_and_isolates_each_part():
  points = np.random.default_rng(0).normal(0, 0.03, (1, 64, 3))
  T_gt = rotations.make_pose(rotations.axis_angle_to_matrix(np.array([0.2, 0.1, -0.3])), np.array([0.05, -0.02, 0.6]))
  T_in = rotations.make_pose(rotations.axis_angle_to_matrix(np.array([0.4, -0.1, -0.2])), np.array([0.07, 0.0, 0.7]))
  exact = _exact_update(T_in, T_gt, K_CROP[0])

  def loss(outputs):
    return float(refiner_training.disentangled_loss(np.asarray([outputs], np.float32), K_CROP.astype(np.float32),
                                                    T_in[None].astype(np.float32), T_gt[None].astype(np.float32),
                                                    points.astype(np.float32)))
  assert loss(exact) < 1e-6
  # A depth ratio 10% off: only the depth term, which moves every point by 10% of the true depth.
  off = exact.copy()
  off[8] *= 1.1
  z_term = np.mean(np.abs(points[0] @ T_gt[:3, :3].T + T_gt[:3, 3] * 1.1 - (points[0] @ T_gt[:3, :3].T + T_gt[:3, 3])))
  assert loss(off) == pytest.approx(z_term, rel=1e-4)
  # 10 crop pixels off in x: only the image-position term, x moved by 10 / fx at the true depth.
  off = exact.copy()
  off[6] += 10.0
  assert loss(off) == pytest.approx(10.0 / K_CROP[0, 0, 0] * T_gt[2, 3] / 3, rel=1e-4)


@pytest.fixture(scope='module')
def source(tmp_path_factory):
  """A MegaPose-GSO training set: 2 objects, 4 images of 120 x 90."""
  meshes = synthetic.generated_meshes(0, synthetic.object_ids('train', 2), texture_size=16)
  config = scenes.SceneConfig(height=90, width=120, objects=(2, 2), texture_size=16)
  return synthetic.write_training_set(str(tmp_path_factory.mktemp('refiner') / 'source'), meshes, 4, 0, 'train',
                                      config, 2, progress=False)


def _config(source, steps):
  return load_config('configs/tiny.py', {'refiner_train.dataset_dir': source, 'refiner_train.steps': steps,
                                         'refiner_train.batch_size': 2, 'refiner_train.checkpoint_every': 2,
                                         'refiner_train.iterations': 2, 'refiner_train.iterations_warmup': 2,
                                         'refiner_train.warmup_steps': 1})


def test_draws_are_a_function_of_the_step_and_perturb_as_megapose(source):
  samples = refiner_training.Samples(source, _config(source, 4), progress=False)
  first, again = samples.draw(3), samples.draw(3)
  for a, b in zip(first, again):
    np.testing.assert_array_equal(a[4], b[4])
  assert any(not np.array_equal(a[4], b[4]) for a, b in zip(samples.draw(3), samples.draw(4)))
  offsets = np.stack([T_init[:3, 3] - T_gt[:3, 3] for step in range(40) for *_, T_gt, T_init in samples.draw(step)])
  assert 0.025 < offsets[:, 2].std() < 0.075 and offsets[:, 0].std() < 0.02  # (1, 1, 5) cm


def test_iterations_grow_from_one():
  config = load_config('configs/tiny.py', {'refiner_train.iterations': 3, 'refiner_train.iterations_warmup': 30})
  assert [refiner_training.iterations_at(s, config) for s in (0, 9, 10, 20, 29, 30, 99)] == [1, 1, 2, 3, 3, 3, 3]


@pytest.mark.slow  # trains the refiner three times
def test_a_resumed_run_ends_where_an_uninterrupted_one_does(source, tmp_path):
  straight = refiner_training.train(_config(source, 4), str(tmp_path / 'straight'), source, progress=False)
  refiner_training.train(_config(source, 2), str(tmp_path / 'cut'), source, progress=False)
  resumed = refiner_training.train(_config(source, 4), str(tmp_path / 'cut'), source, progress=False)
  assert int(resumed.step) == int(straight.step) == 4
  for a, b in zip(jax.tree.leaves(straight.params), jax.tree.leaves(resumed.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # The export is a params file test.refiner takes under the same layout.
  config = _config(source, 4)
  config.test.refiner = str(tmp_path / 'straight' / 'refiner.msgpack')
  loaded = refiner_params.load(config.test.refiner, config.refiner)
  for a, b in zip(jax.tree.leaves(straight.params), jax.tree.leaves(loaded)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  shared = {}
  assert load_refiner(config, shared) is not None
  # test.refiner may name the run's folder instead: its refiner.msgpack, the refiner loaded from that file.
  folder = config.copy_and_resolve_references()
  folder.test.refiner = str(tmp_path / 'straight')
  assert load_refiner(folder, shared) is shared[next(iter(shared))] and len(shared) == 1
  folder.test.refiner = str(tmp_path / 'cut' / 'checkpoints')  # a folder, but no refiner run's
  with pytest.raises(FileNotFoundError, match='refiner.msgpack: test.refiner names a refiner run without'):
    load_refiner(folder)
  # train_refiner.py --export writes the newest checkpoint as the same file; a workdir without one is refused.
  exported = str(tmp_path / 'exported.msgpack')
  refiner_training.export_newest(_config(source, 4), str(tmp_path / 'straight'), exported)
  with open(exported, 'rb') as f, open(config.test.refiner, 'rb') as g:
    assert f.read() == g.read()
  with pytest.raises(ValueError, match='no checkpoint to export'):
    refiner_training.export_newest(_config(source, 4), str(tmp_path / 'empty'), exported)


def test_a_fresh_refiner_starts_near_the_identity_update():
  from mixri_jax.refine.network import Refiner, input_channels
  config = load_config('configs/tiny.py')
  state = refiner_training.initial_state(config, refiner_training.make_optimizer(config))
  height, width = config.refiner.input_size
  inputs = np.random.default_rng(0).uniform(0, 1, (2, height, width, input_channels(config.refiner)))
  outputs = Refiner(config.refiner).apply(state.params, inputs.astype(np.float32))
  np.testing.assert_allclose(outputs, np.tile(refiner_training.IDENTITY_UPDATE, (2, 1)), atol=0.05)
  assert np.abs(np.asarray(outputs) - refiner_training.IDENTITY_UPDATE).max() > 0  # the head's weights are not zero


FIT, FIT_STEPS = 2, 100


def test_the_training_step_fits_one_fixed_batch(source):
  """The step of train_refiner.py, on the same 2 draws every step at one iteration: the loss falls at least
  FIT-fold in FIT_STEPS steps. Over seeds 0-3 it fell 4.3- to 14.7-fold (AMD EPYC, 2 cores): the bound is 2.1
  times below the worst seed; a step that dropped its gradients, a wrong sign or a frozen network stays near
  1-fold."""
  config = _config(source, FIT_STEPS)
  config.refiner_train.warmup_steps = 5
  losses = refiner_training.fixed_batch_losses(config, source, FIT_STEPS, progress=False)
  assert np.mean(losses[-5:]) <= losses[0] / FIT, losses[::10]

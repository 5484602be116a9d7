"""eval.py end to end on a small synthetic BOP set with an untrained tiny network: MixRI (restored from a
checkpoint), MixRI+ (retrieved references), the retrieval baseline and MixRI with test.pose_fallback run, write
CSVs that the BOP reader loads, and print AR; bad input stops with one line naming the file; the test-time N
and soft-argmax window (test.num_points, test.softargmax_radius) reach the references and the predictions."""
import json
import os
import shutil
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval_bop_dataset import small_bop_dataset
from random_batch import random_batch
from mixri_jax.bop import csv_io
from mixri_jax.config import load_config
from mixri_jax.evaluate import methods
from mixri_jax.evaluate.network import Network, init_params, restore_params
from mixri_jax.evaluate.onboarding import onboard
from mixri_jax.evaluate.run import evaluate, format_scores
from mixri_jax.model import MixRI
from mixri_jax.model.grid import cells_to_pixels, soft_argmax
from mixri_jax.train import checkpoints
from mixri_jax.train.state import TrainState
from mixri_jax.run_store import RunStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ONE_BATCH_SIZE = {'test.batch_sizes': (4,)}  # one compiled shape per function keeps the module fast


# Slow: eval.py end to end, compiling the network for every method; compile-bound (tests/conftest.py).
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures('fast_compiles')]


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  return small_bop_dataset(tmp_path_factory)


@pytest.fixture(scope='module')
def params():
  config = load_config('configs/tiny.py')
  return init_params(config)


@pytest.fixture(scope='module')
def workdir(tmp_path_factory, params):
  """A training directory whose only checkpoint (step 7) holds the untrained params."""
  path = str(tmp_path_factory.mktemp('run'))
  manager = checkpoints.make_manager(RunStore(path), keep=1)
  checkpoints.save(manager, TrainState(jnp.int32(7), params, ()))
  manager.wait_until_finished()
  manager.close()
  return path


@pytest.fixture(scope='module')
def network(params):
  """One network shared by the MixRI+ and baseline tests: compiled once."""
  return Network(load_config('configs/tiny.py', ONE_BATCH_SIZE), params)


def _check_csv(path, scores):
  estimates = csv_io.read_results(path)
  assert len(estimates.score) == scores['num_detections'] - scores['num_failed']
  assert 0.0 <= scores['AR'] <= 1.0


def test_network_from_checkpoint_writes_csv_scores_and_pictures(dataset, workdir, tmp_path, capsys):
  config = load_config('configs/tiny.py', ONE_BATCH_SIZE)
  output = str(tmp_path / 'mixritiny_synth-test.csv')
  scores = evaluate(config, workdir, dataset, 'gt', output, vis_dir=str(tmp_path / 'vis'), progress=False)
  assert scores['checkpoint_step'] == 7 and scores['num_detections'] > 0
  _check_csv(output, scores)
  pictures = os.listdir(tmp_path / 'vis')
  assert len(pictures) == min(config.test.vis_count, scores['num_detections'])
  assert all(p.endswith('.png') and os.path.getsize(tmp_path / 'vis' / p) > 0 for p in pictures)
  print(format_scores(scores))
  printed = capsys.readouterr().out.strip().splitlines()
  assert printed[0].startswith('AR ') and json.loads(printed[-1])['AR'] == scores['AR']


def test_mixri_plus_retrieves_four_references_per_query(dataset, network, tmp_path, monkeypatch):
  config = load_config('configs/mixri_plus.py:tiny', ONE_BATCH_SIZE)
  output = str(tmp_path / 'mixriplus_synth-test.csv')
  chosen, fed = [], []
  select = methods.select_references

  def recording_select(*args):
    references = select(*args)
    chosen.extend(references)
    return references
  monkeypatch.setattr(methods, 'select_references', recording_select)
  recording = types.SimpleNamespace(encode=network.encode, predict=_Recorder(network.predict, fed))
  scores = evaluate(config, '', dataset, os.path.join(dataset, 'detections_cnos.json'), output,
                    network=recording, progress=False)
  _check_csv(output, scores)
  # Every query (detection) got its own references: the retrieved bank view and its 3 nearest neighbours.
  assert len(chosen) == scores['num_detections'] > 0
  assert all(len(r.views) == 4 and len(set(r.views.tolist())) == 4 for r in chosen)
  assert len({tuple(r.views.tolist()) for r in chosen}) > 1  # retrieved per query, not one set per object
  # ... and the network saw exactly those four per query.
  assert sum(refs.shape[0] for refs in fed) == scores['num_detections']
  assert all(refs.shape[1] == 4 for refs in fed)


class _Recorder:
  """A Network.predict that records the references [B, S, R, R, 3] of each call."""

  def __init__(self, predict, calls):
    self.predict, self.calls, self.prepare = predict, calls, predict.prepare

  def submit(self, query, refs, ref_uv, ref_occ):
    self.calls.append(refs)
    return self.predict.submit(query, refs, ref_uv, ref_occ)

  def __call__(self, query, refs, ref_uv, ref_occ):
    return self.submit(query, refs, ref_uv, ref_occ)()


def test_retrieval_baseline_poses_every_detection(dataset, network, tmp_path):
  config = load_config('configs/baseline_retrieval.py:tiny', ONE_BATCH_SIZE)
  output = str(tmp_path / 'retrieval_synth-test.csv')
  scores = evaluate(config, '', dataset, 'gt', output, network=network, progress=False)
  assert scores['num_failed'] == 0
  _check_csv(output, scores)


def test_no_checkpoint_is_a_clear_error(dataset, tmp_path):
  with pytest.raises(FileNotFoundError, match='no checkpoint'):
    evaluate(load_config('configs/tiny.py'), str(tmp_path), dataset, 'gt', str(tmp_path / 'm_synth-test.csv'))


def test_checkpoint_of_another_model_is_a_clear_error(workdir):
  config = load_config('configs/tiny.py', {'model.dim': 16})
  with pytest.raises(ValueError, match='do not fit config.model'):
    restore_params(config, workdir)


def test_missing_model_is_left_out_and_strict_stops_eval_py_with_one_line_naming_it(dataset, tmp_path):
  broken = str(tmp_path / 'synth')
  shutil.copytree(dataset, broken, ignore=shutil.ignore_patterns('mixri_banks'))
  missing = os.path.join(broken, 'models', 'obj_200001.ply')
  os.remove(missing)
  result = subprocess.run(
      [sys.executable, 'eval.py', '--config', 'configs/paper.py', '--config.test.method=oracle', '--workdir', '',
       '--dataset_dir', broken, '--output', str(tmp_path / 'oracle_synth-test.csv'), '--strict'],
      cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert result.returncode != 0
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('eval.py: ') and '--strict' in last and missing in last


def test_eval_num_points_sets_the_correspondences_of_every_reference_set(dataset):
  obj_id = min(int(name[4:10]) for name in os.listdir(os.path.join(dataset, 'models')) if name.endswith('.ply'))
  train_n = load_config('configs/tiny.py').data.num_points
  for test_n, expected in ((0, train_n), (train_n + 9, train_n + 9)):
    obj = onboard(obj_id, dataset, load_config('configs/tiny.py', {'test.num_points': test_n}))
    assert obj.fps.points.shape == (expected, 3) and obj.fps.uv.shape[1:] == (expected, 2)


def test_eval_softargmax_radius_sets_the_window_of_the_predicted_locations(params):
  config = load_config('configs/tiny.py', {'test.softargmax_radius': 1.0, 'test.batch_sizes': (2,)})
  batch = random_batch(config)
  inputs = [batch[k] for k in ('query', 'refs', 'ref_uv', 'ref_occ')]
  outputs = jax.jit(MixRI(config.model).apply)({'params': params}, *inputs)
  uv = Network(config, params).predict(*inputs)['uv']
  argmax = soft_argmax(outputs['heatmap'], config.model.softargmax_temperature, 1.0)  # radius 1: the argmax cell
  np.testing.assert_allclose(uv, cells_to_pixels(argmax, 8), atol=1e-4)
  assert np.abs(uv - outputs['uv']).max() > 0.5  # the model's own radius (5) averages a wider window


def test_the_pose_fallback_gives_every_detection_a_pose(dataset, network, tmp_path):
  """test.pose_fallback='retrieval' through the whole evaluation: the bank's descriptors are onboarded and each
  refused (or missing) PnP pose of the untrained network is replaced by a retrieval pose, so none is left
  without one."""
  config = load_config('configs/tiny.py', {**ONE_BATCH_SIZE, 'test.pose_fallback': 'retrieval',
                                           'test.fallback_min_inlier_ratio': 1.0})
  output = str(tmp_path / 'mixri_synth-test.csv')
  scores = evaluate(config, '', dataset, 'gt', output, network=network, progress=False)
  assert scores['num_failed'] == 0
  _check_csv(output, scores)

"""Sweeps (`eval.py --sweep FIELD=V1,V2`): one process evaluates each setting with what they share computed
once, each setting's CSV equals the one a separate evaluation writes, a summary lists them, and a field or value
that does not fit the config is one error naming it before any work."""
import csv
import os

import numpy as np
import pytest

from eval_bop_dataset import small_bop_dataset
from mixri_jax.bop import csv_io
from mixri_jax.config import load_config
from mixri_jax.evaluate import sweep as sweep_lib
from mixri_jax.evaluate.run import evaluate

RANDOM = {'test.random_init': True, 'test.batch_sizes': (4,)}
pytestmark = pytest.mark.usefixtures('fast_compiles')


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
  return small_bop_dataset(tmp_path_factory)


def test_a_sweep_shares_the_network_and_each_csv_equals_a_separate_evaluation(dataset, tmp_path):
  config = load_config('configs/tiny.py', RANDOM)
  settings = sweep_lib.parse_sweeps(config, ['test.ransac_reproj_px=8,2', 'test.min_points=5'])
  assert settings == [{'test.ransac_reproj_px': 8.0, 'test.min_points': 5},
                      {'test.ransac_reproj_px': 2.0, 'test.min_points': 5}]
  detections = os.path.join(dataset, 'detections_cnos.json')
  output = str(tmp_path / 'sweep' / 'mixri_synth-test.csv')
  shared = {}
  rows = sweep_lib.sweep(config, str(tmp_path / 'none'), dataset, detections, output, settings, progress=False,
                         shared=shared)
  assert [r['setting'] for r in rows] == ['test.ransac_reproj_px=8.0,test.min_points=5',
                                          'test.ransac_reproj_px=2.0,test.min_points=5']
  # One network (same model and batch sizes) and one check of the inputs served both settings.
  assert sum(key[0] == 'network' for key in shared) == 1 and sum(key[0] == 'inputs' for key in shared) == 1
  with open(sweep_lib.summary_path(output)) as f:
    summary = list(csv.DictReader(f))
  assert [float(r['AR']) for r in summary] == [r['AR'] for r in rows]
  for overrides, row in zip(settings, rows):
    alone = str(tmp_path / setting_folder(overrides) / 'mixri_synth-test.csv')
    scores = evaluate(load_config('configs/tiny.py', {**RANDOM, **overrides}), str(tmp_path / 'none'), dataset,
                      detections, alone, progress=False)
    assert row['AR'] == scores['AR'] and row['csv'] == sweep_lib.setting_output(output, overrides)
    a, b = csv_io.read_results(row['csv']), csv_io.read_results(alone)
    np.testing.assert_array_equal(a.T_m2c, b.T_m2c)
    np.testing.assert_array_equal(a.score, b.score)
  # The threshold changes the inliers: the two settings are not one evaluation written twice.
  first, second = (csv_io.read_results(r['csv']) for r in rows)
  assert len(first.score) != len(second.score) or not np.array_equal(first.score, second.score)


def setting_folder(overrides):
  return 'alone_' + '_'.join(str(v) for v in overrides.values())


@pytest.mark.parametrize('spec, message', [
    ('test.nope=1,2', "'test.nope' is not a config field"),
    ('test.num_refs=4,x', "test.num_refs='x' is not of type int"),
    ('test.batch_sizes=1,2', 'only int, float, str and bool fields sweep'),
    ('test.num_refs', 'is not FIELD=VALUE1,VALUE2'),
])
def test_a_sweep_that_does_not_fit_the_config_is_refused_naming_it(spec, message):
  with pytest.raises(ValueError, match=message):
    sweep_lib.parse_sweeps(load_config('configs/tiny.py'), [spec])


def test_a_setting_the_evaluation_refuses_stops_the_sweep_before_any_work(dataset, tmp_path):
  config = load_config('configs/tiny.py', RANDOM)
  settings = sweep_lib.parse_sweeps(config, ['test.method=network,nomethod'])
  with pytest.raises(ValueError, match=r"--sweep test.method=nomethod: config.test.method: 'nomethod' is not one of"):
    sweep_lib.sweep(config, '', dataset, 'gt', str(tmp_path / 'm_synth-test.csv'), settings, progress=False)
  assert not os.path.exists(tmp_path / 'test.method=network')


def test_a_second_run_with_other_weights_compiles_nothing_and_uses_them(dataset, tmp_path):
  import jax
  from mixri_jax.evaluate.network import init_params
  from mixri_jax.evaluate.run import BopEvaluator
  config = load_config('configs/tiny.py', {'test.batch_sizes': (1, 4), 'test.cache_reference_features': True})
  first = init_params(config)
  second = jax.tree.map(lambda x: x * 1.5, first)
  compiles = []
  counting = [False]

  def listener(event, duration, **kwargs):
    if counting[0] and event == '/jax/core/compile/backend_compile_duration':
      compiles.append(duration)
  jax.monitoring.register_event_duration_secs_listener(listener)
  evaluator = BopEvaluator(config, dataset, os.path.join(dataset, 'detections_cnos.json'), progress=False)
  estimates_first, _ = evaluator.run(first, str(tmp_path / 'a' / 'mixri_synth-test.csv'))
  counting[0] = True
  estimates_second, _ = evaluator.run(second, str(tmp_path / 'b' / 'mixri_synth-test.csv'))
  counting[0] = False
  assert compiles == []  # every batch shape was compiled by the first run
  # ... and the second run used its own weights: the predicted matches differ.
  assert any(not np.allclose(a.uv, b.uv) for (_, a), (_, b) in zip(estimates_first, estimates_second))


def test_a_setting_whose_checkpoint_is_missing_stops_the_sweep_before_any_evaluation(dataset, tmp_path):
  # The oracle needs no weights and comes first: the network setting's missing step is found before it runs.
  config = load_config('configs/tiny.py', {'test.batch_sizes': (4,)})
  settings = sweep_lib.parse_sweeps(config, ['test.method=oracle,network'])
  output = str(tmp_path / 'm_synth-test.csv')
  with pytest.raises(FileNotFoundError, match=r'--sweep test.method=network: .*no checkpoint of step 7'):
    sweep_lib.sweep(config, str(tmp_path / 'run'), dataset, 'gt', output, settings, checkpoint=7, progress=False)
  assert not os.path.exists(tmp_path / 'test.method=oracle')
  assert not os.path.exists(sweep_lib.summary_path(output))


def test_the_summary_is_written_after_every_setting(dataset, tmp_path, monkeypatch):
  config = load_config('configs/tiny.py', RANDOM)
  settings = sweep_lib.parse_sweeps(config, ['test.method=oracle,network'])
  output = str(tmp_path / 'm_synth-test.csv')
  real_run = sweep_lib.BopEvaluator.run

  def run(self, params, path, **kwargs):
    if self.config.test.method == 'network':
      raise KeyboardInterrupt  # the sweep is cut short in its second setting
    return real_run(self, params, path, **kwargs)
  monkeypatch.setattr(sweep_lib.BopEvaluator, 'run', run)
  with pytest.raises(KeyboardInterrupt):
    sweep_lib.sweep(config, '', dataset, 'gt', output, settings, progress=False)
  with open(sweep_lib.summary_path(output)) as f:
    rows = list(csv.DictReader(f))
  assert [row['setting'] for row in rows] == ['test.method=oracle'] and rows[0]['AR']


def test_the_harness_reports_a_failed_setting_and_goes_on_or_stops_at_it(dataset, tmp_path, monkeypatch):
  """evaluate_settings, which sweeps, the demo and the accuracy scripts run: a setting that fails as a whole is
  its result's error and the next runs (keep_going), or the error itself (keep_going=False: the demo)."""
  config = load_config('configs/tiny.py', {**RANDOM, 'test.method': 'oracle'})
  real_run = sweep_lib.BopEvaluator.run

  def run(self, params, path, **kwargs):
    if 'broken' in path:
      raise ValueError(f'{path}: nothing could be evaluated')
    return real_run(self, params, path, **kwargs)
  monkeypatch.setattr(sweep_lib.BopEvaluator, 'run', run)
  settings = [sweep_lib.Setting(name, config, str(tmp_path / name / 'oracle_synth-test.csv'))
              for name in ('broken', 'fine')]
  done = list(sweep_lib.evaluate_settings(settings, dataset, 'gt', progress=False))
  assert [d.setting.name for d in done] == ['broken', 'fine']
  assert 'nothing could be evaluated' in done[0].error and done[0].scores is None
  assert done[1].error is None and done[1].scores['AR'] > 0.5 and len(done[1].estimates) > 0
  assert sweep_lib.summary_row(done[0])['error'] == done[0].error and sweep_lib.summary_row(done[1])['AR'] > 0.5
  with pytest.raises(ValueError, match='nothing could be evaluated'):
    list(sweep_lib.evaluate_settings(settings, dataset, 'gt', progress=False, keep_going=False))

"""Which checkpoint an evaluation reads: --step N picks one; by default the newest readable one, an unreadable or
damaged newest one falling back to the one before it with a warning, as a resuming run does; the trainer's
checksums are verified and nothing in the workdir is moved or removed."""
import gc
import json
import logging
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from corrupt import flip_a_byte_of_every_file, flip_a_byte_of_the_largest_file
from eval_bop_dataset import small_bop_dataset
from mixri_jax import checkpoint_format, user_errors
from mixri_jax.config import load_config
from mixri_jax.evaluate.network import init_params, load_params, restore_params
from mixri_jax.model import MixRI
from mixri_jax.train import checkpoints
from mixri_jax.train.state import TrainState
from mixri_jax.run_store import RunStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = [pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning'),
              pytest.mark.usefixtures('fast_compiles')]


@pytest.fixture(scope='module')
def config():
  return load_config('configs/tiny.py')


def _params(config, step):
  """Distinct params per step: the initialisation scaled by the step."""
  return jax.tree.map(lambda x: x * (1.0 + step), init_params(config))


def _workdir(path, config, steps=(3, 7)):
  manager = checkpoints.make_manager(RunStore(str(path)), keep=5)
  for step in steps:
    checkpoints.save(manager, TrainState(jnp.int32(step), _params(config, step), ()))
  manager.wait_until_finished()
  manager.close()
  return str(path)


def _same(a, b):
  return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_one_loader_takes_a_workdir_a_workdir_at_a_step_one_checkpoint_or_a_params_file(tmp_path, config):
  workdir = _workdir(tmp_path / 'run', config)
  one_checkpoint = os.path.join(workdir, 'checkpoints', '3')
  for source, step, expected in ((workdir, None, 7), (workdir, 3, 3), (one_checkpoint, None, 3)):
    params, got = load_params(source, config, step)
    assert got == expected and _same(params, _params(config, expected)), source
  path = str(tmp_path / 'exported.msgpack')
  checkpoint_format.write_params_file(path, checkpoint_format.params_bytes(_params(config, 3)), {})
  params, got = load_params(path, config)
  assert got is None and _same(params, _params(config, 3))
  with pytest.raises(ValueError, match='exported.msgpack: a params file has no steps'):
    load_params(path, config, 3)
  with pytest.raises(ValueError, match='a checkpoint of step 3, but step 7 was asked for'):
    load_params(os.path.join(workdir, 'checkpoints', '3'), config, 7)
  with pytest.raises(FileNotFoundError, match='nowhere.msgpack: no such params file'):
    load_params(str(tmp_path / 'nowhere.msgpack'), config)
  with pytest.raises(FileNotFoundError, match='nowhere/checkpoints: no checkpoint to evaluate'):
    load_params(str(tmp_path / 'nowhere'), config)


def test_the_newest_by_default_and_any_step_on_request(tmp_path, config):
  workdir = _workdir(tmp_path, config)
  params, step = restore_params(config, workdir)
  assert step == 7 and _same(params, _params(config, 7))
  params, step = restore_params(config, workdir, step=3)
  assert step == 3 and _same(params, _params(config, 3))
  with pytest.raises(FileNotFoundError, match=r'checkpoints: no checkpoint of step 5 \(steps there: \[3, 7\]\)'):
    restore_params(config, workdir, step=5)
  gc.collect()


def test_a_damaged_newest_checkpoint_falls_back_with_a_warning_and_stays_in_place(tmp_path, config, caplog):
  workdir = _workdir(tmp_path, config)
  newest = tmp_path / 'checkpoints' / '7'
  flip_a_byte_of_the_largest_file(newest)
  with caplog.at_level(logging.WARNING):
    params, step = restore_params(config, workdir)
  assert step == 3 and _same(params, _params(config, 3))
  assert f'{newest} cannot be read' in caplog.text and 'checksum' in caplog.text
  assert newest.is_dir()  # read-only: the trainer's directory is left as it was
  # Asked for by step, the damaged one is an error naming it.
  with pytest.raises(ValueError, match=f'{newest}: .* differ from the checksums'):
    restore_params(config, workdir, step=7)
  flip_a_byte_of_every_file(tmp_path / 'checkpoints' / '3')
  with pytest.raises(ValueError, match=r'no checkpoint can be read \(steps \[3, 7\]'):
    restore_params(config, workdir)
  gc.collect()


def test_a_truncated_newest_checkpoint_falls_back(tmp_path, config, caplog):
  workdir = _workdir(tmp_path, config)
  paths = [os.path.join(root, name) for root, _, names in os.walk(tmp_path / 'checkpoints' / '7') for name in names]
  largest = max(paths, key=os.path.getsize)
  with open(largest, 'r+b') as f:
    f.truncate(os.path.getsize(largest) // 3)
  with caplog.at_level(logging.WARNING):
    _, step = restore_params(config, workdir)
  assert step == 3 and 'cannot be read' in caplog.text
  gc.collect()


def test_a_step_asked_for_in_an_empty_or_damaged_checkpoint_folder_is_one_line(tmp_path, config):
  os.makedirs(tmp_path / 'empty' / 'checkpoints')
  with pytest.raises(FileNotFoundError, match=r'checkpoints: no checkpoint of step 3 \(steps there: none\)'):
    restore_params(config, str(tmp_path / 'empty'), step=3)
  workdir = _workdir(tmp_path / 'run', config)
  newest = tmp_path / 'run' / 'checkpoints' / '7'
  for root, _, names in os.walk(newest):  # every array file cut to nothing: tensorstore's own error inside
    for name in names:
      if os.path.getsize(os.path.join(root, name)) > 1000:
        open(os.path.join(root, name), 'wb').close()
  with pytest.raises(ValueError) as error:
    restore_params(config, workdir, step=7)
  assert str(error.value).startswith(f'{newest}: ') and '\n' not in str(error.value)
  assert user_errors.message(error.value) == str(error.value)  # eval.py prints it as its one line
  gc.collect()


@pytest.mark.slow  # eval.py in a subprocess
def test_eval_py_names_a_missing_step_in_one_line(tmp_path, tmp_path_factory, config):
  workdir = _workdir(tmp_path / 'run', config, steps=(3,))
  result = subprocess.run(
      [sys.executable, 'eval.py', '--config', 'configs/tiny.py', '--workdir', workdir, '--step', '9',
       '--dataset_dir', small_bop_dataset(tmp_path_factory), '--output', str(tmp_path / 'm_synth-test.csv')],
      cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert result.returncode != 0, result.stderr
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('eval.py: ') and 'no checkpoint of step 9 (steps there: [3])' in last


def test_a_step_sweep_evaluates_each_checkpoint_in_one_process(config, tmp_path, tmp_path_factory):
  from mixri_jax.evaluate import sweep as sweep_lib  # pylint: disable=import-outside-toplevel
  dataset = small_bop_dataset(tmp_path_factory)
  workdir = _workdir(tmp_path / 'run', config)
  settings = sweep_lib.parse_sweeps(config, ['step=3,7'])
  assert settings == [{'step': 3}, {'step': 7}]
  rows = sweep_lib.sweep(load_config('configs/tiny.py', {'test.batch_sizes': (4,)}), workdir, dataset,
                         os.path.join(dataset, 'detections_cnos.json'), str(tmp_path / 'out' / 'mixri_synth-test.csv'),
                         settings, progress=False)
  assert [row['checkpoint_step'] for row in rows] == [3, 7] and all('AR' in row for row in rows)
  with pytest.raises(ValueError, match='not of type int'):
    sweep_lib.parse_sweeps(config, ['step=last'])


def _recorded(workdir, config, **model):
  """Writes WORKDIR/config.json as the trainer does, its model section changed by `model` (None: left out)."""
  trained = load_config('configs/tiny.py', {f'model.{k}': v for k, v in model.items() if v is not None})
  recorded = json.loads(trained.to_json_best_effort())
  for name in (k for k, v in model.items() if v is None):
    del recorded['model'][name]
  with open(os.path.join(workdir, 'config.json'), 'w') as f:
    json.dump(recorded, f)


def test_params_run_only_under_the_model_config_they_were_trained_with(tmp_path, config, caplog):
  workdir = _workdir(tmp_path, config)
  _recorded(workdir, config, query_position_encoding=False)  # no param depends on it: shapes cannot tell
  with pytest.raises(ValueError, match='config.json: the params were trained with another config.model '
                     r'\(model.query_position_encoding=False there, True here\)') as error:
    restore_params(config, workdir)
  assert str(error.value).startswith(os.path.join(workdir, 'config.json')) and '\n' not in str(error.value)
  _recorded(workdir, config, kernels='xla', remat=True)  # how it is computed: free to differ, nothing said
  with caplog.at_level(logging.WARNING):
    assert restore_params(config, workdir)[1] == 7
  assert 'model.' not in caplog.text
  _recorded(workdir, config, softargmax_radius=1.0, query_position_encoding=None)  # a test-time choice; an older run
  with caplog.at_level(logging.WARNING):
    assert restore_params(config, workdir)[1] == 7
  assert f'model.softargmax_radius=1.0 there, {config.model.softargmax_radius!r} here' in caplog.text
  assert 'does not record model.query_position_encoding' in caplog.text


def test_a_run_evaluated_at_another_crop_size_than_it_was_trained_at_says_so(tmp_path, config, caplog):
  workdir = _workdir(tmp_path, config)
  _recorded(workdir, config)
  with caplog.at_level(logging.WARNING):
    assert restore_params(config, workdir)[1] == 7
  assert 'image_size' not in caplog.text
  larger = load_config('configs/tiny.py', {'image_size': 96})  # the same params run at any multiple of 8
  with caplog.at_level(logging.WARNING):
    assert restore_params(larger, workdir)[1] == 7
  assert (f'config.json: the params were trained at image_size {config.image_size}, config.image_size is 96 here'
          in caplog.text)


def test_an_untrained_network_at_test_time_is_step_0_of_a_run_with_the_same_seed():
  import optax
  from mixri_jax.train.state import init_train_state
  config = load_config('configs/tiny.py', {'seed': 3})
  model = MixRI(config.model)
  step0 = jax.jit(lambda rng: init_train_state(model, optax.sgd(0.1), config, rng))(jax.random.PRNGKey(config.seed))
  for a, b in zip(jax.tree.leaves(step0.params), jax.tree.leaves(init_params(config))):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)  # the same key; XLA's rounding

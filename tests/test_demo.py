"""The demo and its shipped params (mixri_jax/demo.py, mixri_jax/pretrained.py): params exported from a
checkpoint load back only into the model they fit, a damaged file is one line naming it; the demo evaluates
shipped params without training, says in one line when there are none and trains instead, and demos of
different models train in different workdirs."""
import glob
import json
import logging
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval_bop_dataset import small_bop_dataset
from mixri_jax import checkpoint_format, demo, pretrained
from mixri_jax.config import load_config
from mixri_jax.evaluate.network import init_params, load_params
from mixri_jax.refine import params as refiner_params
from mixri_jax.refine.network import init_variables
from mixri_jax.train import checkpoints
from mixri_jax.train.state import TrainState
from mixri_jax.run_store import RunStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, 'configs', 'tiny.py')

pytestmark = pytest.mark.usefixtures('fast_compiles')  # compile-bound (tests/conftest.py)


@pytest.fixture(scope='module')
def workdir(tmp_path_factory):
  """A training directory whose only checkpoint (step 7) holds the tiny model's initial params."""
  config = load_config(TINY)
  path = str(tmp_path_factory.mktemp('run'))
  manager = checkpoints.make_manager(RunStore(path), keep=1)
  checkpoints.save(manager, TrainState(jnp.int32(7), init_params(config), ()))
  manager.wait_until_finished()
  manager.close()
  with open(os.path.join(path, 'metrics.jsonl'), 'w') as f:
    f.write(json.dumps({'step': 6, 'val_loss': 1.5}) + '\n' + json.dumps({'step': 7, 'loss': 1.0}) + '\n')
  return path


@pytest.fixture(scope='module')
def exported(workdir, tmp_path_factory):
  out = str(tmp_path_factory.mktemp('pretrained') / 'tiny.msgpack')
  info = pretrained.export(workdir, load_config(TINY), out, 'configs/tiny.py', {'total_steps': 7})
  return out, info


def test_demo_names_change_only_with_what_a_resumed_run_may_not_change():
  assert demo.demo_name('configs/cpu.py', {}) == 'cpu'
  assert demo.demo_name('configs/tiny.py', {'train_minutes': 0.3, 'total_steps': 2, 'test.num_refs': 8,
                                            'data.synthetic_dir': '/x'}) == 'tiny'
  small, smaller = (demo.demo_name('configs/tiny.py', {'model.dim': d}) for d in (16, 8))
  assert small.startswith('tiny-') and smaller.startswith('tiny-') and small != smaller
  assert demo.demo_name('configs/paper.py:x', {}) == 'paper-x'


def test_exported_params_load_back_with_their_provenance(workdir, exported):
  out, info = exported
  with open(checkpoint_format.info_path(out)) as f:
    assert json.load(f) == info
  assert info['step'] == 7 and info['config'] == 'configs/tiny.py' and info['overrides'] == {'total_steps': 7}
  assert info['validation'] == {'step': 6, 'val_loss': 1.5}
  assert 'train.py --config configs/tiny.py' in info['train_command'] and info['params'] == 'tiny.msgpack'
  config = load_config(TINY)
  assert info['model'] == json.loads(config.model.to_json_best_effort())
  expected = init_params(config)
  assert info['num_params'] == sum(leaf.size for leaf in jax.tree.leaves(expected))
  loaded, step = load_params(out, config)
  assert step is None  # a params file has no step
  assert jax.tree.structure(loaded) == jax.tree.structure(expected)
  assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(expected)))


def test_params_loaded_at_another_crop_size_than_they_were_trained_at_say_so(exported, caplog):
  out, info = exported
  assert info['image_size'] == load_config(TINY).image_size
  with caplog.at_level(logging.WARNING):
    load_params(out, load_config(TINY))
  assert 'image_size' not in caplog.text
  with caplog.at_level(logging.WARNING):
    load_params(out, load_config(TINY, {'image_size': 96}))  # the network runs at any multiple of 8
  trained = info['image_size']
  assert f'tiny.json: the params were trained at image_size {trained}, config.image_size is 96' in caplog.text


def test_params_of_another_model_or_damaged_bytes_are_one_line_naming_the_file(exported, tmp_path):
  out, _ = exported
  with pytest.raises(ValueError, match=r'tiny.json: the params were trained with another config.model \(model.'
                     r'query_position_encoding=True there, False here\)'):  # shapes alone cannot tell
    load_params(out, load_config(TINY, {'model.query_position_encoding': False}))
  with pytest.raises(ValueError, match='trained with another config.model'):
    load_params(out, load_config(TINY, {'model.dim': 16}))
  alone = str(tmp_path / 'alone.msgpack')  # without the JSON beside it the params' shapes are checked
  shutil.copy(out, alone)
  with pytest.raises(ValueError, match='do not fit config.model') as error:
    load_params(alone, load_config(TINY, {'model.dim': 16}))
  assert str(error.value).startswith(alone + ': ') and '\n' not in str(error.value)
  damaged = str(tmp_path / 'tiny.msgpack')
  data = bytearray(open(out, 'rb').read())
  data[len(data) // 2] ^= 0xFF
  open(damaged, 'wb').write(bytes(data))
  open(checkpoint_format.info_path(damaged), 'w').write(open(checkpoint_format.info_path(out)).read())
  with pytest.raises(ValueError, match=f'^{damaged}: its sha256 differs'):
    load_params(damaged, load_config(TINY))
  os.remove(checkpoint_format.info_path(damaged))  # without its JSON: the bytes are still checked against the model
  open(damaged, 'wb').write(b'not msgpack')
  with pytest.raises(ValueError, match=f'^{damaged}: '):
    load_params(damaged, load_config(TINY))


def test_an_export_cut_short_never_leaves_params_without_their_json(workdir, tmp_path, monkeypatch):
  out = str(tmp_path / 'tiny.msgpack')
  real = checkpoint_format.atomic_write

  def full_disk_on(suffix):
    def write(path, content):
      if path.endswith(suffix):
        raise OSError(28, f'{path}: No space left on device')
      real(path, content)
    return write
  monkeypatch.setattr(checkpoint_format, 'atomic_write', full_disk_on('.json'))
  with pytest.raises(OSError):
    pretrained.export(workdir, load_config(TINY), out)
  assert os.listdir(tmp_path) == []
  monkeypatch.setattr(checkpoint_format, 'atomic_write', full_disk_on('.msgpack'))
  with pytest.raises(OSError):
    pretrained.export(workdir, load_config(TINY), out)
  assert os.listdir(tmp_path) == ['tiny.json']  # the provenance alone: nothing loads as params
  with pytest.raises(FileNotFoundError):
    load_params(out, load_config(TINY))


def test_export_without_a_checkpoint_names_the_directory(tmp_path):
  with pytest.raises(FileNotFoundError, match='checkpoints: no checkpoint'):
    pretrained.export(str(tmp_path), load_config(TINY), str(tmp_path / 'x.msgpack'))


def _tiny(data, **overrides):
  overrides = {'total_steps': 2, 'checkpoint_every': 2, 'validate_every': 2, 'data.synthetic_dir': str(data),
               'test.batch_sizes': (4,), 'test.vis_count': 1, **overrides}
  return load_config(TINY, overrides), overrides


@pytest.mark.slow  # trains the tiny config twice
@pytest.mark.usefixtures('fast_compiles')  # compile-bound: two tiny trainings and seven evaluations
def test_demo_trains_without_shipped_params_then_evaluates_them_and_another_model_has_its_own_workdir(
    tmp_path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  data, shipped = tmp_path / 'data', str(tmp_path / 'pretrained' / 'tiny.msgpack')
  config, overrides = _tiny(data)
  trained = demo.run(config, 'configs/tiny.py', overrides, workdir=None, params_path=shipped, progress=False)
  printed = capsys.readouterr().out
  assert printed.splitlines()[0] == (f'no shipped parameters found at {os.path.relpath(shipped)}: training '
                                     f'configs/tiny.py in {os.path.join("runs", "demo-tiny")} instead')
  assert os.path.isdir(tmp_path / 'runs' / 'demo-tiny' / 'checkpoints')
  assert 'trained in runs/demo-tiny (step 2)' in printed and [label for label, _ in trained] == [
      'MixRI', 'retrieval baseline', 'oracle correspondences']
  assert os.listdir(tmp_path / 'runs' / 'demo-tiny' / 'results' / 'vis-mixri')
  # ... and ends with an example folder for mixri_jax.predict and the command for it.
  assert os.path.isfile(tmp_path / 'runs' / 'demo-tiny' / 'example' / 'camera_data.json')
  assert printed.rstrip().splitlines()[-1] == ('Its poses and pictures: python -m mixri_jax.predict '
                                               f'{os.path.join("runs", "demo-tiny", "example")} --config '
                                               'configs/tiny.py --workdir runs/demo-tiny')

  # The exported checkpoint, dropped in place, is evaluated without training, to the same scores; a refiner
  # shipped for the config (pretrained/refiner-tiny.msgpack) adds the refined row.
  pretrained.export('runs/demo-tiny', config, shipped, 'configs/tiny.py', overrides)
  monkeypatch.setattr(pretrained, 'DIRECTORY', str(tmp_path / 'pretrained'))
  refiner_params.save(str(tmp_path / 'pretrained' / 'refiner-tiny.msgpack'), init_variables(config.refiner),
                      {'refiner': refiner_params.refiner_fields(config.refiner)})
  config, _ = _tiny(data)
  steps = sorted(os.listdir(tmp_path / 'runs' / 'demo-tiny' / 'checkpoints'))
  shipped_rows = demo.run(config, 'configs/tiny.py', overrides, params_path=shipped, out=str(tmp_path / 'shipped'),
                          progress=False)
  printed = capsys.readouterr().out
  assert 'no shipped parameters' not in printed and 'params: pretrained/tiny.msgpack (step 2' in printed
  assert sorted(os.listdir(tmp_path / 'runs' / 'demo-tiny' / 'checkpoints')) == steps
  assert [s['AR'] for _, s in shipped_rows[:3]] == [s['AR'] for _, s in trained]
  refined_label = f'MixRI + refiner ({config.test.refiner_iterations} it.)'
  assert [label for label, _ in shipped_rows][3:] == [refined_label]
  assert 0 <= shipped_rows[3][1]['AR'] <= 1 and any(line.startswith(refined_label) for line in printed.splitlines())

  # Another config a resumed run would refuse (another model, here another seed: the same programs, which the
  # compilation cache holds): its own workdir, where one shared runs/demo used to refuse the first one's
  # checkpoints. Its evaluation is the one above: left out here.
  monkeypatch.setattr(demo, 'evaluate_methods', lambda *args, **kwargs: [])
  config, overrides = _tiny(data, seed=1)
  demo.run(config, 'configs/tiny.py', overrides, train=True, params_path=shipped, progress=False)
  other = f'demo-{demo.demo_name("configs/tiny.py", overrides)}'
  assert other != 'demo-tiny' and os.path.isdir(tmp_path / 'runs' / other / 'checkpoints')
  assert 'no shipped parameters' not in capsys.readouterr().out


@pytest.mark.slow  # command lines in subprocesses
def test_export_command_line_writes_the_params_and_its_json(workdir, tmp_path, command_env):
  out = str(tmp_path / 'tiny.msgpack')
  result = subprocess.run([sys.executable, '-m', 'mixri_jax.pretrained', '--config', 'configs/tiny.py',
                           '--workdir', workdir, '--out', out, '--config.total_steps=7'],
                          cwd=ROOT, capture_output=True, text=True, env=command_env)
  assert result.returncode == 0, result.stderr[-2000:]
  info = json.loads(open(checkpoint_format.info_path(out)).read())
  assert info['step'] == 7 and info['overrides'] == {'total_steps': 7} and info['config'] == 'configs/tiny.py'
  load_params(out, load_config(TINY))
  result = subprocess.run([sys.executable, '-m', 'mixri_jax.pretrained', '--config', 'configs/tiny.py',
                           '--workdir', str(tmp_path / 'none'), '--out', out],
                          cwd=ROOT, capture_output=True, text=True, env=command_env)
  assert result.returncode == 1 and result.stderr.strip().splitlines()[-1].startswith('mixri_jax.pretrained: ')


def _eval_py(env, *args):
  return subprocess.run([sys.executable, 'eval.py', '--config', 'configs/tiny.py', *args], cwd=ROOT,
                        capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.slow  # eval.py in subprocesses, one of them compiling the network
def test_eval_py_evaluates_a_params_file_on_a_bop_folder_checked_as_the_demo_checks_it(exported, workdir, tmp_path,
                                                                                        tmp_path_factory, command_env):
  out, _ = exported
  dataset = small_bop_dataset(tmp_path_factory)
  common = ['--dataset_dir', dataset, '--detections', os.path.join(dataset, 'detections_cnos.json')]
  output = str(tmp_path / 'mixri_synth-test.csv')
  for refused in (['--params', out, '--workdir', workdir], ['--params', out, '--step', '7'], []):
    result = _eval_py(command_env, *refused, *common, '--output', output)
    assert result.returncode != 0 and not os.path.exists(output), result.stderr[-2000:]
  result = _eval_py(command_env, '--params', out, '--config.model.dim=16', *common, '--output', output)
  last = result.stderr.strip().splitlines()[-1]
  assert result.returncode == 1 and last.startswith(f'eval.py: {checkpoint_format.info_path(out)}: ') and 'model.dim' in last
  # At another crop size than it was trained at: evaluated, with the warning.
  result = _eval_py(command_env, '--params', out, '--config.image_size=96', '--config.test.batch_sizes=(4,)', *common,
                    '--output', output)
  assert result.returncode == 0, result.stderr[-3000:]
  assert 'the params were trained at image_size 64, config.image_size is 96 here' in result.stderr
  scores = json.loads(result.stdout.strip().splitlines()[-1])
  assert scores['checkpoint_step'] is None and scores['num_detections'] > 0 and os.path.getsize(output) > 0


@pytest.mark.parametrize('path', sorted(glob.glob(os.path.join(pretrained.DIRECTORY, '*.msgpack'))))
def test_every_shipped_params_file_loads_under_the_config_it_is_named_for(path):
  base, _, arg = os.path.splitext(os.path.basename(path))[0].partition('-')  # 'mixri_plus-cpu'
  config_file = os.path.join('configs', base + '.py') + (f':{arg}' if arg else '')
  assert pretrained.default_path(config_file) == path
  config = load_config(config_file)
  params, _ = load_params(path, config)  # its sha256, its recorded model, every leaf
  with open(checkpoint_format.info_path(path)) as f:
    info = json.load(f)
  assert sum(leaf.size for leaf in jax.tree.leaves(params)) == info['num_params']
  assert info['image_size'] == config.image_size  # the config it is named for runs it at the crop it learnt

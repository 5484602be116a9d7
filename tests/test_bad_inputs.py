"""Broken inputs of every kind, built from tiny synthetic sets, and what each must end in: a one-line error that
names the culprit (file, line or field), or a run that goes on and says what it skipped; never lost data, a
half-written file, or a cache that serves the wrong content.

The source set, its prepared folder and the BOP test set are made once (session fixtures); each test breaks a
copy of what it needs.

How the classes below were found, so that the next one is found the same way: walk every boundary where
something enters the project from outside its own code, and at each ask what a user (or the machine) can get
wrong there, then try it.
- Files made by others (a BOP dataset, a results CSV, detections, meshes, source shards): every field the
  code reads can be missing, of another type, zero, negative, NaN or infinite, of the wrong count (a 4x4 with
  15 values), inconsistent with another file (scene_gt_info shorter than scene_gt, a depth image of another
  size than the camera), in another unit (mm read as metres) or another text encoding. Where BOP's own tools
  read such a value and compute a wrong score from it, the project refuses it and --lenient scores it as they
  do ("the scorer", "the scorer's dataset files"). And the flaws of the tools that made them, built by the
  same flawed rule: masks bop_toolkit's RLE writer stored inverted, a gso_models.json naming objects that have
  no mesh, the layouts of other copies (in test_datasets_formats).
- Values a user types (config fields, command-line sizes and counts): zero, negative, NaN, a count list of
  the wrong length or order. Each must fail before anything is built or written, naming the field
  ("config values and command-line sizes").
- Files the project wrote itself earlier (caches, checkpoints, shards): truncated by a full disk, cut short by
  SIGKILL, copied in part, or made from an input that has changed since. A cache must prove its content (a
  digest, a key of what it was made from) and be made again, with a warning, when it cannot ("caches"). A
  file it appends to (metrics.jsonl) or creates then writes (the lock) is found with a cut or NUL-filled tail
  after a kill or a power loss: read tolerantly, with a warning ("logs a crash cut", "one writer").
- The machine: a full disk or a signal mid-write (outputs are written atomically), another checkout on the
  path (every script runs its own), another CPU (tests assert margins floating point cannot cross).
"""
import ast
import gc
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import types
import warnings
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from corrupt import flip_a_byte_of_the_largest_file, store_masks_as_bop_toolkit
from eval_bop_dataset import small_bop_dataset
import gcs_emulator
import train_runs
from mixri_jax import config as config_lib
from mixri_jax import files, pretrained, user_errors
from mixri_jax.bop import csv_io, score
from mixri_jax.config import load_config
from mixri_jax.datasets.formats import bop, megapose_gso, records
from mixri_jax.datasets.engine import scenes, synthetic
from mixri_jax.datasets.formats import shards
from mixri_jax.datasets.preparation import prepare
from mixri_jax.datasets.input import loader
from mixri_jax.datasets.formats.records import FormatError
from mixri_jax.datasets.references import bank_cache, cache as banks
from mixri_jax.mesh import load_mesh
from mixri_jax.train import checkpoints, loop
from mixri_jax.train.metrics import MetricsWriter
from mixri_jax.train.state import TrainState
from mixri_jax.train import workdir_lock
from mixri_jax.train.workdir_lock import WorkdirLock, WorkdirLocked
from mixri_jax.run_store import RunStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(ROOT, 'configs', 'tiny.py')


def _env():
  env = {k: v for k, v in os.environ.items() if not k.startswith(('JAX_', 'XLA_'))}
  env.update(JAX_PLATFORMS='cpu')
  return env


def _command(*args, timeout=120):
  """Runs a command of the repository; returns (exit status, stderr lines)."""
  done = subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(), capture_output=True, text=True,
                        timeout=timeout)
  return done.returncode, done.stderr.strip().splitlines()


def _assert_one_line_error(status, lines, *names):
  assert status == 1, lines[-20:]
  assert not any('Traceback' in line for line in lines), lines[-20:]
  assert all(name in lines[-1] for name in names), (names, lines[-1])


def _files(folder):
  """{relative path: bytes} of every file under `folder`."""
  found = {}
  for root, _, names in os.walk(folder):
    for name in names:
      path = os.path.join(root, name)
      with open(path, 'rb') as f:
        found[os.path.relpath(path, folder)] = f.read()
  return found


# ------------------------------------------------------------------------------------------------ fixtures

@pytest.fixture(scope='session')
def source(tmp_path_factory):
  """A MegaPose-GSO training set: 2 objects, 4 images of 120 x 90 in 2 shards."""
  meshes = synthetic.generated_meshes(0, synthetic.object_ids('train', 2), texture_size=16)
  config = scenes.SceneConfig(height=90, width=120, objects=(2, 2), texture_size=16)
  return synthetic.write_training_set(str(tmp_path_factory.mktemp('bad_inputs') / 'source'), meshes, 4, 0, 'train',
                                      config, 2, progress=False)


@pytest.fixture(scope='session')
def prepared(source, tmp_path_factory):
  """`source` prepared with configs/tiny.py."""
  out = str(tmp_path_factory.mktemp('bad_inputs') / 'prepared')
  assert prepare.prepare_split(source, out, load_config(TINY), progress=False)
  return out


@pytest.fixture
def broken(source, prepared, tmp_path):
  """Copies (source, prepared) to break."""
  return shutil.copytree(source, str(tmp_path / 'source')), shutil.copytree(prepared, str(tmp_path / 'prepared'))


def _mesh_path(source_root, obj_id):
  return megapose_gso.MegaPoseGSO(source_root).mesh_path(obj_id)


def _edit_vertices(path, edit):
  """Rewrites the 'v x y z' lines of an OBJ file through edit(index, [x, y, z]) -> [x, y, z]."""
  with open(path) as f:
    lines = f.read().splitlines()
  index = 0
  for i, line in enumerate(lines):
    if line.startswith('v '):
      lines[i] = 'v ' + ' '.join(str(v) for v in edit(index, [float(v) for v in line.split()[1:4]]))
      index += 1
  with open(path, 'w') as f:
    f.write('\n'.join(lines) + '\n')


# ------------------------------------------------------------------------------------------------ caches

def test_a_mesh_with_one_nan_vertex_is_refused_naming_the_file_and_caches_nothing(broken, tmp_path):
  source_root, _ = broken
  path = _mesh_path(source_root, 1)
  with open(path) as f:
    original = f.read()
  _edit_vertices(path, lambda i, v: ['nan', v[1], v[2]] if i == 3 else v)
  out = str(tmp_path / 'out')
  with pytest.raises(ValueError, match=f'{path}: 1 vertices are not finite'):
    prepare.prepare_split(source_root, out, load_config(TINY), progress=False)
  assert not [name for name in _files(out) if 'obj_000001' in name]
  with open(path, 'w') as f:  # fixed: the next run renders the bank (nothing poisoned was kept)
    f.write(original)
  assert prepare.prepare_split(source_root, out, load_config(TINY), progress=False)
  assert shards.open_array(shards.bank_views_path(out, 1))['depth'].max() > 0


def test_a_changed_mesh_remakes_its_bank_and_the_shards_made_from_it(broken):
  source_root, out = broken
  before = _files(out)
  _edit_vertices(_mesh_path(source_root, 1), lambda i, v: [0.5 * x for x in v])  # half the size
  assert prepare.prepare_split(source_root, out, load_config(TINY), progress=False)
  after = _files(out)
  for name in ('obj_000001.npz', 'obj_000001.views.npy', 'obj_000001.key.json'):
    assert after[os.path.join('banks', name)] != before[os.path.join('banks', name)], name
  for name in ('obj_000002.npz', 'obj_000002.views.npy', 'obj_000002.key.json'):
    assert after[os.path.join('banks', name)] == before[os.path.join('banks', name)], name
  for j in range(2):  # both shards show object 1, so both are made again from its new bank
    used = json.loads(after[os.path.join('train', f'shard-{j:06d}.banks.json')])['banks']
    assert used['1'] == json.loads(after[os.path.join('banks', 'obj_000001.key.json')])['key']
    shard = os.path.join('train', shards.shard_name(j))
    assert after[shard] != before[shard]
  assert 'train/index.json' in after


def test_the_evaluation_bank_cache_is_keyed_by_the_model_file(tmp_path):
  dataset = str(tmp_path / 'dataset')
  meshes = synthetic.generated_meshes(0, [200001, 200002], texture_size=16)
  os.makedirs(os.path.join(dataset, 'models'))
  for obj_id, mesh in meshes.items():
    bop.write_model(bop.model_path(dataset, obj_id), mesh)
  cache = bank_cache('', dataset, 32)
  first = cache.bank(200001)
  stamp = os.stat(cache.path(200001)).st_mtime_ns
  assert np.array_equal(bank_cache('', dataset, 32).bank(200001).rgb, first.rgb)  # reused as it is
  assert os.stat(cache.path(200001)).st_mtime_ns == stamp
  shutil.copy(bop.model_path(dataset, 200002), bop.model_path(dataset, 200001))  # another object's model
  second = bank_cache('', dataset, 32).bank(200001)
  assert not np.array_equal(second.rgb, first.rgb)
  assert np.array_equal(second.rgb, bank_cache('', dataset, 32).bank(200002).rgb)


def test_an_empty_mesh_is_a_one_line_error_naming_the_file(broken, tmp_path):
  source_root, _ = broken
  path = _mesh_path(source_root, 2)
  open(path, 'w').close()
  with pytest.raises(ValueError, match=f'{path}: '):
    load_mesh(path)
  status, lines = _command('data/prepare.py', '--config', TINY, '--source', source_root, '--out',
                           str(tmp_path / 'out'))
  _assert_one_line_error(status, lines, path)


def test_objects_without_a_mesh_are_left_out_and_their_instances_skipped_with_a_count(broken, tmp_path, caplog):
  source_root, prepared = broken
  shutil.rmtree(os.path.dirname(os.path.dirname(_mesh_path(source_root, 2))))  # a scan MegaPose never normalised
  mapping = os.path.join(source_root, 'gso_models.json')
  files.write_json(mapping, files.load_json(mapping) + [{'obj_id': 3, 'gso_id': 'not_in_any_scene'}])
  out = str(tmp_path / 'out')
  with caplog.at_level(logging.WARNING):
    assert prepare.prepare_split(source_root, out, load_config(TINY), progress=False)
  assert f'2 of the 3 objects of {mapping} have no mesh' in caplog.text
  skipped = re.search(rf'{source_root}: (\d+) instances of objects without a mesh: skipped', caplog.text)
  assert skipped and int(skipped.group(1)) > 0
  assert not [name for name in os.listdir(os.path.join(out, 'banks')) if 'obj_000002' in name]
  dtype = shards.sample_dtype(64, 4, 32)  # configs/tiny.py
  for j in range(2):  # the samples of object 1, as the whole source makes them
    name = os.path.join('train', shards.shard_name(j))
    before = shards.load_shard(os.path.join(prepared, name), dtype)
    assert np.array_equal(shards.load_shard(os.path.join(out, name), dtype), before[before['obj_id'] == 1])


# ------------------------------------------------------------------------------------------------ source data

def _rewrite_tar(path, edit):
  samples = [(key, dict(files)) for key, files in records.iter_tar_samples(path)]
  edit(samples)
  records.write_tar_samples(path, samples)


def _remake_shard(source_root, out, j):
  """Removes prepared shard j, so that preparing again reads source shard j."""
  for name in (shards.shard_name(j), shards.shard_banks_path(shards.shard_name(j)), 'index.json'):
    os.remove(os.path.join(out, 'train', name))
  return os.path.join(source_root, megapose_gso.WEB_DIR, f'shard-{j:06d}.tar')


@pytest.mark.parametrize('damage, message', [
    ('truncated', 'truncated or corrupt tar'),
    ('missing member', 'has no depth.png'),
    ('corrupt image', 'cannot decode image'),
    ('corrupt depth', 'cannot decode image'),
    ('missing shard', 'no such shard'),
])
def test_damaged_source_shards_stop_preparation_naming_the_file_and_keep_the_rest(broken, damage, message):
  source_root, out = broken
  tar = _remake_shard(source_root, out, 1)
  def kept_files():  # meta.json names the source folder, which is this copy's
    return {name: data for name, data in _files(out).items() if not name.endswith('meta.json')}
  kept = kept_files()
  if damage == 'truncated':
    os.truncate(tar, os.path.getsize(tar) // 2)
  elif damage == 'missing shard':
    os.remove(tar)
  else:
    member = {'missing member': 'depth.png', 'corrupt image': 'rgb.jpg', 'corrupt depth': 'depth.png'}[damage]

    def edit(samples):
      if damage == 'missing member':
        del samples[0][1][member]
      else:
        samples[0][1][member] = b'\x89PNG not an image'
    _rewrite_tar(tar, edit)
  with pytest.raises(FormatError, match=message) as error:
    prepare.prepare_split(source_root, out, load_config(TINY), progress=False)
  assert str(error.value).startswith(tar) and '\n' not in str(error.value)
  assert kept_files() == kept  # nothing added or lost


def _prepare_beside(source_root, prepared, out):
  """Prepares `source_root` into OUT, starting from the banks of `prepared` (the same meshes): shards only."""
  shutil.copytree(os.path.join(prepared, 'banks'), os.path.join(out, 'banks'))
  assert prepare.prepare_split(source_root, out, load_config(TINY), progress=False)
  return {name: data for name, data in _files(out).items() if not name.endswith('meta.json')}


def test_masks_stored_inverted_by_bop_toolkit_prepare_as_the_true_masks_with_a_count(broken, tmp_path, caplog):
  source_root, prepared = broken
  dataset = megapose_gso.MegaPoseGSO(source_root)
  scenes_of_shard = list(dataset.iter_shard(0, amodal_masks=True))
  touching = scenes_of_shard[0].instances[0]  # the object reaches into the top-left corner, seen and as a whole
  touching.mask[0, 0] = touching.mask_visib[0, 0] = True
  megapose_gso.write_shard(source_root, 0, scenes_of_shard)
  inverted = shutil.copytree(source_root, str(tmp_path / 'inverted'))
  store_masks_as_bop_toolkit(os.path.join(inverted, megapose_gso.WEB_DIR, megapose_gso.shard_name(0)))
  true_masks = _prepare_beside(source_root, prepared, str(tmp_path / 'true'))
  with caplog.at_level(logging.WARNING):
    assert _prepare_beside(inverted, prepared, str(tmp_path / 'from_inverted')) == true_masks
  assert f'{inverted}: 1 instances had their masks stored inverted' in caplog.text


def test_a_missing_prepared_shard_is_a_one_line_error_naming_it_before_training(broken):
  _, out = broken
  missing = os.path.join(out, 'train', shards.shard_name(0))
  os.remove(missing)
  with pytest.raises(FormatError) as error:
    loader.Loader(load_config(TINY, {'data.augment': False}), dataset_dir=out)
  assert str(error.value) == f'{missing}: no such file'


@pytest.mark.slow  # kills a preparation process
def test_sigkill_during_preparation_resumes_to_the_same_bytes(source, prepared, tmp_path):
  out = str(tmp_path / 'out')
  run = subprocess.Popen([sys.executable, 'data/prepare.py', '--config', TINY, '--source', source, '--out', out],
                         cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  first = os.path.join(out, 'banks', 'obj_000001.key.json')
  while run.poll() is None and not os.path.exists(first):  # killed once the first bank is stored
    time.sleep(0.005)
  run.send_signal(signal.SIGKILL)
  assert run.wait() == -signal.SIGKILL, 'the preparation ended before it could be killed'
  assert prepare.prepare_split(source, out, load_config(TINY), progress=False)
  clean, resumed = _files(prepared), _files(out)
  assert {k: v for k, v in resumed.items() if not k.endswith('.tmp')} == clean  # mtimes aside, the same files
  for name in resumed:
    if name.endswith('.npy'):
      np.load(os.path.join(out, name), allow_pickle=False)
    elif name.endswith(shards.RECORDS):
      assert shards.count_samples(os.path.join(out, name)) > 0


# ------------------------------------------------------------------------------------------------ refuse, don't relabel

def test_prepare_refuses_to_relabel_a_finished_split_made_with_another_config(broken):
  source_root, out = broken
  before = _files(out)
  status, lines = _command('data/prepare.py', '--config', TINY, '--source', source_root, '--out', out,
                           '--config.data.num_points=16')
  _assert_one_line_error(status, lines, os.path.join(out, 'train', 'meta.json'), 'num_points=32 there, 16 now')
  assert _files(out) == before
  data = loader.Loader(load_config(TINY), dataset_dir=out)  # the right config is still accepted
  assert data.num_samples > 0


def _refused_by_train_py(workdir, settings) -> str:
  """The one line train.py prints for the user error its `run` raises on the tiny config with `settings`."""
  with pytest.raises(Exception) as error:
    train_runs.train_here(str(workdir), settings)
  line = user_errors.message(error.value)
  assert line is not None, error.value  # a user error, not a bug
  return line


def test_resume_with_another_model_refuses_before_writing_anything(tmp_path):
  workdir = tmp_path / 'run'
  os.makedirs(workdir / 'checkpoints' / '3')
  (workdir / 'config.json').write_text(load_config(TINY).to_json_best_effort(indent=2))
  (workdir / 'metrics.jsonl').write_text('{"step": 1, "loss": 1.0}\n')
  before = _files(workdir)
  line = _refused_by_train_py(workdir, {'model.dim': 16})
  assert 'config.json' in line and 'model.dim=32 there, 16 now' in line, line
  assert _files(workdir) == before and not (workdir / 'lock').exists()


def test_a_resume_may_change_the_learning_rate_and_says_so(tmp_path, caplog):
  workdir = tmp_path / 'run'
  os.makedirs(workdir / 'checkpoints' / '3')
  (workdir / 'config.json').write_text(load_config(TINY).to_json_best_effort(indent=2))
  with caplog.at_level(logging.WARNING):
    loop.check_resume_config(load_config(TINY, {'optim.learning_rate': 1e-5, 'log_every': 7}), RunStore(workdir))
  assert 'optim.learning_rate=0.001 there, 1e-05 now' in caplog.text and 'log_every' in caplog.text


def test_a_run_recorded_before_the_config_renames_resumes(tmp_path, caplog):
  workdir = tmp_path / 'run'
  os.makedirs(workdir / 'checkpoints' / '3')
  recorded = json.loads(load_config(TINY).to_json_best_effort())

  def node(dotted):  # the dict holding the dotted name's leaf, and the leaf's key
    *parents, leaf = dotted.split('.')
    holder = recorded
    for parent in parents:
      holder = holder.setdefault(parent, {})
    return holder, leaf
  for old, new in reversed(config_lib.RENAMED.items()):  # the newest rename undone first
    (holder, leaf), (old_holder, old_leaf) = node(new), node(old)
    old_holder[old_leaf] = holder.pop(leaf)
  assert 'num_refs' in recorded and 'references' in recorded['eval'] and 'references' in recorded['data']
  (workdir / 'config.json').write_text(json.dumps(recorded))
  with caplog.at_level(logging.WARNING):
    loop.check_resume_config(load_config(TINY), RunStore(workdir))
  assert 'resuming with changed settings' not in caplog.text


@pytest.mark.parametrize('argv, old', [(['--config.eval.num_refs=8'], 'eval'),
                                       (['--config.eval_every', '5'], 'eval_every'),
                                       (['--sweep', 'eval.num_refs=4,8'], 'eval'),
                                       (['--sweep=evals.split=val'], 'evals'),
                                       (['--config.num_refs=8'], 'num_refs'),
                                       (['--config.test.references=retrieval'], 'test.references')])
def test_a_config_field_under_its_old_name_is_one_line_naming_the_new_one(argv, old, monkeypatch):
  monkeypatch.setattr(sys, 'argv', ['eval.py', '--config', TINY, *argv])
  with pytest.raises(SystemExit) as exit_:
    user_errors.run(lambda _: pytest.fail('ran'), 'eval.py')
  line = str(exit_.value.code)
  assert line.startswith('eval.py: ') and '\n' not in line and f'config.{config_lib.RENAMED[old]}' in line
  with pytest.raises(ValueError, match=f'config.{old} is now config.{config_lib.RENAMED[old]}'):
    load_config(TINY, {f'{old}.x' if old in ('eval', 'evals') else old: 1})


def test_a_config_file_that_sets_a_field_under_its_old_name_is_told_the_new_one(tmp_path):
  path = tmp_path / 'mine.py'
  path.write_text('from configs import tiny\n\ndef get_config(arg=None):\n  c = tiny.get_config(arg)\n'
                  "  c.data.references = 'nearest'\n  return c\n")
  with pytest.raises(ValueError, match='config.data.references is now config.data.reference_selection'):
    config_lib.check_values(load_config(str(path)))


# ------------------------------------------------------------------------------------------------ one writer

def test_a_second_run_on_a_workdir_is_refused_naming_the_first(tmp_path):
  workdir = str(tmp_path / 'run')
  with WorkdirLock(RunStore(workdir)):
    with pytest.raises(WorkdirLocked, match=f'in use by pid {os.getpid()} on host {socket.gethostname()}'):
      loop.train_and_validate(load_config(TINY), workdir, str(tmp_path / 'unused'))
    assert os.listdir(workdir) == ['lock']  # the refused run wrote nothing
  assert not os.listdir(workdir)  # released


def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_warning(tmp_path, caplog):
  dead = subprocess.Popen([sys.executable, '-c', 'pass'])
  dead.wait()
  lock_path = tmp_path / 'lock'
  lock_path.write_text(json.dumps({'pid': dead.pid, 'host': socket.gethostname(), 'since': 'then'}))
  with caplog.at_level(logging.WARNING):
    with WorkdirLock(RunStore(str(tmp_path))):
      assert json.loads(lock_path.read_text())['pid'] == os.getpid()
  assert f'taking over the lock of pid {dead.pid}' in caplog.text and not lock_path.exists()
  lock_path.write_text(json.dumps({'pid': dead.pid, 'host': 'another-host', 'since': 'then'}))
  with pytest.raises(WorkdirLocked, match=f'pid {dead.pid} on host another-host'):
    WorkdirLock(RunStore(str(tmp_path))).acquire()  # another host's pid cannot be checked from here: never taken over


@pytest.mark.parametrize('content', [b'', b'\0' * 60], ids=['killed between create and write', 'power loss'])
def test_a_lock_file_a_crash_left_unreadable_is_taken_over_once_it_is_old(tmp_path, caplog, content):
  lock_path = tmp_path / 'lock'
  lock_path.write_bytes(content)
  with pytest.raises(WorkdirLocked, match='in use by an unreadable lock file'):  # a live run may be writing it
    WorkdirLock(RunStore(str(tmp_path))).acquire()
  made = time.time() - workdir_lock.TORN_AFTER_S - 5
  os.utime(lock_path, (made, made))
  with caplog.at_level(logging.WARNING):
    with WorkdirLock(RunStore(str(tmp_path))):
      assert json.loads(lock_path.read_text())['pid'] == os.getpid()
  assert f'{lock_path}: taking over a lock file that cannot be read' in caplog.text and not lock_path.exists()


# ------------------------------------------------------------------------------------------------ logs a crash cut

@pytest.mark.parametrize('tail', [b'{"step": 4, "val_lo', b'\0' * 64], ids=['killed mid-write', 'power loss'])
def test_a_metrics_log_cut_by_a_crash_resumes_and_exports_with_a_warning(tmp_path, caplog, tail):
  workdir, path = str(tmp_path), tmp_path / 'metrics.jsonl'
  writer = MetricsWriter(RunStore(workdir), resume_step=0)
  writer.write(2, {'loss': 1.0})
  writer.write(3, {'loss': 0.5, 'val_loss': 0.7})
  with open(path, 'ab') as f:
    f.write(tail)
  with caplog.at_level(logging.WARNING):
    assert pretrained.validation_at(workdir, 5) == {'step': 3, 'val_loss': 0.7}  # the export's provenance
    MetricsWriter(RunStore(workdir), resume_step=3).write(4, {'loss': 0.25})  # the resumed run
  assert f'{path}: line 3 cut short or NUL bytes' in caplog.text
  assert [r['step'] for r in RunStore(workdir).read_metrics()] == [2, 3, 4] and b'\0' not in path.read_bytes()


# ------------------------------------------------------------------------------------------------ checkpoints

def _state(value):
  rng = np.random.default_rng(value)
  return TrainState(step=jnp.asarray(value, jnp.int32), params={'w': jnp.asarray(rng.normal(size=(64, 64)))},
                    opt_state=(jnp.asarray(rng.normal(size=40_000), jnp.float32),))


ABSTRACT = jax.eval_shape(lambda: _state(0))


def _saved(workdir, steps=(3, 6)):
  manager = checkpoints.make_manager(RunStore(workdir), keep=3)
  for step in steps:
    checkpoints.save(manager, _state(step))
  manager.wait_until_finished()
  return manager


@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_flipped_bytes_in_a_checkpoint_are_caught_and_the_previous_one_restored(tmp_path, caplog):
  manager = _saved(str(tmp_path))
  flip_a_byte_of_the_largest_file(tmp_path / 'checkpoints' / '6')
  with caplog.at_level(logging.WARNING):
    state, next_batch = checkpoints.restore_latest(checkpoints.make_manager(RunStore(str(tmp_path)), keep=3), ABSTRACT)
  assert next_batch == 3 and int(state.step) == 3
  assert checkpoints.checksums(state) == checkpoints.checksums(_state(3))  # the good one, intact
  assert 'checkpoint 6' in caplog.text and 'differ from the checksums' in caplog.text
  assert (tmp_path / 'checkpoints_unreadable' / '6').is_dir() and not (tmp_path / 'checkpoints' / '6').exists()
  manager.close()
  gc.collect()


class _KeyedState(NamedTuple):
  """The TrainState of checkpoints saved when it also held a random key the step never used."""
  step: jax.Array
  params: dict
  opt_state: tuple
  rng: jax.Array


@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_a_checkpoint_saved_with_the_old_random_key_resumes_verified(tmp_path):
  manager = checkpoints.make_manager(RunStore(str(tmp_path)), keep=3)
  checkpoints.save(manager, _KeyedState(*_state(3), rng=jax.random.PRNGKey(3)))
  manager.wait_until_finished()
  state, next_batch = checkpoints.restore_latest(checkpoints.make_manager(RunStore(str(tmp_path)), keep=3), ABSTRACT)
  assert next_batch == 3 and type(state) is TrainState
  assert checkpoints.checksums(state) == checkpoints.checksums(_state(3))
  flip_a_byte_of_the_largest_file(tmp_path / 'checkpoints' / '3')  # and its checksums are still checked
  with pytest.raises(checkpoints.NoReadableCheckpoint):
    checkpoints.restore_latest(checkpoints.make_manager(RunStore(str(tmp_path)), keep=3), ABSTRACT)
  manager.close()
  gc.collect()


@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_the_nan_guard_names_only_a_verified_checkpoint(tmp_path):
  manager = _saved(str(tmp_path))
  flip_a_byte_of_the_largest_file(tmp_path / 'checkpoints' / '6')
  with pytest.raises(loop.NonFiniteError, match=r'last good checkpoint is step 3 .*verified.*\[6\] fail'):
    loop._check_finite(7, {'loss': float('nan'), 'grad_norm': 1.0}, manager, ABSTRACT)
  manager.close()
  gc.collect()


@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_a_checkpoint_save_that_fails_in_the_background_is_one_line(tmp_path, monkeypatch):
  from orbax.checkpoint._src.handlers import json_checkpoint_handler  # pylint: disable=import-outside-toplevel
  manager = _saved(str(tmp_path), steps=(3,))

  async def full_disk(self, x, directory):
    raise OSError(28, 'No space left on device')
  monkeypatch.setattr(json_checkpoint_handler.JsonCheckpointHandler, '_save_fn', full_disk)
  with pytest.raises(checkpoints.SaveFailed) as error:
    checkpoints.save(manager, _state(6))  # written in the background: its failure surfaces at the wait
    checkpoints.wait(manager)
  line = user_errors.message(error.value)
  assert line is not None and '\n' not in line and 'No space left on device' in line and str(tmp_path) in line
  monkeypatch.undo()
  assert checkpoints.restore_latest(checkpoints.make_manager(RunStore(str(tmp_path)), keep=3), ABSTRACT)[1] == 3
  manager.close()
  gc.collect()


_FAILING_SAVE = textwrap.dedent('''
    import sys
    from orbax.checkpoint._src.handlers import json_checkpoint_handler
    sys.path.insert(0, {tests!r})
    from test_bad_inputs import _state
    from mixri_jax import user_errors
    from mixri_jax.run_store import RunStore
    from mixri_jax.train import checkpoints

    sys.unraisablehook = checkpoints.quiet_closed_loops(sys.unraisablehook)  # as train.py sets it

    async def full_disk(self, x, directory):  # the arrays of the same save are still being written
      raise OSError(28, 'No space left on device')

    def main(argv):
      manager = checkpoints.make_manager(RunStore({workdir!r}), keep=3)
      try:  # as the training loop saves
        checkpoints.save(manager, _state(3))
        checkpoints.wait(manager)
        json_checkpoint_handler.JsonCheckpointHandler._save_fn = full_disk
        checkpoints.save(manager, _state(6))
        checkpoints.save(manager, _state(9))
      finally:
        checkpoints.wait(manager)
        manager.close()

    user_errors.run(main, 'saving')
''')


@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_a_save_that_fails_in_orbax_threads_ends_the_process_with_its_line_last(tmp_path):
  workdir = str(tmp_path / 'run')
  script = _FAILING_SAVE.format(tests=os.path.dirname(__file__), workdir=workdir)
  done = subprocess.run([sys.executable, '-c', script], cwd=ROOT, env=_env(), capture_output=True, text=True,
                        timeout=300)
  line = next(line for line in done.stderr.splitlines() if line.startswith('saving: '))
  assert done.returncode == 1 and 'No space left on device' in line and workdir in line, done.stderr[-3000:]
  assert done.stderr.endswith(line + '\n'), done.stderr[done.stderr.index(line):][:3000]  # nothing after it
  assert 'Event loop is closed' not in done.stderr


def test_only_the_closed_loop_errors_of_a_failed_saves_writes_are_dropped():
  passed_on = []
  hook = checkpoints.quiet_closed_loops(passed_on.append)
  for error in (RuntimeError('Event loop is closed'), RuntimeError('another'), ValueError('Event loop is closed')):
    hook(types.SimpleNamespace(exc_value=error))
  assert [(type(u.exc_value), str(u.exc_value)) for u in passed_on] == [(RuntimeError, 'another'),
                                                                      (ValueError, 'Event loop is closed')]


_KILLED_SAVE = textwrap.dedent('''
    import sys, time
    import jax, jax.numpy as jnp
    import numpy as np
    from orbax.checkpoint._src.handlers import json_checkpoint_handler
    sys.path.insert(0, {tests!r})
    from test_bad_inputs import _state
    from mixri_jax.run_store import RunStore
    from mixri_jax.train import checkpoints

    manager = checkpoints.make_manager(RunStore({workdir!r}), keep=3)
    checkpoints.save(manager, _state(3))
    manager.wait_until_finished()

    async def hang(self, x, directory):  # the arrays of step 6 are being written: stop here, for good
      open({marker!r}, 'w').close()
      time.sleep(600)
    json_checkpoint_handler.JsonCheckpointHandler._save_fn = hang
    checkpoints.save(manager, _state(6))
    manager.wait_until_finished()
''')


@pytest.mark.slow  # kills a training process
@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_sigkill_during_a_checkpoint_save_loses_only_that_save(tmp_path):
  workdir, marker = str(tmp_path / 'run'), str(tmp_path / 'saving')
  script = _KILLED_SAVE.format(tests=os.path.dirname(__file__), workdir=workdir, marker=marker)
  run = subprocess.Popen([sys.executable, '-c', script], cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
  while run.poll() is None and not os.path.exists(marker):
    time.sleep(0.01)
  run.send_signal(signal.SIGKILL)
  assert run.wait() == -signal.SIGKILL, run.stderr.read()[-3000:]
  assert any('tmp' in name for name in os.listdir(os.path.join(workdir, 'checkpoints')))  # the cut save
  manager = checkpoints.make_manager(RunStore(workdir), keep=3)
  state, next_batch = checkpoints.restore_latest(manager, ABSTRACT)
  assert next_batch == 3 and checkpoints.checksums(state) == checkpoints.checksums(_state(3))
  manager.wait_until_finished()
  # The next manager removes the cut save, in a background thread of orbax's that nothing public awaits.
  deadline = time.monotonic() + 120
  while os.listdir(os.path.join(workdir, 'checkpoints')) != ['3'] and time.monotonic() < deadline:
    time.sleep(0.05)
  assert os.listdir(os.path.join(workdir, 'checkpoints')) == ['3']
  manager.close()
  gc.collect()


# ------------------------------------------------------------------------------------------------ the scorer

@pytest.fixture(scope='module')
def bop_set(tmp_path_factory):
  """(the small BOP test set, its ground truth as a results csv: (lines, score) of each row)."""
  dataset = small_bop_dataset(tmp_path_factory)
  rows = []
  for target in bop.read_targets(os.path.join(dataset, 'test_targets_bop19.json')):
    gts = bop.read_scene_gt(os.path.join(bop.scene_dir(dataset, 'test', target.scene_id), 'scene_gt.json'))
    rows += [(target.scene_id, target.im_id, gt.obj_id, 1.0, gt.T_m2c, 0.5) for gt in gts[target.im_id]
             if gt.obj_id == target.obj_id]
  return dataset, rows


def _write(tmp_path, rows, name='gt_synth-test.csv'):
  path = str(tmp_path / name)
  lines = [csv_io.HEADER]
  for scene, im, obj, score_value, T, time_value in rows:
    R = ' '.join(repr(float(v)) for v in np.asarray(T)[:3, :3].reshape(9))
    t = ' '.join(repr(float(v) * 1000) for v in np.asarray(T)[:3, 3])
    lines.append(f'{scene},{im},{obj},{score_value!r},{R},{t},{time_value!r}')
  with open(path, 'w') as f:
    f.write('\n'.join(lines) + '\n')
  return path


def _with_pose(row, R=None, t=None, score_value=None, scene=None, im=None):
  T = np.array(row[4], np.float64)
  if R is not None:
    T[:3, :3] = R(T[:3, :3])
  if t is not None:
    T[:3, 3] = t
  return (row[0] if scene is None else scene, row[1] if im is None else im, row[2],
          row[3] if score_value is None else score_value, T, row[5])


FAULTY = {  # fault -> (row of the ground truth -> broken row, message)
    'scaled R': (lambda r: _with_pose(r, R=lambda R: 0.5 * R), 'is not a rotation'),
    'mirrored R': (lambda r: _with_pose(r, R=lambda R: R @ np.diag([1.0, 1.0, -1.0])), r'det R = -1'),
    'singular R': (lambda r: _with_pose(r, R=lambda R: R @ np.diag([1.0, 1.0, 0.0])), 'is not a rotation'),
    'NaN in t': (lambda r: _with_pose(r, t=[np.nan, 0.0, 1.0]), 'non-finite'),
    'inf in R': (lambda r: _with_pose(r, R=lambda R: R + np.inf), 'non-finite'),
    'NaN score': (lambda r: _with_pose(r, score_value=float('nan')), 'non-finite'),
    'missing scene': (lambda r: _with_pose(r, scene=77), 'scene 77 image .* is not in the dataset'),
    'missing image': (lambda r: _with_pose(r, im=999), r'image 999 is not in the dataset'),
}


@pytest.mark.parametrize('fault', sorted(FAULTY))
def test_the_scorer_refuses_invalid_rows_naming_file_and_line(bop_set, tmp_path, fault):
  dataset, rows = bop_set
  broken_row, message = FAULTY[fault]
  path = _write(tmp_path, rows[:3] + [broken_row(rows[3])] + rows[4:])
  with pytest.raises(ValueError, match=f'{path}:5: .*{message}'):  # line 1 is the header
    score.score_results(dataset, path, progress=False)


def test_lenient_scores_invalid_rows_as_bop_toolkit_with_a_warning_per_kind(bop_set, tmp_path):
  dataset, rows = bop_set
  honest = score.score_results(dataset, _write(tmp_path, rows, 'honest_synth-test.csv'), progress=False)
  # Below each true pose in score, so never selected for its inst_count = 1 target; a duplicate; a row of an
  # object of the image that is not a target there.
  extra = [FAULTY['scaled R'][0](rows[0]), FAULTY['NaN in t'][0](rows[1]), FAULTY['missing scene'][0](rows[2])]
  extra = [(*row[:3], 0.1, *row[4:]) for row in extra] + [rows[0], (*rows[0][:2], 999999, *rows[0][3:])]
  path = _write(tmp_path, rows + extra)
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    scores = score.score_results(dataset, path, progress=False, lenient=True)
  said = [str(w.message) for w in caught if w.category is score.ScoreWarning]
  assert len(said) == 5, said  # three kinds of fault, the duplicate, the row outside the targets
  assert scores['faults'] == {'non-finite': 1, 'not a rotation': 1, 'not in the dataset': 1}
  assert scores['num_duplicates'] == 1 and scores['num_outside_targets'] == 1
  for key in ('AR', 'AR_MSSD', 'AR_MSPD', 'AR_VSD', 'num_targets'):
    assert scores[key] == honest[key], key
  assert honest['faults'] == {} and honest['num_duplicates'] == 0 and honest['num_outside_targets'] == 0


@pytest.mark.slow  # the scorer command in subprocesses
def test_the_score_command_is_strict_by_default_and_lenient_on_request(bop_set, tmp_path):
  dataset, rows = bop_set
  path = _write(tmp_path, [FAULTY['scaled R'][0](rows[0])] + rows[1:])
  status, lines = _command('-m', 'mixri_jax.bop.score', '--dataset_dir', dataset, '--results', path)
  _assert_one_line_error(status, lines, f'{path}:2:', 'not a rotation', '--lenient')
  status, lines = _command('-m', 'mixri_jax.bop.score', '--dataset_dir', dataset, '--results', path, '--lenient')
  assert status == 0 and sum('score: warning:' in line and 'not orthonormal' in line for line in lines) == 1


@pytest.mark.parametrize('focal', [float('nan'), 0.0])
def test_a_camera_with_an_invalid_focal_length_is_an_error_naming_the_image(bop_set, tmp_path, focal):
  dataset, rows = bop_set
  copy = shutil.copytree(dataset, str(tmp_path / 'synth'), ignore=shutil.ignore_patterns('mixri_banks'))
  path = os.path.join(bop.scene_dir(copy, 'test', rows[0][0]), 'scene_camera.json')
  with open(path) as f:
    cameras = json.load(f)
  cameras[str(rows[0][1])]['cam_K'][0] = focal
  with open(path, 'w') as f:
    f.write(json.dumps(cameras))
  with pytest.raises(ValueError, match=f'{path}: image {rows[0][1]} has an invalid camera'):
    score.score_results(copy, _write(tmp_path, rows), progress=False)


# ----------------------------------------------------------------------------------------- the scorer's dataset files

def _edit_json(path, edit):
  with open(path) as f:
    content = json.load(f)
  edit(content)
  with open(path, 'w') as f:
    f.write(json.dumps(content))


def _first_object(content):
  return content[sorted(content)[0]]


def _shorten_gt_info(content):
  content[sorted(content)[0]].pop()


def _resize_depth(path):
  depth = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  cv2.imwrite(path, cv2.resize(depth, (depth.shape[1] // 2, depth.shape[0] // 2), interpolation=cv2.INTER_NEAREST))


MODELS_INFO = os.path.join('models_eval', 'models_info.json')
SCENE = os.path.join('test', '000000')
DATASET_FAULTS = {  # fault -> (file in the dataset, its edit, message); each is refused naming file and field
    'no diameter': (MODELS_INFO, lambda c: _first_object(c).pop('diameter'), 'no diameter'),
    'text diameter': (MODELS_INFO, lambda c: _first_object(c).update(diameter='big'),
                      "diameter 'big' is not a finite number"),
    'zero diameter': (MODELS_INFO, lambda c: _first_object(c).update(diameter=0), 'diameter 0 is not positive'),
    'negative diameter': (MODELS_INFO, lambda c: _first_object(c).update(diameter=-80.0),
                          r'diameter -80.0 is not positive.*--lenient'),
    '15 symmetry values': (MODELS_INFO, lambda c: _first_object(c).update(symmetries_discrete=[[1.0] * 15]),
                           r'symmetries_discrete\[0\] must be 16 finite numbers'),
    'zero axis': (MODELS_INFO, lambda c: _first_object(c).update(
        symmetries_continuous=[{'axis': [0, 0, 0], 'offset': [0, 0, 0]}]), r'symmetries_continuous\[0\].axis is zero'),
    'no offset': (MODELS_INFO, lambda c: _first_object(c).update(symmetries_continuous=[{'axis': [0, 0, 1]}]),
                  r'symmetries_continuous\[0\] has no offset'),
    'zero width': ('camera.json', lambda c: c.update(width=0), 'width 0 is not a positive integer'),
    'infinite focal': ('camera.json', lambda c: c.update(fx=float('inf')), 'fx inf is not a finite non-zero'),
    'short gt_info': (os.path.join(SCENE, 'scene_gt_info.json'), _shorten_gt_info,
                      r'image 0 has \d+ instance infos, its scene_gt.json \d+ instances'),
    'negative inst_count': ('test_targets_bop19.json', lambda c: c[0].update(inst_count=-1),
                            'target 0: inst_count -1 is not a positive integer'),
    'fractional inst_count': ('test_targets_bop19.json', lambda c: c[0].update(inst_count=1.5),
                              'target 0: inst_count 1.5 is not a positive integer'),
    'depth of another size': (os.path.join(SCENE, 'depth', '000000.png'), None,
                              r'the image is 160 x 120 pixels, the camera\'s 320 x 240'),
}


def _broken_dataset(bop_set, tmp_path, fault):
  dataset, _ = bop_set
  copy = shutil.copytree(dataset, str(tmp_path / 'synth'), ignore=shutil.ignore_patterns('mixri_banks'))
  name, edit, message = DATASET_FAULTS[fault]
  path = os.path.join(copy, name)
  if edit is None:
    _resize_depth(path)
  else:
    _edit_json(path, edit)
  return copy, path, message


@pytest.mark.parametrize('fault', sorted(DATASET_FAULTS))
def test_the_scorer_refuses_a_broken_dataset_file_naming_file_and_field(bop_set, tmp_path, fault):
  copy, path, message = _broken_dataset(bop_set, tmp_path, fault)
  with pytest.raises(ValueError, match=f'{re.escape(path)}: .*{message}') as caught:
    score.score_results(copy, _write(tmp_path, bop_set[1]), progress=False)
  assert user_errors.message(caught.value) is not None  # the command line prints it as one line


def test_lenient_scores_a_zero_diameter_as_bop_toolkit_with_a_warning(bop_set, tmp_path):
  copy, path, _ = _broken_dataset(bop_set, tmp_path, 'zero diameter')
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter('always')
    scores = score.score_results(copy, _write(tmp_path, bop_set[1]), progress=False, lenient=True)
  assert [w for w in caught if w.category is bop.DatasetWarning and path in str(w.message)]
  assert scores['AR'] < 1  # the object's MSSD errors are divided by 0: misses, as bop_toolkit scores them


@pytest.mark.parametrize('encoding, message', [('utf-16', 'UTF-16 text'), ('latin-1', 'not ASCII or UTF-8 text')])
def test_a_results_file_in_another_encoding_is_refused_naming_it(bop_set, tmp_path, encoding, message):
  path = _write(tmp_path, bop_set[1])
  with open(path) as f:
    text = f.read()
  with open(path, 'wb') as f:
    f.write((text + '# r\xe9sultats\n').encode(encoding))
  with pytest.raises(ValueError, match=f'{re.escape(path)}: {message}'):
    score.score_results(bop_set[0], path, progress=False)


# ------------------------------------------------------------------------------------ caches that prove their content

def test_a_truncated_bank_is_rendered_again_with_a_warning(tmp_path, caplog):
  dataset = str(tmp_path / 'dataset')
  meshes = synthetic.generated_meshes(0, [200001], texture_size=16)
  bop.write_model(bop.model_path(dataset, 200001), meshes[200001])
  first = bank_cache('', dataset, 32).bank(200001)
  views = bank_cache('', dataset, 32).views(200001).copy()
  for kind in ('.npz', '.views.npy'):
    path = bank_cache('', dataset, 32).path(200001, kind)
    with open(path, 'r+b') as f:
      f.truncate(os.path.getsize(path) // 2)  # a full disk, a copy cut short
  caplog.clear()
  with caplog.at_level(logging.WARNING):
    cache = bank_cache('', dataset, 32)
    again = cache.bank(200001)
    np.testing.assert_array_equal(cache.views(200001), views)
  assert 'rendering it again' in caplog.text, caplog.text
  np.testing.assert_array_equal(again.rgb, first.rgb)
  stamp = os.stat(cache.path(200001)).st_mtime_ns
  bank_cache('', dataset, 32).bank(200001)  # intact now: reused, not rendered
  assert os.stat(cache.path(200001)).st_mtime_ns == stamp


def test_a_truncated_bank_in_a_bucket_is_rendered_again_and_uploaded_whole(tmp_path, monkeypatch, caplog):
  """A bank folder on gs:// (a GCS emulator on 127.0.0.1): the bank fetched into a fresh local mirror (another
  machine) is checked against the digests its key file records, rendered again and uploaded over the cut copy."""
  meshes = synthetic.generated_meshes(0, [200001], texture_size=16)
  bucket = tmp_path / 'bucket'
  bucket.mkdir()
  folder = 'gs://mixri-test/banks'
  with gcs_emulator.serve(bucket, 'mixri-test', monkeypatch):
    key = banks.BankCache(folder, 32, meshes.get).ensure(200001)
    stored = bucket / 'banks' / 'obj_200001.npz'
    whole = stored.read_bytes()
    stored.write_bytes(whole[:len(whole) // 2])
    shutil.rmtree(banks.mirror_folder(folder))
    caplog.clear()
    with caplog.at_level(logging.WARNING):
      assert banks.BankCache(folder, 32, meshes.get).ensure(200001) == key
  assert 'is not what' in caplog.text and 'rendering it again' in caplog.text, caplog.text
  assert stored.read_bytes() == whole


# ------------------------------------------------------------------------------- config values and command-line sizes

@pytest.mark.parametrize('override, message', [
    ({'keep_checkpoints': 0}, 'config.keep_checkpoints: 0 is not an integer >= 1'),
    ({'optim.learning_rate': -0.001}, r'config.optim.learning_rate: -0.001 is not a number in (0, inf)'),
])
def test_a_bad_config_value_is_refused_before_anything_is_built(tmp_path, override, message):
  assert message in _refused_by_train_py(tmp_path / 'run', override)
  assert not (tmp_path / 'run').exists()


@pytest.mark.slow  # make_synthetic.py in subprocesses
def test_make_synthetic_refuses_bad_sizes_and_meshes_in_the_wrong_unit_before_writing(tmp_path):
  out = str(tmp_path / 'out')
  for args, message in ((['--num_objects', '0'], '--num_objects=0: must be at least 1'),
                        (['--objects_per_image', '4,2'],
                         '--objects_per_image=4,2: must be two counts (fewest, most), fewest <= most'),
                        (['--height', '0'], '--height=0: must be an integer >= 1')):
    status, lines = _command('data/make_synthetic.py', '--out', out, *args)
    _assert_one_line_error(status, lines, message)
  meshes = tmp_path / 'meshes'
  meshes.mkdir()
  trimesh.creation.box((50.0, 60.0, 70.0)).export(str(meshes / 'box.obj'))  # 5 to 7 cm, in mm
  status, lines = _command('data/make_synthetic.py', '--kind', 'bop', '--out', out, '--meshes', str(meshes))
  _assert_one_line_error(status, lines, str(meshes / 'box.obj'), '--mesh_units mm')
  assert not os.path.exists(out)


def test_every_script_under_data_runs_its_own_checkout_through_the_one_error_path():
  for name in sorted(os.listdir(os.path.join(ROOT, 'data'))):
    if not name.endswith('.py'):
      continue
    path = os.path.join(ROOT, 'data', name)
    with open(path) as f:
      source = f.read()
    tree = ast.parse(source)
    statements = [ast.unparse(node) for node in tree.body]
    inserts = [i for i, text in enumerate(statements) if text.startswith('sys.path.insert(0')]
    imports = [i for i, node in enumerate(tree.body) if isinstance(node, (ast.Import, ast.ImportFrom))
               and 'mixri_jax' in ast.unparse(node)]
    assert inserts and imports and inserts[0] < imports[0], f'{name}: imports mixri_jax before its checkout'
    assert "user_errors.run(main, '" in source, f'{name}: not run through user_errors.run'


# ------------------------------------------------------------------------------------------------ user errors

@pytest.mark.slow  # command lines in subprocesses
def test_a_missing_config_file_is_one_line_and_verbose_keeps_the_traceback(tmp_path):
  missing = str(tmp_path / 'nope.py')
  status, lines = _command('train.py', '--config', missing, '--workdir', str(tmp_path / 'run'))
  _assert_one_line_error(status, lines, '--config', missing)
  assert not (tmp_path / 'run').exists()
  status, lines = _command('train.py', '--config', missing, '--workdir', str(tmp_path / 'run'), '--verbose')
  assert status != 0 and any('Traceback' in line for line in lines)


def test_a_library_bug_keeps_its_traceback():
  try:
    np.reshape(np.zeros(3), (2, 2))  # a ValueError raised inside numpy: a bug, not the user's input
  except ValueError as error:
    assert user_errors.message(error) is None
  try:
    files.load_json('/nonexistent/file.json')
  except FormatError as error:
    assert user_errors.message(error) == '/nonexistent/file.json: no such file'


@pytest.mark.parametrize('umask', [0o022, 0o027])
def test_atomic_writes_get_the_mode_of_the_umask(tmp_path, umask):
  previous = os.umask(umask)
  try:
    files.write_json(str(tmp_path / 'a.json'), {'a': 1})
    shards.save_array(str(tmp_path / 'a.npy'), np.zeros(3))
    with open(tmp_path / 'plain', 'w'):
      pass
  finally:
    os.umask(previous)
  expected = os.stat(tmp_path / 'plain').st_mode & 0o777
  assert expected == 0o666 & ~umask
  assert {os.stat(tmp_path / name).st_mode & 0o777 for name in ('a.json', 'a.npy')} == {expected}


def test_an_os_error_raised_in_a_frozen_standard_module_for_our_call_is_one_line(tmp_path, monkeypatch):
  """os.makedirs raises from `<frozen os>`: the error is the caller's, the project's, wherever the command
  runs from (the frozen module's file name is not a path)."""
  from mixri_jax.datasets.formats import megapose_example
  (tmp_path / 'outputs').write_text('a file where the folder should be')
  monkeypatch.chdir('/')
  with pytest.raises(FileExistsError) as caught:
    megapose_example.write_outputs(str(tmp_path), [])
  assert user_errors.message(caught.value) is not None

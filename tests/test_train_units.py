"""The trainer's parts that need no model: schedules, the optimiser, checkpoint fallback, metrics, process set-up."""
import gc
import json
import logging
import os
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mixri_jax.config import load_config
import gcs_emulator
from mixri_jax.train import checkpoints, distributed, metrics
from mixri_jax.train.metrics import MetricsWriter
from mixri_jax.train.optimizer import learning_rate_schedule, make_optimizer
from mixri_jax.train.step import recipe
from mixri_jax.train.state import TrainState
from mixri_jax.run_store import RunStore

CONFIGS = os.path.join(os.path.dirname(__file__), '..', 'configs')


def _optim(**overrides):
  return load_config(os.path.join(CONFIGS, 'paper.py'), {f'optim.{k}': v for k, v in overrides.items()}).optim


def test_paper_schedule_warms_up_linearly_then_stays_constant():
  schedule = learning_rate_schedule(_optim(), total_steps=600_000)
  np.testing.assert_allclose([schedule(s) for s in (0, 99, 199, 200, 599_999)],
                             [1e-4 / 200, 1e-4 / 2, 1e-4, 1e-4, 1e-4], rtol=1e-6)


@pytest.mark.parametrize('name, middle', [('cosine', 0.5), ('linear', 0.5)])
def test_decaying_schedules_reach_zero_at_the_last_step(name, middle):
  schedule = learning_rate_schedule(_optim(schedule=name, warmup_steps=10), total_steps=110)
  np.testing.assert_allclose([schedule(10), schedule(60), schedule(110)], [1e-4, middle * 1e-4, 0.0], atol=1e-12)


def test_unknown_schedule_is_refused():
  with pytest.raises(ValueError, match='optim.schedule'):
    learning_rate_schedule(_optim(schedule='step'), total_steps=10)


def test_adamw_matches_the_torch_update_and_clipping_bounds_the_gradient():
  params = {'w': jnp.array([1.0, -2.0])}
  grads = {'w': jnp.array([30.0, 40.0])}  # norm 50
  adamw = make_optimizer(_optim(), lambda step: 1e-4)
  updates, _ = adamw.update(grads, adamw.init(params), params)
  # torch.optim.AdamW's first step: -lr * (g / (|g| + eps) + wd * p), bias corrections cancelling.
  np.testing.assert_allclose(updates['w'], -1e-4 * (np.sign([30.0, 40.0]) + 5e-4 * np.array([1.0, -2.0])),
                             rtol=1e-5)
  clipped = make_optimizer(_optim(grad_clip_norm=1.0), lambda step: 1e-4)
  _, (_, (adam_state, *_)) = clipped.update(grads, clipped.init(params), params)
  # Adam's first moment after one step is (1 - b1) g: g arrived clipped to norm 1.
  np.testing.assert_allclose(adam_state.mu['w'], 0.1 * np.array([0.6, 0.8]), rtol=1e-5)


def _state(value):
  return TrainState(step=jnp.asarray(value, jnp.int32), params={'w': jnp.full((64, 8), float(value))},
                    opt_state=(jnp.zeros(3),))


# A failed read leaves orbax's per-array coroutines unawaited (orbax's noise, not a fault under test); the tests
# that make reads fail collect them before they end, so that the warning is filtered here and not elsewhere.
@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_truncated_latest_checkpoint_warns_and_restores_the_previous(tmp_path, caplog):
  manager = checkpoints.make_manager(RunStore(str(tmp_path)), keep=3)
  for step in (3, 6):
    checkpoints.save(manager, _state(step))
  manager.wait_until_finished()
  assert checkpoints.restore_latest(manager, jax.eval_shape(lambda: _state(0)))[1] == 6
  for root, _, files in os.walk(tmp_path / 'checkpoints' / '6' / 'state'):
    for name in files:  # every file of the newest checkpoint cut to half its length
      path = os.path.join(root, name)
      os.truncate(path, os.path.getsize(path) // 2)
  manager = checkpoints.make_manager(RunStore(str(tmp_path)), keep=3)
  with caplog.at_level(logging.WARNING):
    state, next_batch = checkpoints.restore_latest(manager, jax.eval_shape(lambda: _state(0)))
  assert next_batch == 3 and int(state.step) == 3 and float(state.params['w'][0, 0]) == 3.0
  assert f'checkpoints{os.sep}6 cannot be read' in caplog.text and 'cannot be restored' in caplog.text
  assert manager.all_steps() == [3] and (tmp_path / 'checkpoints_unreadable' / '6').is_dir()
  checkpoints.save(manager, _state(6))  # the resumed run can save step 6 again
  manager.wait_until_finished()
  assert manager.all_steps() == [3, 6]
  gc.collect()


@pytest.mark.filterwarnings('ignore::pytest.PytestUnraisableExceptionWarning')
def test_no_readable_checkpoint_stops_instead_of_starting_over(tmp_path):
  manager = checkpoints.make_manager(RunStore(str(tmp_path)), keep=3)
  checkpoints.save(manager, _state(3))
  manager.wait_until_finished()
  other_shapes = jax.eval_shape(lambda: _state(0)._replace(params={'w': jnp.zeros((5, 5))}))
  with pytest.raises(RuntimeError, match='does the config match'):
    checkpoints.restore_latest(manager, other_shapes)
  assert manager.all_steps() == [3]
  gc.collect()


def test_metrics_of_a_resumed_run_replace_those_after_its_checkpoint(tmp_path):
  writer = MetricsWriter(RunStore(str(tmp_path)), resume_step=0)
  for step in range(1, 6):
    writer.write(step, {'loss': 1.0 / step})
  writer.write(6, {})
  writer = MetricsWriter(RunStore(str(tmp_path)), resume_step=3)
  writer.write(4, {'loss': float('nan')})
  assert [(r['step'], r['loss']) for r in RunStore(str(tmp_path)).read_metrics()] == [(1, 1.0), (2, 0.5), (3, 1 / 3), (4, None)]


def test_runs_of_the_same_step_fields_share_one_recipe_and_its_jitted_steps_and_read_no_other_field():
  tiny = lambda **overrides: load_config(os.path.join(CONFIGS, 'tiny.py'), overrides)
  parts, mesh = recipe(tiny()), distributed.data_mesh()
  # A resumed run, one stopped at another step, another seed or data worker count: the same train step.
  assert recipe(tiny(stop_at_step=3, seed=2, log_every=7, **{'data.num_workers': 0})) is parts
  assert parts.jit_step(mesh) is parts.jit_step(mesh) and parts.jit_init(mesh) is parts.jit_init(mesh)
  assert parts.jit_eval_step(mesh) is parts.jit_eval_step(mesh)
  for changed in ({'optim.learning_rate': 5e-4}, {'total_steps': 7}, {'model.dim': 16}, {'data.num_points': 8}):
    assert recipe(tiny(**changed)) is not parts, changed
  with pytest.raises(AttributeError):  # a field outside STEP_FIELDS: a recipe that read it would fail at once
    parts.config.seed  # pylint: disable=pointless-statement


def test_a_remote_metrics_log_is_uploaded_at_flushes_and_after_a_while_not_at_every_record(tmp_path, monkeypatch):
  bucket = tmp_path / 'bucket'
  bucket.mkdir()
  steps = lambda: [json.loads(line)['step'] for line in (bucket / 'run' / 'metrics.jsonl').read_text().splitlines()]
  with gcs_emulator.serve(bucket, 'mixri-test', monkeypatch) as requests:
    writer = MetricsWriter(RunStore('gs://mixri-test/run'), resume_step=0)
    for step in range(1, 4):
      writer.write(step, {'loss': 1.0})
    assert steps() == []  # written once, empty, as the run starts
    writer.flush()  # before a checkpoint: every record so far
    assert steps() == [1, 2, 3]
    writer.flush()
    monkeypatch.setattr(metrics, 'REMOTE_EVERY_S', 0.0)  # the last upload is old enough: the record goes now
    writer.write(4, {'loss': 1.0})
    assert steps() == [1, 2, 3, 4]
    monkeypatch.setattr(metrics, 'REMOTE_EVERY_S', 1e9)
    writer.write(5, {'loss': 1.0})
    writer.close()
    assert steps() == [1, 2, 3, 4, 5]
  uploads = [method for method, path, _ in requests if method == 'POST' and 'metrics.jsonl' in path]
  assert len(uploads) == 4, requests  # the first, two flushes with new records and one after a while; none else


def test_process_settings_come_from_the_config_then_the_environment_then_jax_itself(monkeypatch):
  dist = load_config(os.path.join(CONFIGS, 'tiny.py')).distributed
  for name in ('JAX_NUM_PROCESSES', 'SLURM_NTASKS', 'OMPI_COMM_WORLD_SIZE'):
    monkeypatch.delenv(name, raising=False)
  # Nothing configured: JAX's own cluster detection (no arguments), or, switched off, a single process.
  assert distributed._process_settings(dist) == {}
  dist.auto_detect = False
  assert distributed._process_settings(dist) is None
  dist.auto_detect = True
  monkeypatch.setenv('JAX_COORDINATOR_ADDRESS', 'host:1234')
  monkeypatch.setenv('JAX_NUM_PROCESSES', '4')
  monkeypatch.setenv('JAX_PROCESS_ID', '2')
  assert distributed._process_settings(dist) == dict(coordinator_address='host:1234', num_processes=4,
                                                     process_id=2)
  with dist.unlocked():
    dist.update(coordinator_address='10.0.0.1:9999', num_processes=2, process_id=1)
  assert distributed._process_settings(dist)['coordinator_address'] == '10.0.0.1:9999'
  monkeypatch.delenv('JAX_NUM_PROCESSES')
  dist.num_processes = 1
  assert distributed._process_settings(dist) == {}


def _tensorboard_scalars(workdir):
  """{(tag, step): value} of every scalar in WORKDIR's TensorBoard event files (TFRecord frames of Event protos),
  honouring the purge a resumed writer records, as TensorBoard does."""
  from tensorboardX.proto import event_pb2
  scalars = {}
  for name in sorted(os.listdir(workdir)):
    if not name.startswith('events.out.tfevents.'):
      continue
    with open(os.path.join(workdir, name), 'rb') as f:
      data = f.read()
    offset = 0
    while offset < len(data):
      length = struct.unpack('<Q', data[offset:offset + 8])[0]
      event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
      offset += 12 + length + 4
      if event.HasField('session_log') and event.session_log.status == event.session_log.START:
        scalars = {key: value for key, value in scalars.items() if key[1] < event.step}
      for value in event.summary.value:
        scalars[value.tag, event.step] = value.simple_value
  return scalars


def test_tensorboard_events_hold_the_logged_scalars_and_a_resume_purges_the_lost_steps(tmp_path):
  pytest.importorskip('tensorboardX', reason='tensorboardX (the optional tensorboard dependency) is not installed')
  writer = MetricsWriter(RunStore(str(tmp_path)), resume_step=0, tensorboard=True)
  for step in (1, 2, 3):
    writer.write(step, {'loss': 1.0 / step, 'lr': 0.5})
  writer.close()
  writer = MetricsWriter(RunStore(str(tmp_path)), resume_step=2, tensorboard=True)  # steps after 2 are written again
  writer.write(3, {'loss': 0.125})
  writer.close()
  assert _tensorboard_scalars(str(tmp_path)) == {
      ('loss', 1): 1.0, ('lr', 1): 0.5, ('loss', 2): 0.5, ('lr', 2): 0.5, ('loss', 3): 0.125}
  assert [r['step'] for r in RunStore(str(tmp_path)).read_metrics()] == [1, 2, 3]  # metrics.jsonl beside it, unchanged


def test_without_a_cluster_auto_detection_leaves_a_single_process(monkeypatch):
  """JAX already in use (this test process) or no cluster around: the run goes on as one process."""
  for name in ('JAX_NUM_PROCESSES', 'SLURM_NTASKS', 'OMPI_COMM_WORLD_SIZE'):
    monkeypatch.delenv(name, raising=False)
  jax.devices()
  distributed.initialize(load_config(os.path.join(CONFIGS, 'tiny.py')).distributed)
  assert not jax.distributed.is_initialized() and jax.process_count() == 1


def test_deterministic_gpu_reductions_are_an_xla_option_this_xla_knows():
  from mixri_jax.train.step import compiler_options
  assert compiler_options('gpu') == {} and compiler_options('tpu', deterministic_gpu=True) == {}
  options = compiler_options('gpu', deterministic_gpu=True)
  assert options == {'xla_gpu_deterministic_ops': True}
  # XLA refuses options it does not know ('No such compile option'); this one compiles (ignored on CPU).
  compiled = jax.jit(lambda x: x.sum(), compiler_options=options).lower(jnp.ones(3)).compile()
  assert float(compiled(jnp.ones(3))) == 3.0

"""`train_and_validate(config, workdir, dataset_dir)`: the training run (docs/TRAINING.md), from a fresh start or
from its last checkpoint, with metrics, validation, a progress bar and a guard against non-finite losses."""
import contextlib
import json
import time

import jax
import ml_collections
import numpy as np
from absl import logging
from jax.experimental import multihost_utils
from tqdm import tqdm

from mixri_jax import schema
from mixri_jax.config import check_values, differences
from mixri_jax.datasets.input.loader import DEVICE_KEYS, IteratorState, Loader
from mixri_jax.run_store import RunStore
from mixri_jax.train import checkpoints, distributed
from mixri_jax.train.metrics import MetricsWriter
from mixri_jax.train.state import TrainState
from mixri_jax.train.step import Recipe, recipe
from mixri_jax.train.workdir_lock import WorkdirLock, WorkdirLocked
from mixri_jax.user_errors import UserError


class NonFiniteError(UserError, FloatingPointError):
  """The loss or the gradient of a step is NaN or infinite: the run stops before anything saves that state."""


def _check_finite(step: int, metrics: dict, manager, abstract_state) -> None:
  """Raises NonFiniteError, once pending saves are complete, unless step `step`'s loss and gradient are finite.

  The checkpoint it names to resume from is the newest one that reads back equal to its checksums."""
  if np.isfinite(metrics['loss']) and np.isfinite(metrics['grad_norm']):
    return
  checkpoints.wait(manager)
  last, failing = checkpoints.last_verified_step(manager, abstract_state)
  kept = (f'the last good checkpoint is step {last} in {manager.directory} (verified against its checksums)'
          if last is not None else 'no checkpoint that verifies was saved yet')
  if failing:
    kept += f'; the newer checkpoints {failing} fail verification and will be set aside'
  raise NonFiniteError(f"step {step}: loss {metrics['loss']}, gradient norm {metrics['grad_norm']}; stopping, "
                       f'{kept}. Lower optim.learning_rate or set optim.grad_clip_norm, then resume.')


def validate(eval_step, params, loader: Loader, num_batches: int, mesh) -> dict:
  """Mean loss and loss terms over the first `num_batches` validation batches (held-out objects), as
  {'val_<name>': float}; the same batches at every evaluation, so the curve compares like with like."""
  totals = {}
  for index in range(num_batches):
    metrics = jax.device_get(eval_step(params, _to_device(loader.batch(index), mesh)))
    for name, value in metrics.items():
      totals[name] = totals.get(name, 0.0) + float(value) / num_batches
  return {f'val_{name}': value for name, value in totals.items()}


def _to_device(host_batch: dict, mesh) -> dict:
  """The entries of this process's batch that the model and the loss read, as the global batch on the mesh
  (points, K_crop and T_m2c stay on the host)."""
  return distributed.global_batch({key: host_batch[key] for key in DEVICE_KEYS}, mesh)


def _abstract_state(mesh, init, seed):
  sharding = distributed.replicated(mesh)
  return jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding),
                      jax.eval_shape(init, jax.random.PRNGKey(seed)))


def _start(config, manager, init, abstract, init_params=None) -> tuple[TrainState, int, IteratorState]:
  """The run's state, next batch index and data iterator state: from the newest verified checkpoint, else
  initialised, with `init_params` where given (the iterator state's `state` is None where there is none to
  restore)."""
  iterator = IteratorState()
  restored = checkpoints.restore_latest(manager, abstract, iterator)
  if restored is None:
    key = jax.random.PRNGKey(config.seed)  # init(key) reuses the trace of _abstract_state's eval_shape
    return (init(key) if init_params is None else init(key, init_params)), 0, iterator
  logging.info('resuming from step %d', int(restored[0].step))
  return (*restored, iterator)


class ConfigMismatch(ValueError):
  """A resumed run's config differs from its workdir's config.json in a field that must not change."""


def check_resume_config(config: ml_collections.ConfigDict, store: RunStore) -> None:
  """Raises ConfigMismatch, naming the fields, if the run has checkpoints and its config.json differs from
  `config` in a field a resumed run may not change (schema.may_change_on_resume: the fields of the role
  RESUMABLE); logs the fields that differ and may. Writes nothing."""
  saved_path, directory = store.config_path, store.checkpoints
  if not (saved_path.exists() and store.saved_steps()):
    return
  try:
    saved = store.read_config()  # a run recorded before a field's rename is read under the names now
  except ValueError as error:
    raise ConfigMismatch(f'{saved_path}: unreadable ({error}); the checkpoints beside it cannot be matched '
                         'to a config') from None
  differing = differences(saved, config)
  allowed = [n for n in differing if schema.may_change_on_resume(n)]
  refused = [n for n in differing if n not in allowed]
  describe = lambda names: '; '.join(f'{n}={differing[n][0]!r} there, {differing[n][1]!r} now' for n in names)
  if refused:
    raise ConfigMismatch(f'{saved_path}: the checkpoints in {directory} were trained with another config '
                         f'({describe(refused)}); resume with the same config, or start a new --workdir')
  if allowed:
    logging.warning('resuming with changed settings: %s', describe(allowed))


def train_and_validate(config: ml_collections.ConfigDict, workdir: str, dataset_dir: str, on_validation=None,
                       init_params=None) -> TrainState:
  """Trains MixRI for `config.total_steps` steps of `config.batch_size` global samples on the prepared dataset
  `dataset_dir` (its train and val splits; embedded.training_data(config) names or makes it); returns the last
  state.

  Writes WORKDIR/config.json, WORKDIR/metrics.jsonl (a record every `log_every` steps and at the end, with the
  validation loss every `validate_every` steps) and WORKDIR/checkpoints (every `checkpoint_every` steps and at the
  end). Started again with the same workdir, it resumes from the newest checkpoint and produces the same
  numbers as a run never stopped (docs/TRAINING.md).
  With `config.train_minutes` > 0 it stops after that much training time, and with `config.stop_at_step` > 0
  at that step, saving a checkpoint, with the schedule of the whole run: the same command without the limit
  later continues it.
  A run of several processes joins them first (distributed.initialize(config.distributed), before anything
  touches a JAX backend: train.py does).
  WORKDIR may be a local folder or any path etils.epath reads (gs://...). One run writes there at a time
  (WORKDIR/lock, workdir_lock.py): a second one raises WorkdirLocked. A resumed run whose config differs from
  WORKDIR/config.json in a field a resume may not change (schema.RESUMABLE) raises ConfigMismatch, before anything is written.
  Raises NonFiniteError when a step's loss or gradient is not finite.
  on_validation(params, step) -> dict, where given, runs with every validation on process 0 and its scalars
  go into that step's metrics record (train.py passes the BOP evaluation of `config.bop_evals`; training does not
  import evaluation).
  init_params, where given, replaces the fresh parameters of a run that starts at step 0 (a fine-tune: train.py
  passes those of `config.init_params`); a resumed run restores its own.
  """
  check_values(config)  # before anything is built, compiled or written
  mesh = distributed.data_mesh()
  distributed.check_batch_size(config.batch_size, mesh)
  is_main = jax.process_index() == 0
  store = RunStore(workdir)
  lock, refused = WorkdirLock(store), None
  if is_main:
    try:
      lock.acquire()
    except WorkdirLocked as error:
      refused = error
  if not _agree(refused is None):  # every process stops if process 0 could not lock
    raise refused or WorkdirLocked(f'{store}: process 0 could not take the lock (its log says who holds it)')
  try:
    check_resume_config(config, store)
    parts = recipe(config)
    init = parts.jit_init(mesh)
    abstract = _abstract_state(mesh, init, config.seed)
    manager = checkpoints.make_manager(store, config.keep_checkpoints)
    try:
      state, next_batch, iterator = _start(config, manager, init, abstract, init_params)
      if is_main:  # only once the config is known to fit the checkpoints
        store.write_config(config)
      return _train(config, store, dataset_dir, mesh, manager, abstract, state, next_batch, iterator, parts,
                    is_main, on_validation)
    finally:
      checkpoints.wait(manager)
      manager.close()
  finally:
    if is_main:
      lock.release()


def _loaders(config, dataset_dir) -> tuple[Loader, Loader]:
  """This process's training and validation loaders of the prepared dataset `dataset_dir`."""
  process = dict(process_index=jax.process_index(), process_count=jax.process_count(), dataset_dir=dataset_dir)
  return Loader(config, 'train', **process), Loader(config, 'val', **process)


class _Progress:
  """Each step's checks and record: its metrics fetched and checked (the NaN guard), the bar advanced, and at
  every `log_every` step (and the last) the record with the training rates since the previous one; time spent
  validating and saving is `pause`d out of the rates."""

  def __init__(self, config, manager, abstract, bar):
    self.config, self.manager, self.abstract, self.bar = config, manager, abstract, bar
    self.clock, self.clock_steps = time.perf_counter(), 0

  def finish(self, step, metrics) -> dict:
    """Checks step `step`'s metrics; returns its record, empty unless the step is a logging step."""
    metrics = {name: float(value) for name, value in jax.device_get(metrics).items()}
    _check_finite(step, metrics, self.manager, self.abstract)
    self.bar.update(1)
    self.clock_steps += 1
    if step % self.config.log_every and step != self.config.total_steps:
      return {}
    rate = self.clock_steps / (time.perf_counter() - self.clock)
    self.bar.set_postfix(loss=f"{metrics['loss']:.4f}", lr=f"{metrics['learning_rate']:.2e}")
    self.clock, self.clock_steps = time.perf_counter(), 0
    return {**metrics, 'steps_per_s': rate, 'samples_per_s': rate * self.config.batch_size}

  def pause(self, seconds: float) -> None:
    self.clock += seconds


def _validation(config, eval_step, params, val_loader, mesh, step, on_validation, is_main) -> dict:
  """The validation loss of step `step` and, on process 0, the scalars of on_validation where given."""
  scores = validate(eval_step, params, val_loader, config.validation_batches, mesh)
  if on_validation is not None and is_main:
    scores.update(on_validation(params, step))
  logging.info('step %d: %s', step, json.dumps(scores))
  return scores


def _train(config, store: RunStore, dataset_dir, mesh, manager, abstract, state, next_batch, iterator, parts: Recipe,
           is_main, on_validation=None):
  """The loop proper, from `state` (whose step is `next_batch`) and the data iterator state saved with it, to
  `config.total_steps`."""
  start_step, total = int(state.step), config.total_steps
  stop = min(config.stop_at_step, total) if config.stop_at_step > 0 else total
  if start_step >= stop:
    return state
  writer = MetricsWriter(store, start_step, enabled=is_main, tensorboard=config.tensorboard)
  train_loader, val_loader = _loaders(config, dataset_dir)
  eval_step = parts.jit_eval_step(mesh)
  with contextlib.closing(train_loader.iterate(next_batch, iterator)) as batches, contextlib.closing(writer):
    batch = _to_device(next(batches), mesh)
    # Compiled ahead of the loop, so that the first logged rates and the bar's ETA measure training only.
    compile_start = time.perf_counter()
    train_step = parts.jit_step(mesh)
    train_step = train_step.lower(state, batch).compile()
    logging.info('train step compiled in %.1f s', time.perf_counter() - compile_start)
    with tqdm(total=total, initial=start_step, unit='step', disable=not is_main, dynamic_ncols=True) as bar:
      progress = _Progress(config, manager, abstract, bar)
      # Steps are dispatched one ahead of their checks: step t's metrics are fetched (and checked) once step t + 1
      # is queued, so the host never leaves the device idle waiting on a scalar.
      pending = None
      deadline = time.perf_counter() + 60 * config.train_minutes if config.train_minutes else None
      for step in range(start_step + 1, total + 1):
        state, metrics = train_step(state, batch)
        if step < stop:  # the next batch is read and copied to the devices while this step runs
          batch = _to_device(next(batches), mesh)
        if pending is not None:
          writer.write(pending[0], progress.finish(*pending))
        pending = (step, metrics)
        stopping = step == stop or (deadline is not None and _agree(time.perf_counter() > deadline))
        validating = step % config.validate_every == 0
        saving = step % config.checkpoint_every == 0 or step == total or stopping
        if validating or saving:
          record = progress.finish(*pending)  # the state about to be used has to be known good first
          pending, paused = None, time.perf_counter()
          if validating:
            record.update(_validation(config, eval_step, state.params, val_loader, mesh, step, on_validation,
                                      is_main))
          writer.write(step, record)
          if saving:
            writer.flush()  # every record up to a checkpoint is kept with it
            checkpoints.save(manager, state, batches.state_at(step))
          progress.pause(time.perf_counter() - paused)  # validation and saving are not training time
        if stopping and step < total:
          logging.info('stopped by train_minutes (%g) or stop_at_step (%d) at step %d of %d: saved; the same '
                       'command without them continues', config.train_minutes, config.stop_at_step, step, total)
          break
  return state


def _agree(flag: bool) -> bool:
  """Process 0's `flag` on every process, so that all of them stop at the same step."""
  if jax.process_count() == 1:
    return flag
  return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))

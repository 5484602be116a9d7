"""`train_and_evaluate(config, workdir)`: the training run of SPEC 8, from a fresh start or from its last
checkpoint, with metrics, validation, a progress bar and a guard against non-finite losses."""
import contextlib
import functools
import json
import os
import time

import jax
import ml_collections
import numpy as np
from absl import logging
from jax.experimental import multihost_utils
from tqdm import tqdm

from mixri_jax.datasets import embedded
from mixri_jax.datasets.loader import Loader
from mixri_jax.model import MixRI
from mixri_jax.train import checkpoints, distributed
from mixri_jax.train.metrics import MetricsWriter
from mixri_jax.train.optimizer import learning_rate_schedule, make_optimizer
from mixri_jax.train.state import TrainState, init_train_state
from mixri_jax.train.step import jit_eval_step, jit_train_step, mixri_loss_fn


class NonFiniteError(FloatingPointError):
  """The loss or the gradient of a step is NaN or infinite: the run stops before anything saves that state."""


def _check_finite(step: int, metrics: dict, manager) -> None:
  """Raises NonFiniteError, once pending saves are complete, unless step `step`'s loss and gradient are finite."""
  if np.isfinite(metrics['loss']) and np.isfinite(metrics['grad_norm']):
    return
  manager.wait_until_finished()
  last = manager.latest_step()
  kept = f'the last good checkpoint is step {last} in {manager.directory}' if last is not None else \
      'no checkpoint was saved yet'
  raise NonFiniteError(f"step {step}: loss {metrics['loss']}, gradient norm {metrics['grad_norm']}; stopping, "
                       f'{kept}. Lower optim.learning_rate or set optim.grad_clip_norm, then resume.')


def validate(eval_step, params, loader: Loader, num_batches: int, mesh) -> dict:
  """Mean loss and loss terms over the first `num_batches` validation batches (held-out objects), as
  {'val_<name>': float}; the same batches at every evaluation, so the curve compares like with like."""
  totals = {}
  for index in range(num_batches):
    metrics = jax.device_get(eval_step(params, distributed.global_batch(loader.batch(index), mesh)))
    for name, value in metrics.items():
      totals[name] = totals.get(name, 0.0) + float(value) / num_batches
  return {f'val_{name}': value for name, value in totals.items()}


def _start(config, mesh, manager, init) -> tuple[TrainState, int]:
  """The run's state and next batch index: from the newest readable checkpoint, else freshly initialised."""
  rng = jax.random.PRNGKey(config.seed)
  sharding = distributed.replicated(mesh)
  abstract = jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding),
                          jax.eval_shape(init, rng))
  restored = checkpoints.restore_latest(manager, abstract)
  if restored is None:
    return init(rng), 0
  logging.info('resuming from step %d', int(restored[0].step))
  return restored


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> TrainState:
  """Trains MixRI for `config.total_steps` steps of `config.batch_size` global samples; returns the last state.

  Writes WORKDIR/config.json, WORKDIR/metrics.jsonl (a record every `log_every` steps and at the end, with the
  validation loss every `eval_every` steps) and WORKDIR/checkpoints (every `checkpoint_every` steps and at the
  end). Started again with the same workdir, it resumes from the newest checkpoint and produces the same
  numbers as a run never stopped (docs/TRAINING.md).
  With `config.train_minutes` > 0 it stops after that much training time, and with `config.stop_at_step` > 0
  at that step, saving a checkpoint, with the schedule of the whole run: the same command without the limit
  later continues it.
  Raises NonFiniteError when a step's loss or gradient is not finite.
  """
  distributed.initialize(config.distributed)
  mesh = distributed.data_mesh()
  distributed.check_batch_size(config.batch_size, mesh)
  is_main = jax.process_index() == 0
  if is_main:
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, 'config.json'), 'w') as f:
      f.write(config.to_json_best_effort(indent=2))

  model = MixRI(config.model)
  schedule = learning_rate_schedule(config.optim, config.total_steps)
  optimizer = make_optimizer(config.optim, schedule)
  loss_fn = mixri_loss_fn(model, config)
  init = jax.jit(functools.partial(init_train_state, model, optimizer, config),
                 out_shardings=distributed.replicated(mesh))
  manager = checkpoints.make_manager(workdir, config.keep_checkpoints)
  try:
    state, next_batch = _start(config, mesh, manager, init)
    return _train(config, workdir, mesh, manager, state, next_batch, loss_fn, optimizer, schedule, is_main)
  finally:
    manager.wait_until_finished()
    manager.close()


def _loaders(config) -> tuple[Loader, Loader]:
  """This process's training and validation loaders. The embedded data, when used, is made once by process 0
  before the others look for it."""
  if not config.data.dataset_dir:
    if jax.process_index() == 0:
      embedded.ensure_synthetic(config)
    multihost_utils.sync_global_devices('mixri_jax embedded data ready')
  process = dict(process_index=jax.process_index(), process_count=jax.process_count())
  return Loader(config, 'train', **process), Loader(config, 'val', **process)


def _train(config, workdir, mesh, manager, state, next_batch, loss_fn, optimizer, schedule, is_main):
  """The loop proper, from `state` (whose step is `next_batch`) to `config.total_steps`."""
  start_step, total = int(state.step), config.total_steps
  stop = min(config.stop_at_step, total) if config.stop_at_step > 0 else total
  if start_step >= stop:
    return state
  writer = MetricsWriter(workdir, start_step, enabled=is_main)
  train_loader, val_loader = _loaders(config)
  eval_step = jit_eval_step(mesh, loss_fn)
  with contextlib.closing(train_loader.iterate(next_batch)) as batches:
    batch = distributed.global_batch(next(batches), mesh)
    # Compiled ahead of the loop, so that the first logged rates and the bar's ETA measure training only.
    compile_start = time.perf_counter()
    train_step = jit_train_step(mesh, loss_fn, optimizer, schedule).lower(state, batch).compile()
    logging.info('train step compiled in %.1f s', time.perf_counter() - compile_start)
    with tqdm(total=total, initial=start_step, unit='step', disable=not is_main, dynamic_ncols=True) as bar:
      # Steps are dispatched one ahead of their checks: step t's metrics are fetched (and checked) once step t + 1
      # is queued, so the host never leaves the device idle waiting on a scalar.
      pending, clock, clock_steps = None, time.perf_counter(), 0

      def finish(step, metrics) -> dict:
        """Checks step `step`'s metrics; returns its record, empty unless the step is a logging step."""
        nonlocal clock, clock_steps
        metrics = {name: float(value) for name, value in jax.device_get(metrics).items()}
        _check_finite(step, metrics, manager)
        bar.update(1)
        clock_steps += 1
        if step % config.log_every and step != total:
          return {}
        rate = clock_steps / (time.perf_counter() - clock)
        bar.set_postfix(loss=f"{metrics['loss']:.4f}", lr=f"{metrics['learning_rate']:.2e}")
        clock, clock_steps = time.perf_counter(), 0
        return {**metrics, 'steps_per_s': rate, 'samples_per_s': rate * config.batch_size}

      deadline = time.perf_counter() + 60 * config.train_minutes if config.train_minutes else None
      for step in range(start_step + 1, total + 1):
        if step > start_step + 1:
          batch = distributed.global_batch(next(batches), mesh)
        state, metrics = train_step(state, batch)
        if pending is not None:
          writer.write(pending[0], finish(*pending))
        pending = (step, metrics)
        stopping = step == stop or (deadline is not None and _agree(time.perf_counter() > deadline))
        evaluate = step % config.eval_every == 0
        save = step % config.checkpoint_every == 0 or step == total or stopping
        if evaluate or save:  # the state about to be used has to be known good first
          record = finish(*pending)
          pending = None
          paused = time.perf_counter()
          if evaluate:
            scores = validate(eval_step, state.params, val_loader, config.eval_batches, mesh)
            logging.info('step %d: %s', step, json.dumps(scores))
            record.update(scores)
          writer.write(step, record)
          if save:
            checkpoints.save(manager, state)
          clock += time.perf_counter() - paused  # evaluation and saving are not training time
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

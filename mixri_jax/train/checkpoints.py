"""Checkpoints of a run in WORKDIR/checkpoints (orbax): periodic saves, the last few kept, automatic resume.

Each checkpoint holds the whole TrainState (params, optimiser state, step, base RNG) and, as JSON, the data
position (the index of the next global batch; the loader's batches are a pure function of (seed, index)).
Together they make a resumed run continue bit for bit where the saved one stood.
"""
import os
import shutil

import jax
import orbax.checkpoint as ocp
from absl import logging
from jax.experimental import multihost_utils

from mixri_jax.train.state import TrainState


def make_manager(workdir: str, keep: int) -> ocp.CheckpointManager:
  """The run's CheckpointManager, keeping the `keep` newest checkpoints.

  Saves are asynchronous (the arrays are copied to host memory, then written while training goes on) and
  atomic: orbax writes into a temporary directory and renames it when complete, so a run killed mid-save leaves
  only a temporary directory, which the next manager removes.
  """
  options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, cleanup_tmp_directories=True)
  return ocp.CheckpointManager(os.path.join(os.path.abspath(workdir), 'checkpoints'), options=options,
                               item_names=('state', 'data'))


def save(manager: ocp.CheckpointManager, state: TrainState) -> None:
  """Saves `state` under its step number, with the data position that goes with it."""
  step = int(jax.device_get(state.step))
  manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                             data=ocp.args.JsonSave({'next_batch': step})))


def _restore(manager: ocp.CheckpointManager, step: int, abstract_state: TrainState) -> tuple[TrainState, int]:
  restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state),
                                                           data=ocp.args.JsonRestore()))
  if int(jax.device_get(restored.state.step)) != step or restored.data['next_batch'] != step:
    raise ValueError(f'checkpoint {step} holds step {int(restored.state.step)} and data position '
                     f"{restored.data['next_batch']}")
  return restored.state, restored.data['next_batch']


def _set_aside(manager: ocp.CheckpointManager, steps: list[int]) -> None:
  """Moves unreadable checkpoints to checkpoints_unreadable/ (kept for inspection, out of the manager's way:
  the resumed run will save those step numbers again)."""
  if jax.process_index() == 0:
    directory = str(manager.directory)
    aside = directory + '_unreadable'
    os.makedirs(aside, exist_ok=True)
    for step in steps:
      target = os.path.join(aside, str(step))
      shutil.rmtree(target, ignore_errors=True)
      os.rename(os.path.join(directory, str(step)), target)
  multihost_utils.sync_global_devices('mixri_jax checkpoints set aside')
  manager.reload()


def restore_latest(manager: ocp.CheckpointManager, abstract_state: TrainState) -> tuple[TrainState, int] | None:
  """The newest readable checkpoint as (state, next batch index), or None when the run has none yet.

  `abstract_state` gives the structure, shapes, dtypes and shardings to restore to. A newest checkpoint that
  cannot be read (truncated or corrupt files) is reported, set aside, and the one before it is restored. If no
  checkpoint can be read the run stops rather than start over: that is a config that no longer matches the
  checkpoints (or a wholly damaged directory), and training from scratch would overwrite them.
  """
  unreadable = []
  for step in sorted(manager.all_steps(), reverse=True):
    try:
      state, next_batch = _restore(manager, step, abstract_state)
    # A damaged checkpoint fails in tensorstore, in JSON decoding or in the file system, each with its own
    # exception type: any failure to read this one is a reason to try the previous one.
    except Exception as error:  # pylint: disable=broad-except
      logging.warning('checkpoint %d in %s cannot be restored (%s: %s); trying the previous one', step,
                      manager.directory, type(error).__name__, str(error).splitlines()[0] if str(error) else '')
      unreadable.append((step, error))
      continue
    if unreadable:
      logging.warning('resuming from checkpoint %d; unreadable checkpoints %s moved to %s_unreadable', step,
                      [s for s, _ in unreadable], manager.directory)
      _set_aside(manager, [s for s, _ in unreadable])
    return state, next_batch
  if unreadable:
    raise RuntimeError(f'no checkpoint in {manager.directory} can be restored (steps '
                       f'{[s for s, _ in unreadable]}); does the config match the one they were saved with?'
                       ) from unreadable[0][1]
  return None

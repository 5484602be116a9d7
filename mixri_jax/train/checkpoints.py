"""Checkpoints of a run in WORKDIR/checkpoints (orbax): periodic saves, the last few kept, verified resume.

Each checkpoint holds the whole TrainState (params, optimiser state, step); as JSON, the data
position (the index of the next global batch; the loader's batches are a pure function of (seed, index)) and a
checksum of every array of the state, taken from the very values that are saved; and, in its `iterator` item,
each process's grain iterator state at that batch (grain's orbax handler, one JSON file per process, with its
own checksum: loader.IteratorState). Together they make a resumed
run continue bit for bit where the saved one stood, and a checkpoint whose bytes changed on disk is caught
when it is read, even where the file sizes and orbax's own metadata are intact. The format, its checksums and
the newest-readable fallback are checkpoint_format's, which the evaluation reads too.

WORKDIR may be any path etils.epath reads (a local folder or gs://...); its layout is run_store's.
"""
import contextlib
from typing import NamedTuple

import grain
import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from absl import logging
from etils import epath
from jax.experimental import multihost_utils

from mixri_jax import checkpoint_format
from mixri_jax.checkpoint_format import CorruptCheckpoint
from mixri_jax.datasets.input.loader import IteratorState
from mixri_jax.run_store import UNREADABLE, RunStore
from mixri_jax.train.state import TrainState
from mixri_jax.user_errors import UserError


class NoReadableCheckpoint(UserError, RuntimeError):
  """No checkpoint of a run can be restored and verified; the run stops rather than start over."""


class SaveFailed(UserError, RuntimeError):
  """A checkpoint could not be written (a full disk, a folder gone): the run stops, the saves before it intact.
  Orbax's threads have writes of the failed save still in flight, which print tracebacks as they land: the
  command line ends the process right after this error's line (user_errors.UserError.exits_at_once)."""
  exits_at_once = True


@contextlib.contextmanager
def _saving(manager: ocp.CheckpointManager, what: str):
  """Turns a failure of orbax's (asynchronous) saving, whatever layer it comes from, into one SaveFailed line."""
  try:
    yield
  except Exception as error:  # pylint: disable=broad-except  (tensorstore, the file system, orbax's threads)
    raise SaveFailed(f'{manager.directory}: {what} failed ({type(error).__name__}: '
                     f'{checkpoint_format.first_line(error)}); the checkpoints before it are intact: free space '
                     'or fix the folder, then resume') from error


def quiet_closed_loops(default):
  """A sys.unraisablehook (train.py sets it) that drops the "Event loop is closed" RuntimeErrors of a failed
  save's writes: orbax closes the event loop of a save that failed while its other writes are in flight, and
  each one's callback prints a traceback when it lands (SaveFailed says once what failed). Every other
  unraisable exception goes to `default`."""
  def hook(unraisable):
    error = unraisable.exc_value
    if not (isinstance(error, RuntimeError) and str(error) == 'Event loop is closed'):
      default(unraisable)
  return hook


def wait(manager: ocp.CheckpointManager) -> None:
  """Waits for the pending asynchronous save; SaveFailed where it failed."""
  with _saving(manager, 'saving a checkpoint'):
    manager.wait_until_finished()


def make_manager(store: RunStore, keep: int) -> ocp.CheckpointManager:
  """The CheckpointManager of the run `store` (WORKDIR/checkpoints), keeping the `keep` newest checkpoints.

  Saves are asynchronous (the arrays are copied to host memory, then written while training goes on) and
  atomic: orbax writes into a temporary directory and renames it when complete, so a run killed mid-save leaves
  only a temporary directory, which the next manager removes.
  """
  options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, cleanup_tmp_directories=True)
  return ocp.CheckpointManager(store.checkpoints, options=options,
                               item_names=checkpoint_format.ITEMS)


def checksums(state) -> dict:
  """{leaf path: digest} of every array of `state`: what a checkpoint records (checkpoint_format.checksums)."""
  return checkpoint_format.checksums(state)


def save(manager: ocp.CheckpointManager, state: TrainState, iterator: IteratorState | None = None) -> None:
  """Saves `state` under its step number, with the data position and the checksums that go with it, and the
  data iterator's state at that position when given. The arrays are written in the background: a failure to
  write them is a SaveFailed at the next `save` or `wait`."""
  step = int(jax.device_get(state.step))
  items = dict(state=ocp.args.StandardSave(state),
               data=ocp.args.JsonSave({'next_batch': step, 'checksums': checksums(state)}))
  if iterator is not None:
    if iterator.state['step'] != step:
      raise ValueError(f'the data iterator state is at step {iterator.state["step"]}, the train state at {step}')
    items['iterator'] = grain.checkpoint.CheckpointSave(item=iterator)
  # The previous save's failure, if any, surfaces here.
  with _saving(manager, f'saving checkpoint {step} (or the one before it)'):
    manager.save(step, args=ocp.args.Composite(**items))


class _KeyedState(NamedTuple):
  """A TrainState as saved when it also carried a base random key, which the step never used."""
  step: jax.Array
  params: object
  opt_state: object
  rng: jax.Array


def _saved_layout(manager: ocp.CheckpointManager, step: int, abstract_state: TrainState):
  """What checkpoint `step` is restored into: `abstract_state`, or for a checkpoint whose state has the old
  random key, the same with that key (restored, verified with its checksum, then dropped)."""
  saved = ocp.PyTreeCheckpointHandler().metadata(epath.Path(manager.directory) / str(step) / 'state').tree
  if 'rng' not in saved:
    return abstract_state
  sharding = getattr(abstract_state.step, 'sharding', None)
  return _KeyedState(*abstract_state, rng=jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=sharding))


def _restore(manager: ocp.CheckpointManager, step: int, abstract_state: TrainState,
             iterator: IteratorState | None = None) -> tuple[TrainState, int]:
  """Checkpoint `step` as (state, next batch index), verified against its checksums; raises if it is not.
  The data iterator's state, where the checkpoint has one, goes into `iterator` (None where it has none)."""
  items = dict(state=ocp.args.StandardRestore(_saved_layout(manager, step, abstract_state)),
               data=ocp.args.JsonRestore())
  target = IteratorState()
  if iterator is not None and (epath.Path(manager.directory) / str(step) / 'iterator').exists():
    items['iterator'] = grain.checkpoint.CheckpointRestore(item=target)
  restored = manager.restore(step, args=ocp.args.Composite(**items))
  if target.state is not None and target.state.get('step') != step:
    raise CorruptCheckpoint(f'checkpoint {step} holds a data iterator state of step {target.state.get("step")}')
  data = restored.data
  if int(jax.device_get(restored.state.step)) != step or data['next_batch'] != step:
    raise CorruptCheckpoint(f'checkpoint {step} holds step {int(restored.state.step)} and data position '
                            f"{data['next_batch']}")
  checkpoint_format.verify(data.get('checksums'), restored.state, f'checkpoint {step} in {manager.directory}')
  if iterator is not None:
    iterator.state = target.state
  return TrainState(*restored.state[:3]), data['next_batch']


def _set_aside(manager: ocp.CheckpointManager, steps: list[int]) -> None:
  """Moves unreadable or corrupt checkpoints to WORKDIR/checkpoints_unreadable/ (kept for inspection, out of the
  manager's way: the resumed run will save those step numbers again)."""
  if jax.process_index() == 0:
    directory = epath.Path(manager.directory)
    aside = directory.parent / UNREADABLE
    aside.mkdir(parents=True, exist_ok=True)
    for step in steps:
      target = aside / str(step)
      if target.exists():
        target.rmtree()
      (directory / str(step)).rename(target)
  multihost_utils.sync_global_devices('mixri_jax checkpoints set aside')
  manager.reload()


def _newest_verified(manager, abstract_state, iterator=None):
  """(step, (state, next batch), [(bad step, error)]) of the newest checkpoint that restores and verifies, and
  the newer ones that do not; step None when none does."""
  return checkpoint_format.newest_readable(manager.all_steps(),
                                           lambda step: _restore(manager, step, abstract_state, iterator),
                                           str(manager.directory), fatal=())


def restore_latest(manager: ocp.CheckpointManager, abstract_state: TrainState,
                   iterator: IteratorState | None = None) -> tuple[TrainState, int] | None:
  """The newest readable and verified checkpoint as (state, next batch index), or None when there is none yet.

  With `iterator`, the data iterator state saved with that checkpoint is restored into it (its `state` stays
  None for a checkpoint saved without one).

  `abstract_state` gives the structure, shapes, dtypes and shardings to restore to. A newer checkpoint that
  cannot be read (truncated or corrupt files) or whose arrays do not match their checksums is reported, set
  aside, and the one before it restored. If no checkpoint can be read the run stops rather than start over:
  that is a config that no longer matches the checkpoints (or a wholly damaged directory), and training from
  scratch would overwrite them.
  """
  step, restored, bad = _newest_verified(manager, abstract_state, iterator)
  if step is not None:
    if bad:
      logging.warning('resuming from checkpoint %d; checkpoints %s that cannot be restored moved to %s',
                      step, [s for s, _ in bad], epath.Path(manager.directory).parent / UNREADABLE)
      _set_aside(manager, [s for s, _ in bad])
    return restored
  if bad:
    newest = checkpoint_format.first_line(bad[0][1])
    raise NoReadableCheckpoint(f'no checkpoint in {manager.directory} can be restored (steps '
                               f'{[s for s, _ in bad]}; the newest: {newest}); does the config match the one they '
                               'were saved with?') from bad[0][1]
  return None


def last_verified_step(manager: ocp.CheckpointManager, abstract_state: TrainState) -> tuple[int | None, list]:
  """The newest checkpoint that reads back equal to its checksums, and the newer steps that do not.

  What a stopped run names as the checkpoint to resume from: one it has verified, not merely the newest."""
  step, _, bad = _newest_verified(manager, abstract_state)
  return step, [s for s, _ in bad]

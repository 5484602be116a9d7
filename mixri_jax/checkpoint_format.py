"""The two formats trained parameters are stored in, read and checked in one place.

A checkpoint (orbax, WORKDIR/checkpoints/STEP, written by train/checkpoints.py) holds the items ITEMS: 'state',
the whole TrainState; 'data', JSON {'next_batch': step, 'checksums': {leaf path: digest}}, the checksums taken
from the very values saved; and, where saved, 'iterator', the data iterator's state. A leaf's path is its
jax.tree_util.keystr in the TrainState, so the params' leaves are PARAMS_KEY + their path inside the params.

A params file (PATH.msgpack, shipped in pretrained/) is flax.serialization.msgpack_serialize of the params pytree;
PATH.json beside it records its provenance and the sha256 of its bytes (pretrained.py writes both).

Both are read verified: a checkpoint's arrays against their recorded checksums, a params file against its
sha256, and either against the shapes and dtypes the model expects (`check_params_fit`). `newest_readable` is the
one fallback over a folder of checkpoints: the newest that reads and verifies, the newer ones that do not.
"""
import hashlib
import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp
from absl import logging
from flax import serialization
from jax.experimental import multihost_utils

from mixri_jax.files import atomic_write, open_binary

ITEMS = ('state', 'data', 'iterator')
PARAMS_KEY = '.params'


class CorruptCheckpoint(ValueError):
  """A checkpoint whose arrays read back differently from the checksums recorded when it was saved."""


class ParamsMismatch(ValueError):
  """Params that do not fit the model built from the config: another model, not a damaged file."""


def first_line(error: BaseException) -> str:
  """The first line of an exception's message ('' for none): what a warning or a one-line error shows."""
  return str(error).splitlines()[0] if str(error) else ''


def host_array(leaf) -> np.ndarray:
  """The whole value of one leaf on this host (a replicated array from its first local copy)."""
  if isinstance(leaf, jax.Array):
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      leaf = jax.random.key_data(leaf)
    if not leaf.is_fully_addressable:
      if leaf.sharding.is_fully_replicated:
        return np.asarray(leaf.addressable_data(0))
      return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
  return np.asarray(jax.device_get(leaf))


def digest(array) -> str:
  """The checksum of one array: blake2b of its dtype, shape and bytes, as hex."""
  array = np.ascontiguousarray(host_array(array))
  hashed = hashlib.blake2b(f'{array.dtype.str}{array.shape}'.encode(), digest_size=16)
  hashed.update(array.tobytes())
  return hashed.hexdigest()


def checksums(tree, prefix: str = '') -> dict:
  """{prefix + leaf path: digest} of every array of `tree` (a TrainState: the keys a checkpoint records; its
  params with prefix PARAMS_KEY: the same keys)."""
  return {prefix + jax.tree_util.keystr(path): digest(leaf)
          for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def verify(recorded: dict | None, tree, source: str, prefix: str = '') -> None:
  """Raises CorruptCheckpoint naming `source` where an array of `tree` differs from its checksum in `recorded`
  (the 'checksums' of a checkpoint's data item; every key when prefix is '', else those under `prefix`). With
  no checksums recorded (a checkpoint of an older version) it logs that `tree` is unverified."""
  if recorded is None:
    logging.warning('%s has no checksums (saved by an older version): restored unverified', source)
    return
  actual = checksums(tree, prefix)
  if prefix:
    recorded = {name: value for name, value in recorded.items() if name.startswith(prefix)}
  differing = sorted(name for name in set(recorded) | set(actual) if recorded.get(name) != actual.get(name))
  if differing:
    raise CorruptCheckpoint(f'{source}: {len(differing)} of {len(actual)} arrays differ from the checksums '
                            f'recorded when it was saved (the first: {differing[0]})')


def newest_readable(steps, restore, source: str, fatal=(ParamsMismatch,)):
  """(step, restore(step), [(newer step, error)]) for the newest of `steps` that `restore` reads and verifies;
  (None, None, [(step, error)] of all) where none does. An exception of a `fatal` type (a config that does
  not fit, not a damaged file) is raised at once; any other is logged and the step before it tried."""
  bad = []
  for step in sorted(steps, reverse=True):
    try:
      return step, restore(step), bad
    except fatal:
      raise
    # A damaged checkpoint fails in tensorstore, in JSON decoding, in the file system or in its checksums,
    # each with its own exception type: any failure to read this one is a reason to try the previous one.
    except Exception as error:  # pylint: disable=broad-except
      logging.warning('%s/%d cannot be read (%s: %s); trying the one before it', source, step,
                      type(error).__name__, first_line(error))
      bad.append((step, error))
  return None, None, bad


def leaf_types(tree) -> dict:
  """{'encoder/stem/kernel': (shape, dtype or None), ...} of a tree of arrays, abstract arrays or orbax array
  metadata."""
  def describe(leaf):
    dtype = getattr(leaf, 'dtype', None)
    return tuple(leaf.shape), None if dtype is None else np.dtype(dtype)
  return {'/'.join(str(getattr(k, 'key', k)) for k in path): describe(leaf)
          for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def check_params_fit(saved, expected, source: str, section: str = 'config.model') -> None:
  """Raises ParamsMismatch naming `source` and the first leaf where the params `saved` (a tree, or the
  metadata of one) differ from `expected` (those of the model the config's `section` builds) in name, shape or
  dtype."""
  have, want = leaf_types(saved) if isinstance(saved, dict) else {}, leaf_types(expected)
  def describe(leaf):
    if leaf is None:
      return 'absent'
    shape, dtype = leaf
    return f'{"" if dtype is None else dtype}{list(shape)}'
  for name in sorted(set(have) | set(want)):
    there, here = have.get(name), want.get(name)
    if (there is None or here is None or there[0] != here[0]
        or (there[1] is not None and here[1] is not None and there[1] != here[1])):
      raise ParamsMismatch(f'{source}: its params do not fit {section} (is this the config they were trained '
                           f'with?): {name} is {describe(there)} there, {describe(here)} here')


def read_only_manager(directory: str) -> ocp.CheckpointManager:
  """A CheckpointManager over a run's checkpoints that reads their 'state' and 'data' items and never writes,
  removes or moves anything (an evaluation may run beside the training that saves them)."""
  return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True),
                               item_handlers={'state': ocp.PyTreeCheckpointHandler(),
                                              'data': ocp.JsonCheckpointHandler()})


def restore_params(manager: ocp.CheckpointManager, step: int, abstract):
  """The params of checkpoint `step` alone (a partial restore, to the shapes, dtypes and shardings of
  `abstract`), checked against them (ParamsMismatch) and against the checksums the trainer recorded
  (CorruptCheckpoint)."""
  source = f'{manager.directory}/{step}'
  check_params_fit(manager.item_metadata(step)['state'].tree['params'], abstract, source)
  item = {'params': abstract}
  restored = manager.restore(step, args=ocp.args.Composite(
      state=ocp.args.PyTreeRestore(item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item),
                                   partial_restore=True),
      data=ocp.args.JsonRestore()))
  params = restored.state['params']
  verify((restored.data or {}).get('checksums'), params, source, prefix=PARAMS_KEY)
  return params


def info_path(path: str) -> str:
  """The provenance JSON beside a params file: PATH with .json for its extension."""
  return os.path.splitext(path)[0] + '.json'


def params_bytes(params) -> bytes:
  """The bytes of a params file: msgpack of the params pytree as numpy arrays."""
  return serialization.msgpack_serialize(jax.tree.map(np.asarray, jax.device_get(params)))


def write_params_file(path: str, data: bytes, info: dict) -> None:
  """Writes the params file `path` (`data`, from params_bytes) and its provenance JSON `info` beside it, each
  whole or not at all, the JSON first: a failure between the two leaves the old params beside a JSON whose
  sha256 refuses them (or no params at all), never params without their provenance."""
  atomic_write(info_path(path), lambda f: f.write((json.dumps(info, indent=2) + '\n').encode()))
  atomic_write(path, lambda f: f.write(data))


def read_params_file(path: str, expected, sha256: str | None = None, section: str = 'config.model'):
  """The params pytree of the params file `path`, checked against its recorded `sha256` (where given) and
  against `expected`, those of the model of the config's `section` (check_params_fit). ValueError naming the
  file for a damaged or foreign file."""
  with open_binary(path) as f:
    data = f.read()
  if sha256 and hashlib.sha256(data).hexdigest() != sha256:
    raise ValueError(f'{path}: its sha256 differs from the one {os.path.basename(info_path(path))} records (a '
                     'damaged or replaced file)')
  try:
    params = serialization.msgpack_restore(data)
  except Exception as error:  # pylint: disable=broad-except  (msgpack raises its own types for bad bytes)
    raise ValueError(f'{path}: not a msgpack params file ({type(error).__name__})') from None
  check_params_fit(params, expected, path, section)
  return params

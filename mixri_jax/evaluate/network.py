"""The network at test time: MixRI's parameters from any source (`load_params`: a params file, a training run's
newest readable checkpoint or one step of it, or a random initialisation where explicitly allowed), and its
forward pass and encoder as padded jitted batches. Local paths and gs:// alike (etils.epath).
"""
import functools
import hashlib
import os

import jax
import ml_collections
from absl import logging
from etils import epath

from mixri_jax import checkpoint_format
from mixri_jax.batch import initial_params
from mixri_jax.config import check_trained_config, frozen_fields
from mixri_jax.evaluate.batching import PaddedJit, eval_devices
from mixri_jax.files import exists, load_json
from mixri_jax.model import MixRI
from mixri_jax.run_store import RunStore


# What the network's parameters are made of: the model and the shapes of its inputs (batch.zero_model_inputs).
PARAMS_FIELDS = ('image_size', 'model', 'data.num_refs', 'data.num_points')


def init_params(config: ml_collections.ConfigDict):
  """Random parameters of config's network seeded by config.seed: those of step 0 of a run with that seed
  (batch.initial_params; test.random_init, tests and benchmarks)."""
  return _jitted_init(frozen_fields(config, PARAMS_FIELDS))(jax.random.PRNGKey(config.seed))


def params_shapes(config: ml_collections.ConfigDict):
  """The parameter tree of config's network as ShapeDtypeStructs, from the one traced `init_params`."""
  return jax.eval_shape(_jitted_init(frozen_fields(config, PARAMS_FIELDS)), jax.random.PRNGKey(0))


@functools.lru_cache(maxsize=8)
def _jitted_init(fields: ml_collections.FrozenConfigDict):
  """The jitted initialisation of PARAMS_FIELDS' network, made (and traced) once per process."""
  model = MixRI(fields.model)
  # The zero inputs are constants of the jitted function: XLA then drops the forward pass that init traces,
  # which halves the compile time.
  return jax.jit(lambda rng: initial_params(model, fields, rng))


def load_params(source: str, config: ml_collections.ConfigDict, step: int | None = None):
  """(params, step) of `config`'s network from `source`, whatever it is (as big_vision's load_params):
  - a params file (PATH.msgpack, or any file; its provenance JSON beside it: `read_params`; step None);
  - one checkpoint of a run, WORKDIR/checkpoints/STEP;
  - anything else is a training run's WORKDIR: its newest readable checkpoint, or checkpoint `step`
    (`restore_params`, whose FileNotFoundError names a WORKDIR without checkpoints; -1 for a random
    initialisation there where config.test.random_init is set).
  Local or gs://."""
  checkpoint = RunStore.of_checkpoint(source)
  if checkpoint is not None:
    if step is not None and step != checkpoint[1]:
      raise ValueError(f'{source}: a checkpoint of step {checkpoint[1]}, but step {step} was asked for')
    return restore_params(config, str(checkpoint[0]), checkpoint[1])
  if not (source.endswith('.msgpack') or (exists(source) and not epath.Path(source).is_dir())):
    return restore_params(config, source, step)
  if step is not None:
    raise ValueError(f'{source}: a params file has no steps; a step is read from a training run\'s workdir')
  if not exists(source):
    raise FileNotFoundError(f'{source}: no such params file')
  return read_params(source, config), None


def read_params(path: str, config: ml_collections.ConfigDict):
  """The params pytree of the params file `path`, checked against the model built from `config` (every name,
  shape and dtype) and, where the JSON beside it records them, against its sha256 and the model config they
  were trained with and crop size (config.check_trained_config). ValueError naming the file on a mismatch; a
  logged warning where the JSON records another image_size than config's."""
  info, sha256 = checkpoint_format.info_path(path), None
  if exists(info):
    recorded = load_json(info)
    sha256 = recorded.get('sha256')
    check_trained_config(recorded, config, info)
  expected = params_shapes(config)
  return checkpoint_format.read_params_file(path, expected, sha256)


def restore_params(config: ml_collections.ConfigDict, workdir: str, step: int | None = None):
  """The params of checkpoint `step` in WORKDIR/checkpoints, or of the newest readable one, and its step.

  Only the params are read (partial restore), so the evaluation config must match the training config's model
  section (checked against WORKDIR/config.json: config.check_trained_config), not its optimiser; they are
  verified against the checksums the trainer recorded with them (checkpoint_format.restore_params). Without
  `step`, a newest checkpoint that cannot be read or verified (a save cut short, flipped bytes) is passed over
  with a warning for the one before it, as a resuming run does; with `step`, that checkpoint or a ValueError
  naming it. The directory is opened read-only: an evaluation running
  beside the training never removes or moves the trainer's saves. With no checkpoint: a random initialisation
  (step -1) when config.test.random_init is set, else FileNotFoundError naming the directory.
  """
  store = RunStore(workdir)
  directory = os.fspath(store.checkpoints)
  has_checkpoints = bool(store.saved_steps())  # listed as it is now: the training may have saved more
  recorded = store.read_config() if has_checkpoints else None
  if recorded is not None:
    check_trained_config(recorded, config, str(store.config_path))
  steps = []
  if has_checkpoints:
    manager = checkpoint_format.read_only_manager(directory)
    steps = sorted(manager.all_steps(), reverse=True)
  if step is not None and step not in steps:
    raise FileNotFoundError(f'{directory}: no checkpoint of step {step} (steps there: {sorted(steps) or "none"})')
  if not steps:
    if config.test.random_init:
      logging.warning('%s: no checkpoint; evaluating a randomly initialised network (test.random_init)', directory)
      return init_params(config), -1
    raise FileNotFoundError(f'{directory}: no checkpoint to evaluate (train first, or set '
                            '--config.test.random_init=True to evaluate an untrained network)')
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  abstract = jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device),
                          params_shapes(config))
  restore = lambda candidate: checkpoint_format.restore_params(manager, candidate, abstract)
  if step is not None:
    params = _restore_named(restore, step, directory)
  else:
    step, params, bad = checkpoint_format.newest_readable(steps, restore, directory)
    if step is None:
      oldest, error = bad[-1]
      raise ValueError(f'{directory}: no checkpoint can be read (steps {sorted(steps)}; the oldest, {oldest}: '
                       f'{type(error).__name__}: {checkpoint_format.first_line(error)})') from error
  logging.info('restored the params of step %d from %s', step, directory)
  return params, step


def _restore_named(restore, step: int, directory: str):
  """restore(step), where a failure to read the checkpoint that was asked for by its step is a ValueError
  naming it (whatever layer of orbax or tensorstore it failed in)."""
  try:
    return restore(step)
  except (checkpoint_format.ParamsMismatch, checkpoint_format.CorruptCheckpoint):
    raise
  except Exception as error:  # pylint: disable=broad-except  (as in checkpoint_format.newest_readable)
    raise ValueError(f'{directory}/{step}: cannot be read ({type(error).__name__}: '
                     f'{checkpoint_format.first_line(error)})') from error


def inference_model(config: ml_collections.ConfigDict) -> MixRI:
  """MixRI as evaluated: config.model, its soft-argmax radius replaced by test.softargmax_radius where that is set
  (the window is a test-time choice: it has no parameters)."""
  model_config = config.model.copy_and_resolve_references()
  model_config.softargmax_radius = config.test.softargmax_radius or model_config.softargmax_radius
  return MixRI(model_config)


class Network:
  """MixRI's forward pass and encoder over any number of samples, padded to config.test.batch_sizes and split
  over config.test.devices local devices (0: all).

  predict(query [B, R, R, 3] uint8, refs [B, S, R, R, 3] uint8, ref_uv [B, S, N, 2], ref_occ [B, S, N])
    -> {'uv': [B, N, 2] crop pixels, 'occ_prob': [B, N] sigmoid(occ_logit)} numpy;
  encode(images [B, R, R, 3] uint8) -> [B, R/8, R/8, D] float32 invariant features, numpy (the references'
    features of config.test.cache_reference_features too: MixRI.encode_references is f_enc per view);
  match(query, ref_features [B, S, R/8, R/8, D], ref_uv, ref_occ) -> predict's outputs from encoded references.
  """

  def __init__(self, config: ml_collections.ConfigDict, params):
    model = inference_model(config)

    def forward(params, query, refs, ref_uv, ref_occ):
      outputs = model.apply({'params': params}, query, refs, ref_uv, ref_occ)
      return {'uv': outputs['uv'], 'occ_prob': jax.nn.sigmoid(outputs['occ_logit'])}

    def encode(params, images):
      return model.apply({'params': params}, images, method=MixRI.encode)

    def match(params, query, ref_features, ref_uv, ref_occ):
      outputs = model.apply({'params': params}, query, ref_features, ref_uv, ref_occ, method=MixRI.match)
      return {'uv': outputs['uv'], 'occ_prob': jax.nn.sigmoid(outputs['occ_logit'])}

    self._model_json = inference_model(config).config.to_json()
    devices = eval_devices(config.test.devices)
    self.predict = PaddedJit(forward, params, config.test.batch_sizes, devices)
    self.encode = PaddedJit(encode, params, config.test.batch_sizes, devices)
    self.match = PaddedJit(match, params, config.test.batch_sizes, devices)
    self.digest = self._weights_digest(params)

  def _weights_digest(self, params) -> str:
    """What these weights compute, as a short hex string: the model config and every array's checksum (it
    names the on-disk reference features, config.test.reference_feature_dir)."""
    digest = hashlib.blake2b(self._model_json.encode(), digest_size=8)
    for leaf in jax.tree.leaves(params):
      digest.update(checkpoint_format.digest(leaf).encode())
    return digest.hexdigest()

  def set_params(self, params) -> None:
    """Other weights of the same model: the compiled batch shapes are kept."""
    self.digest = self._weights_digest(params)
    self.predict.set_params(params)
    self.encode.set_params(params)
    self.match.set_params(params)


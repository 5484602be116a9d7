"""The model's inputs of the Batch contract (docs/DESIGN.md) at a config's sizes, for init, compilation and
summaries: the one definition of their shapes and dtypes."""
import jax
import jax.numpy as jnp
import ml_collections

MODEL_INPUTS = ('query', 'refs', 'ref_uv', 'ref_occ')  # the order of MixRI.__call__'s arguments


def model_input_shapes(config: ml_collections.ConfigDict, batch_size: int = 1) -> tuple[jax.ShapeDtypeStruct, ...]:
  """(query [B, R, R, 3] uint8, refs [B, S, R, R, 3] uint8, ref_uv [B, S, N, 2] float32, ref_occ [B, S, N]
  float32) at R = config.image_size, S = config.data.num_refs, N = config.data.num_points."""
  size, refs, points = config.image_size, config.data.num_refs, config.data.num_points
  return (jax.ShapeDtypeStruct((batch_size, size, size, 3), jnp.uint8),
          jax.ShapeDtypeStruct((batch_size, refs, size, size, 3), jnp.uint8),
          jax.ShapeDtypeStruct((batch_size, refs, points, 2), jnp.float32),
          jax.ShapeDtypeStruct((batch_size, refs, points), jnp.float32))


def zero_model_inputs(config: ml_collections.ConfigDict, batch_size: int = 1) -> tuple[jax.Array, ...]:
  """Zero arrays of `model_input_shapes`, for `MixRI.init`."""
  return tuple(jnp.zeros(shape.shape, shape.dtype) for shape in model_input_shapes(config, batch_size))


def initial_params(model, config: ml_collections.ConfigDict, rng: jax.Array):
  """Fresh params of `model` (MixRI) for config's input shapes from the key `rng`: the params of step 0 of a
  run seeded with it (train/state.py) and of an untrained network at test time (evaluate/network.py). The key
  is split first, as the runs that also kept a base random key in their state split it."""
  params_rng, _ = jax.random.split(rng)
  return model.init({'params': params_rng}, *zero_model_inputs(config))['params']


def train_batch_shapes(config: ml_collections.ConfigDict, batch_size: int) -> dict[str, jax.ShapeDtypeStruct]:
  """What the train step reads of a batch: the model inputs, plus the query's ground truth that the loss
  reads (query_uv [B, N, 2] float32 crop pixels, query_occ [B, N] float32)."""
  shapes = dict(zip(MODEL_INPUTS, model_input_shapes(config, batch_size)))
  shapes['query_uv'] = jax.ShapeDtypeStruct((batch_size, config.data.num_points, 2), jnp.float32)
  shapes['query_occ'] = jax.ShapeDtypeStruct((batch_size, config.data.num_points), jnp.float32)
  return shapes

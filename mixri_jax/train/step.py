"""One pure training step and one pure validation step, and their jitted, sharded forms.

The step only maps (state, global batch) to (next state, metrics): no logging, no host callbacks, no NaN checks
(those live in the loop, outside jit), so the same function runs on one CPU or on every device of every host.
"""
import dataclasses
import functools
from typing import Callable

import jax
import ml_collections
import optax
from jax.sharding import Mesh

from mixri_jax import flops
from mixri_jax.config import frozen_fields
from mixri_jax.losses import mixri_loss
from mixri_jax.model import MixRI
from mixri_jax.train.distributed import data_sharded, replicated
from mixri_jax.train.optimizer import learning_rate_schedule, make_optimizer
from mixri_jax.train.state import TrainState, init_train_state

# loss_fn(params, batch) -> (scalar loss, {name: scalar}): the only thing the step knows about the model.
LossFn = Callable[..., tuple[jax.Array, dict]]


def mixri_loss_fn(model, config: ml_collections.ConfigDict) -> LossFn:
  """The paper's objective (paper 3.5) as a LossFn: MixRI's forward pass on the batch, then `mixri_loss`."""

  def loss_fn(params, batch):
    # MixRI's forward pass draws no random numbers (no dropout); the augmentations are the loader's.
    outputs = model.apply({'params': params}, batch['query'], batch['refs'], batch['ref_uv'], batch['ref_occ'])
    return mixri_loss(outputs, batch, config.loss, config.image_size, config.model.softargmax_temperature)

  return loss_fn


def train_step(state: TrainState, batch: dict, *, loss_fn: LossFn, optimizer: optax.GradientTransformation,
               schedule: optax.Schedule) -> tuple[TrainState, dict]:
  """One AdamW update on the global batch.

  Returns the next state and the metrics of this update: the loss and its terms on `batch` (before the update),
  `grad_norm` (global L2 norm of the gradients, before clipping) and the `learning_rate` applied.
  """
  (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch)
  updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics = {**terms, 'loss': loss, 'grad_norm': optax.tree.norm(grads),
             'learning_rate': schedule(state.step)}
  return TrainState(state.step + 1, params, opt_state), metrics


def eval_step(params, batch: dict, *, loss_fn: LossFn) -> dict:
  """The loss and its terms on `batch` without updating anything (validation)."""
  loss, terms = loss_fn(params, batch)
  return {**terms, 'loss': loss}


def compiler_options(platform: str, deterministic_gpu: bool = False) -> dict:
  """XLA options for a train step on `platform` ('cpu', 'gpu', ...).

  On CPU, XLA's default scheduler orders the program for concurrency and keeps many more buffers alive than
  the step needs (the forward's activations and, in the backward, the per-tap input windows of the CPU
  convolution kernel, mixri_jax/model/kernels.py). Its memory-optimised scheduler keeps far fewer at the same
  speed (docs/BENCHMARKS.md, "Train step").

  On GPU, some reductions (atomics in scatter-adds, autotuned convolution and matmul algorithms) may sum in a
  different order from run to run; `deterministic_gpu` (config.deterministic_gpu) turns on XLA's
  `xla_gpu_deterministic_ops`, which the bitwise-exact resume of docs/TRAINING.md needs there.
  """
  if platform == 'cpu':
    return {'xla_cpu_scheduler_type': 'CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED'}
  if platform == 'gpu' and deterministic_gpu:
    return {'xla_gpu_deterministic_ops': True}
  return {}


# The config fields a train step is made of. A recipe sees these alone (config.frozen_fields), so the runs of one
# process that agree on them (a resumed run, a run stopped at another step, a fine-tune of the same network)
# share one recipe, and JAX traces and compiles its steps once; a field the step reads and this list lacks fails
# at once, it never goes stale.
STEP_FIELDS = ('image_size', 'total_steps', 'deterministic_gpu', 'model', 'loss', 'optim', 'data.num_refs',
               'data.num_points')


@dataclasses.dataclass(frozen=True, eq=False)
class Recipe:
  """What a MixRI train step is made of, built from a config in this one place (`recipe`): the model, the
  learning-rate schedule, the optimiser and the loss, and their jitted forms over a mesh, each made once.
  train.py's loop, aot.py, the benchmarks and the tests build their steps and states from it."""
  config: ml_collections.FrozenConfigDict  # the STEP_FIELDS of the config it was built from
  model: MixRI
  schedule: optax.Schedule
  optimizer: optax.GradientTransformation
  loss_fn: LossFn
  _jitted: dict = dataclasses.field(default_factory=dict, init=False, repr=False)

  def init(self, rng, params=None) -> TrainState:
    """The state at step 0 (`init_train_state`): fresh params from `rng`, or `params`."""
    return init_train_state(self.model, self.optimizer, self.config, rng, params)

  def step(self, state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    """`train_step` of this recipe, unjitted."""
    return train_step(state, batch, loss_fn=self.loss_fn, optimizer=self.optimizer, schedule=self.schedule)

  def _once(self, name: str, mesh: Mesh, make):
    if (name, mesh) not in self._jitted:
      self._jitted[name, mesh] = make()
    return self._jitted[name, mesh]

  def jit_init(self, mesh: Mesh):
    """`init` jitted, its state replicated over `mesh`."""
    return self._once('init', mesh, lambda: jax.jit(self.init, out_shardings=replicated(mesh)))

  def jit_step(self, mesh: Mesh):
    """`jit_train_step` of this recipe over `mesh`, with the config's XLA options."""
    return self._once('step', mesh, lambda: jit_train_step(mesh, self.loss_fn, self.optimizer, self.schedule,
                                                           self.config.deterministic_gpu))

  def jit_eval_step(self, mesh: Mesh):
    """`jit_eval_step` of this recipe's loss over `mesh`."""
    return self._once('eval', mesh, lambda: jit_eval_step(mesh, self.loss_fn))

  def flops(self, state, batch: dict) -> float:
    """FLOPs of one step on the global `batch`, counted on its jaxpr (mixri_jax/flops.py): the same figure on
    every backend, with nothing lowered or compiled. state and batch may be abstract, with or without
    shardings."""
    unsharded = lambda tree: jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype), tree)
    return flops.count(self.step, unsharded(state), unsharded(batch))


def recipe(config: ml_collections.ConfigDict) -> Recipe:
  """The train step's parts for `config`: MixRI(config.model), the schedule of config.optim over
  config.total_steps, its AdamW and the paper's loss; the same Recipe for every config of the same STEP_FIELDS."""
  return _recipe(frozen_fields(config, STEP_FIELDS))


@functools.lru_cache(maxsize=8)
def _recipe(config: ml_collections.FrozenConfigDict) -> Recipe:
  model = MixRI(config.model)
  schedule = learning_rate_schedule(config.optim, config.total_steps)
  return Recipe(config, model, schedule, make_optimizer(config.optim, schedule), mixri_loss_fn(model, config))


def jit_train_step(mesh: Mesh, loss_fn: LossFn, optimizer: optax.GradientTransformation,
                   schedule: optax.Schedule, deterministic_gpu: bool = False):
  """`train_step` jitted over `mesh`: state replicated and donated, batch sharded on 'data', metrics replicated.

  Only the inputs and outputs carry shardings; XLA's partitioner propagates them through the model and inserts
  the all-reduce of the gradients, which is what makes the result independent of the device count.
  """
  step = lambda state, batch: train_step(state, batch, loss_fn=loss_fn, optimizer=optimizer, schedule=schedule)
  return jax.jit(step, in_shardings=(replicated(mesh), data_sharded(mesh)),
                 out_shardings=(replicated(mesh), replicated(mesh)), donate_argnums=0,
                 compiler_options=compiler_options(mesh.devices.flat[0].platform, deterministic_gpu))


def jit_eval_step(mesh: Mesh, loss_fn: LossFn):
  """`eval_step` jitted over `mesh`: params replicated (not donated), batch sharded on 'data'."""
  step = lambda params, batch: eval_step(params, batch, loss_fn=loss_fn)
  return jax.jit(step, in_shardings=(replicated(mesh), data_sharded(mesh)), out_shardings=replicated(mesh))

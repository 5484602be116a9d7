"""Training the refiner (the paper's Table 5) with MegaPose's recipe on a MegaPose-GSO dataset:

  python train_refiner.py --config configs/refiner_cpu.py --workdir runs/refiner_cpu
  python train_refiner.py --config configs/refiner_cpu.py --workdir runs/refiner_cpu --export OUT.msgpack

Each step draws config.refiner_train.batch_size visible instances (visib_fract >= min_visib_fract) of the
dataset's images, a pure function of (config.seed, step), and perturbs their ground-truth poses as MegaPose
does: a rotation with each Euler angle drawn from N(0, rotation_std_deg) and a translation offset from
N(0, translation_std_m) per axis. The refiner then runs for n iterations unrolled, n growing from 1 to
refiner_train.iterations over the first iterations_warmup steps: each iteration's input is rendered at the
previous iteration's output (refine/views.py), which is not differentiated through (MegaPose detaches it), and
the step minimises the sum over the iterations of MegaPose's disentangled point-matching loss
(`disentangled_loss`). BatchNorm uses each batch's statistics and updates the running ones (refine/network.py).

The run's state is train/state.TrainState with `params` holding both variable collections {'params',
'batch_stats'} (the optimiser sees 'params'); checkpoints, their checksums and the workdir lock are the MixRI
trainer's (train/checkpoints.py, train/workdir_lock.py), and metrics.jsonl is written by train/metrics.py. A
killed run resumes from its newest verified checkpoint exactly: the samples depend only on the step. At the
end, or with --export from a workdir, the variables are written as a refiner params file (refine/params.py)
that test.refiner takes.
"""
import functools
import json
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from absl import logging
from tqdm import tqdm

from mixri_jax.datasets.formats.megapose_gso import MegaPoseGSO
from mixri_jax.geometry import rotations
from mixri_jax.refine import params as refiner_params
from mixri_jax.refine import views
from mixri_jax.refine.network import Refiner, init_variables
from mixri_jax.refine.update import rotation_from_6d, update_poses
from mixri_jax.run_store import RunStore
from mixri_jax.train import checkpoints
from mixri_jax.train.metrics import MetricsWriter
from mixri_jax.train.state import TrainState
from mixri_jax.train.workdir_lock import WorkdirLock

LOSS_POINTS = 512  # object points per sample in the loss


def disentangled_loss(outputs, K_crop, T_in, T_gt, points):
  """MegaPose's disentangled point-matching loss about the reference point t_ref = T_in's translation, mean
  over the batch: the mean L1 distance of the object's points [B, P, 3] under three poses from those under
  T_gt [B, 4, 4]: the predicted rotation with the true translation; the true rotation with the predicted image
  position (vx, vy) at the true depth; the true rotation with the true image position at the predicted depth
  (vz). Each isolates one part of the update (refine/update.py), so none can trade off against another."""
  dR = rotation_from_6d(outputs[:, 0:6])
  R_in, t_in = T_in[:, :3, :3], T_in[:, :3, 3]
  R_gt, t_gt = T_gt[:, :3, :3], T_gt[:, :3, 3]
  focal = jnp.stack([K_crop[:, 0, 0], K_crop[:, 1, 1]], axis=-1)
  image_xy = outputs[:, 6:8] / focal + t_in[:, 0:2] / t_in[:, 2:3]
  z_pred = outputs[:, 8:9] * t_in[:, 2:3]
  t_xy = jnp.concatenate([image_xy * t_gt[:, 2:3], t_gt[:, 2:3]], axis=-1)
  t_z = jnp.concatenate([t_gt[:, 0:2] / t_gt[:, 2:3] * z_pred, z_pred], axis=-1)
  truth = jnp.einsum('bij,bpj->bpi', R_gt, points) + t_gt[:, None]

  def distance(R, t):
    return jnp.mean(jnp.abs(jnp.einsum('bij,bpj->bpi', R, points) + t[:, None] - truth))
  return distance(dR @ R_in, t_gt) + distance(R_gt, t_xy) + distance(R_gt, t_z)


def perturb(T_gt: np.ndarray, rng: np.random.Generator, config) -> np.ndarray:
  """MegaPose's initial pose around the truth (module docstring)."""
  c = config.refiner_train
  angles = np.radians(rng.normal(0.0, c.rotation_std_deg, 3))
  noise = rotations.axis_angle_to_matrix(np.array([angles[0], 0, 0])) @ \
      rotations.axis_angle_to_matrix(np.array([0, angles[1], 0])) @ \
      rotations.axis_angle_to_matrix(np.array([0, 0, angles[2]]))
  T = np.array(T_gt, np.float64)
  T[:3, :3] = noise @ T[:3, :3]
  T[:3, 3] += rng.normal(0.0, 1.0, 3) * np.asarray(c.translation_std_m, np.float64)
  return T


def iterations_at(step: int, config) -> int:
  """The unrolled iterations of `step`: 1 at the start, growing linearly to refiner_train.iterations at
  refiner_train.iterations_warmup steps."""
  c = config.refiner_train
  if c.iterations_warmup <= 0:
    return c.iterations
  return int(min(c.iterations, 1 + step * c.iterations // c.iterations_warmup))


class Samples:
  """The dataset's images held in memory (rgb, K, the visible instances' ids and poses), their meshes loaded on
  first use, and each step's draws."""

  def __init__(self, root: str, config, progress: bool = True):
    self.data, self.config = MegaPoseGSO(root), config
    self.images, self.instances = [], []
    for shard in tqdm(self.data.shards, desc='reading shards', disable=not progress):
      for scene in self.data.iter_shard(shard):
        kept = [(i.obj_id, i.T_m2c) for i in scene.instances
                if i.visib_fract >= config.refiner_train.min_visib_fract and i.obj_id in self.data.objects]
        self.instances += [(len(self.images), k) for k in range(len(kept))]
        self.images.append((scene.rgb, scene.K, kept))
    if not self.instances:
      raise ValueError(f'{root}: no instance with visib_fract >= {config.refiner_train.min_visib_fract} to train on')
    self._meshes = {}

  def mesh(self, obj_id: int):
    """(the mesh, its frame points, LOSS_POINTS of its vertices) of object `obj_id`."""
    if obj_id not in self._meshes:
      mesh = self.data.load_mesh(obj_id)
      vertices = np.asarray(mesh.vertices, np.float64)
      loss_points = vertices[np.linspace(0, len(vertices) - 1, LOSS_POINTS).astype(int)]
      self._meshes[obj_id] = (mesh, views.object_points(mesh), loss_points)
    return self._meshes[obj_id]

  def draw(self, step: int):
    """[(rgb, K, obj_id, T_gt, T_init)] * batch_size of `step`: a pure function of (config.seed, step)."""
    rng = np.random.default_rng([self.config.seed, 7, step])
    drawn = []
    while len(drawn) < self.config.refiner_train.batch_size:
      image, k = self.instances[rng.integers(len(self.instances))]
      rgb, K, kept = self.images[image]
      obj_id, T_gt = kept[k]
      drawn.append((rgb, K, obj_id, T_gt, perturb(T_gt, rng, self.config)))
    return drawn


def _inputs(samples: Samples, drawn, poses, config):
  """(inputs [B, H, W, C], K_crop [B, 3, 3]) at `poses`; a pose that cannot be rendered (behind the camera,
  empty) is put back to its truth's for this iteration (a zero update to learn)."""
  inputs, cameras = [], []
  for (rgb, K, obj_id, T_gt, _), T in zip(drawn, poses):
    mesh, points, _ = samples.mesh(obj_id)
    try:
      x, K_crop = views.refiner_input(rgb, K, mesh, points, T, config.refiner)
    except views.HypothesisError:
      x, K_crop = views.refiner_input(rgb, K, mesh, points, T_gt, config.refiner)
    inputs.append(x)
    cameras.append(K_crop)
  return np.stack(inputs), np.stack(cameras)


def make_optimizer(config) -> optax.GradientTransformation:
  """Adam with a linear warm-up and cosine decay, the gradient norm clipped (refiner_train.*)."""
  c = config.refiner_train
  schedule = optax.warmup_cosine_decay_schedule(0.0, c.learning_rate, c.warmup_steps, max(c.steps, c.warmup_steps + 1))
  return optax.chain(optax.clip_by_global_norm(c.grad_clip_norm), optax.adam(schedule))


def refiner_loss_fn(refiner_config):
  """(params, batch_stats, inputs, K_crop, T_in, T_gt, points) -> (loss, (outputs, batch_stats)): the refiner of
  `refiner_config` in training mode (BatchNorm on the batch's statistics) and disentangled_loss."""
  model = Refiner(refiner_config)

  def loss_fn(params, batch_stats, inputs, K_crop, T_in, T_gt, points):
    outputs, updates = model.apply({'params': params, 'batch_stats': batch_stats}, inputs, train=True,
                                   mutable=['batch_stats'])
    return disentangled_loss(outputs, K_crop, T_in, T_gt, points), (outputs, updates['batch_stats'])
  return loss_fn


def make_grad_fn(config):
  """jitted (params, batch_stats, inputs, K_crop, T_in, T_gt, points) -> ((loss, (outputs, batch_stats)), grads)
  of config.refiner's network (one per layout in a process: a resumed run in the same process compiles nothing)."""
  return _grad_fn(config.refiner.to_json())


@functools.lru_cache(maxsize=4)
def _grad_fn(refiner_json: str):
  return jax.jit(jax.value_and_grad(refiner_loss_fn(ml_collections.ConfigDict(json.loads(refiner_json))),
                                    has_aux=True))


def iteration_step(config, optimizer):
  """The device work of one unrolled iteration as one pure function, for compiling ahead of time (aot.py):
  (params, batch_stats, opt_state, inputs, K_crop, T_in, T_gt, points) -> (params, batch_stats, opt_state, loss),
  the gradient of that iteration's loss applied. (The trainer sums the iterations' gradients before the update.)"""
  grad = jax.value_and_grad(refiner_loss_fn(config.refiner), has_aux=True)

  def step(params, batch_stats, opt_state, inputs, K_crop, T_in, T_gt, points):
    (loss, (_, batch_stats)), grads = grad(params, batch_stats, inputs, K_crop, T_in, T_gt, points)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), batch_stats, opt_state, loss
  return step


def make_update(optimizer):
  """jitted (params, opt_state, grads) -> (params, opt_state): one optimiser step."""
  def update(params, opt_state, grads):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state
  return jax.jit(update)


_add = jax.jit(lambda a, b: jax.tree.map(jnp.add, a, b))


def train_step(state: TrainState, samples: Samples, grad_fn, update, config):
  """One update: the step's draws refined for iterations_at(step) unrolled iterations (module docstring), the
  gradients of the iterations summed. Returns (the next state, its mean loss over the iterations)."""
  step = int(state.step)
  drawn = samples.draw(step)
  T_gt = np.stack([d[3] for d in drawn]).astype(np.float32)
  points = np.stack([samples.mesh(d[2])[2] for d in drawn]).astype(np.float32)
  poses = [d[4] for d in drawn]
  params, batch_stats = state.params['params'], state.params['batch_stats']
  total, losses = None, []
  for _ in range(iterations_at(step, config)):
    inputs, cameras = _inputs(samples, drawn, poses, config)
    T_in, cameras = np.stack(poses).astype(np.float32), cameras.astype(np.float32)
    (loss, (outputs, batch_stats)), grads = grad_fn(params, batch_stats, inputs, cameras, T_in, T_gt, points)
    total = grads if total is None else _add(total, grads)
    losses.append(float(loss))
    moved = np.asarray(update_poses(T_in, cameras, outputs, T_in[:, :3, 3]), np.float64)
    poses = [T if np.isfinite(T).all() and T[2, 3] > views.MIN_DEPTH_M else truth
             for T, truth in zip(moved, T_gt.astype(np.float64))]
  params, opt_state = update(params, state.opt_state, total)
  return TrainState(state.step + 1, {'params': params, 'batch_stats': batch_stats}, opt_state), float(np.mean(losses))


IDENTITY_UPDATE = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # 6D identity, no image motion, depth ratio 1
HEAD_SCALE = 0.01  # a fresh head's weights, scaled: its outputs start near IDENTITY_UPDATE


def initial_state(config, optimizer) -> TrainState:
  """Step 0: the refiner's variables (refiner_train.init_params, a refiner params file, or fresh from
  config.seed) and a fresh optimiser state. A fresh refiner's head starts near the identity update (its bias
  IDENTITY_UPDATE, its weights scaled by HEAD_SCALE), so that training starts from a refiner that leaves poses
  as they are rather than from random updates (a choice of ours; MegaPose's head starts at torch's default)."""
  if config.refiner_train.init_params:
    variables = refiner_params.load(config.refiner_train.init_params, config.refiner)
  else:
    variables = jax.tree.map(np.asarray, init_variables(config.refiner, config.seed))
    head = variables['params']['pose_fc']
    head['kernel'] = head['kernel'] * HEAD_SCALE
    head['bias'] = np.asarray(IDENTITY_UPDATE, head['bias'].dtype)
  variables = jax.tree.map(jnp.asarray, dict(variables))
  return TrainState(jnp.zeros((), jnp.int32), variables, jax.jit(optimizer.init)(variables['params']))


def export(state: TrainState, config, path: str) -> dict:
  """Writes the state's variables as a refiner params file (refine/params.py) with what made them."""
  info = {'refiner': refiner_params.refiner_fields(config.refiner), 'step': int(state.step),
          'refiner_train': json.loads(config.refiner_train.to_json()), 'seed': config.seed}
  return refiner_params.save(path, jax.device_get(state.params), info)


def train(config: ml_collections.ConfigDict, workdir: str, dataset_dir: str, progress: bool = True) -> TrainState:
  """Trains to refiner_train.steps on the MegaPose-GSO folder `dataset_dir`, resuming from the workdir's newest
  verified checkpoint; exports WORKDIR/refiner.msgpack at the end. Returns the final state."""
  c = config.refiner_train
  store = RunStore(workdir)
  with WorkdirLock(store):
    optimizer, grad_fn = make_optimizer(config), make_grad_fn(config)
    update = make_update(optimizer)
    state = initial_state(config, optimizer)
    manager = checkpoints.make_manager(store, c.keep_checkpoints)
    restored = checkpoints.restore_latest(manager, state)
    if restored is not None:
      state = restored[0]
      logging.info('resuming from step %d', int(state.step))
    samples = Samples(dataset_dir, config, progress)
    metrics = MetricsWriter(store, int(state.step))
    bar = tqdm(total=c.steps, initial=int(state.step), desc='refiner', unit='step', disable=not progress)
    while int(state.step) < c.steps:
      began = time.perf_counter()
      state, loss = train_step(state, samples, grad_fn, update, config)
      step = int(state.step)
      metrics.write(step, {'loss': loss, 'iterations': iterations_at(step - 1, config),
                           'step_s': time.perf_counter() - began})
      bar.update(1)
      bar.set_postfix(loss=f'{loss:.4f}')
      if step % c.checkpoint_every == 0 or step == c.steps:
        metrics.flush()  # every record up to a checkpoint is kept with it
        checkpoints.save(manager, state)
    checkpoints.wait(manager)
    metrics.close()
    export(state, config, str(store.refiner_params))
  return state


def fixed_batch_losses(config, dataset_dir: str, steps: int, progress: bool = True) -> list:
  """The loss of each of `steps` training steps on one fixed batch (the draws of step 0, every step, at one
  iteration), from a fresh state: whether the step can learn at all. A sound step drives it towards zero
  (bench/accuracy/refiner_fixed_batch.py, tests/test_refiner_training.py), so that a run which does not beat the
  identity update lacks data and steps rather than a working step."""
  config = config.copy_and_resolve_references()
  config.refiner_train.iterations = 1
  samples = Samples(dataset_dir, config, progress)
  fixed = samples.draw(0)
  samples.draw = lambda step: fixed
  optimizer = make_optimizer(config)
  state, grad_fn, update = initial_state(config, optimizer), make_grad_fn(config), make_update(optimizer)
  losses = []
  for _ in tqdm(range(steps), desc='one batch', unit='step', disable=not progress):
    state, loss = train_step(state, samples, grad_fn, update, config)
    losses.append(loss)
  return losses


def export_newest(config, workdir: str, path: str) -> dict:
  """Writes the newest verified checkpoint of `workdir` as the refiner params file `path`."""
  manager = checkpoints.make_manager(RunStore(workdir), config.refiner_train.keep_checkpoints)
  restored = checkpoints.restore_latest(manager, initial_state(config, make_optimizer(config)))
  if restored is None:
    raise ValueError(f'{workdir}: no checkpoint to export')
  return export(restored[0], config, path)

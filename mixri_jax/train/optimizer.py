"""The optimiser (supp. A.8): AdamW after optional gradient clipping, with a warm-up then a selectable schedule."""
import math

import jax.numpy as jnp
import ml_collections
import optax

from mixri_jax.config import check_value


def learning_rate_schedule(optim: ml_collections.ConfigDict, total_steps: int) -> optax.Schedule:
  """Returns step -> learning rate: linear warm-up over `optim.warmup_steps`, then `optim.schedule`.

  The warm-up reaches lr * (step + 1) / warmup_steps at step `step`, so the very first update already moves the
  parameters (a ramp that starts at exactly 0 would spend step 0 on nothing). After the warm-up the rate stays at
  `optim.learning_rate` ('constant') or decays to 0 at `total_steps` ('cosine', 'linear').
  """
  check_value('optim.schedule', optim.schedule)
  peak = optim.learning_rate
  warmup = optim.warmup_steps
  decay_steps = max(total_steps - warmup, 1)

  def schedule(step):
    step = jnp.asarray(step, jnp.float32)
    rate = peak * jnp.minimum(1.0, (step + 1.0) / warmup) if warmup > 0 else jnp.full((), peak)
    if optim.schedule == 'constant':
      return rate
    progress = jnp.clip((step - warmup) / decay_steps, 0.0, 1.0)
    if optim.schedule == 'cosine':
      return rate * 0.5 * (1.0 + jnp.cos(math.pi * progress))
    return rate * (1.0 - progress)

  return schedule


def make_optimizer(optim: ml_collections.ConfigDict, schedule: optax.Schedule) -> optax.GradientTransformation:
  """AdamW (betas `optim.b1`/`optim.b2`, decoupled weight decay on every parameter, as torch.optim.AdamW) driven
  by `schedule`, behind a global-norm clip of `optim.grad_clip_norm` when that is positive."""
  adamw = optax.adamw(schedule, b1=optim.b1, b2=optim.b2, weight_decay=optim.weight_decay)
  if optim.grad_clip_norm > 0:
    return optax.chain(optax.clip_by_global_norm(optim.grad_clip_norm), adamw)
  return adamw

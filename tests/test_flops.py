"""FLOPs counted on the jaxpr (mixri_jax/flops.py): exact on a matmul and a convolution, a scan's body times its
length, the same train-step count whether the mixer's iterations are scanned or unrolled, close to XLA's own
cost analysis of the unrolled step, and no use of that analysis, which the CUDA plugin leaves empty."""
import jax
import jax.numpy as jnp
import pytest

from mixri_jax import flops
from mixri_jax.config import load_config
from mixri_jax.train.step import recipe
from random_batch import random_batch


def test_a_matmul_and_a_convolution_count_two_flops_per_multiply_add():
  a, b = jnp.ones((3, 5, 7)), jnp.ones((3, 7, 9))
  assert flops.count(lambda a, b: jnp.einsum('bij,bjk->bik', a, b), a, b) == 2 * 3 * 5 * 7 * 9
  x, kernel = jnp.ones((4, 16, 16, 8)), jnp.ones((3, 3, 8, 12))
  conv = lambda x, kernel: jax.lax.conv_general_dilated(x, kernel, (2, 2), ((1, 1), (1, 1)),
                                                        dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  forward = 2 * (4 * 8 * 8 * 12) * (3 * 3 * 8)
  assert flops.count(conv, x, kernel) == forward
  # The backward: an input gradient over the dilated output gradient and a kernel gradient, each the forward's.
  assert flops.count(jax.grad(lambda x, kernel: conv(x, kernel).sum(), argnums=(0, 1)), x, kernel) == 3 * forward


def test_a_scan_counts_its_body_once_per_iteration_and_a_cond_its_larger_branch():
  body = lambda c, _: (c @ c, None)
  assert flops.count(lambda a: jax.lax.scan(body, a, None, length=5)[0], jnp.ones((8, 8))) == 5 * 2 * 8 ** 3
  branches = lambda p, a: jax.lax.cond(p, lambda a: a @ a @ a, lambda a: a, a)
  assert flops.count(branches, True, jnp.ones((8, 8))) == 2 * 2 * 8 ** 3


def _step_and_inputs(overrides):
  config = load_config('configs/tiny.py', {'model.kernels': 'xla', 'model.mixer_iters': 2, 'model.sap_iters': 2,
                                           **overrides})
  parts = recipe(config)
  return parts, jax.eval_shape(parts.init, jax.random.key(0)), random_batch(config, batch_size=2)


@pytest.mark.slow  # traces the whole train step three times
def test_the_train_step_count_is_the_same_scanned_or_unrolled_and_near_xlas_cost_analysis(monkeypatch):
  parts, state, batch = _step_and_inputs({'model.iterations': 'unroll'})
  xla_flops = jax.jit(parts.step).lower(state, batch).cost_analysis()['flops']
  # The CUDA plugin's client returns no cost analysis: the count must not need one.
  monkeypatch.setattr(jax.stages.Lowered, 'cost_analysis', lambda self: None)
  monkeypatch.setattr(jax.stages.Compiled, 'cost_analysis', lambda self: None)
  count = parts.flops(state, batch)
  scanned, scanned_state, scanned_batch = _step_and_inputs({'model.iterations': 'scan'})
  assert count == scanned.flops(scanned_state, scanned_batch)
  # XLA also counts element-wise work (a few percent here): within 10%, which a forgotten backward or a loop
  # counted once (a third, a half of the count) would leave far behind.
  assert count == pytest.approx(xla_flops, rel=0.1)

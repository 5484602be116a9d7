"""Shared fixtures."""
import jax
import pytest


@pytest.fixture(scope='module')
def fast_compiles():
  """For compile-bound modules: skip XLA's expensive optimisation passes (the results are the same)."""
  previous = jax.config.read('jax_disable_most_optimizations')
  jax.config.update('jax_disable_most_optimizations', True)
  yield
  jax.config.update('jax_disable_most_optimizations', previous)

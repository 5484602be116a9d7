"""JAX's persistent compilation cache for the entry points: a second evaluation, prediction or demo of the same
shapes reads its executables from disk instead of compiling them again (docs/BENCHMARKS.md, "Evaluation").

The cache lies in $MIXRI_JAX_COMPILATION_CACHE, by default $XDG_CACHE_HOME/mixri-jax/jax (~/.cache/...);
MIXRI_JAX_COMPILATION_CACHE='' turns it off. JAX keys each entry by the computation, the compile options, the
JAX and XLA versions and the devices, so an entry is never served to another program or machine.
"""
import os

import jax

from mixri_jax.files import user_cache_dir

ENVIRONMENT = 'MIXRI_JAX_COMPILATION_CACHE'


def use_persistent_cache() -> str:
  """Points JAX's persistent compilation cache at the directory above (every executable that took 0.5 s or
  more to compile is kept); returns it, '' where the environment turns the cache off."""
  directory = os.environ.get(ENVIRONMENT, user_cache_dir('jax'))
  if directory:
    jax.config.update('jax_compilation_cache_dir', directory)
    jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.5)
    jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)
  return directory

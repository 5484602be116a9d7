"""Shared fixtures, and the `slow` marker: `make test` runs everything, `make test-fast` (pytest -m 'not slow')
leaves out the tests marked `@pytest.mark.slow` (a whole module: `pytestmark`), each with the reason beside it:
they train, compile full networks or start processes."""
import os
import shutil

# The suite runs on the CPU. With libtpu installed (the `aot` extra, for ahead-of-time TPU compilation) JAX
# would otherwise probe for TPU hardware in every process, subprocesses included.
os.environ.setdefault('JAX_PLATFORMS', 'cpu')

import jax  # noqa: E402
import pytest


@pytest.fixture(scope='module')
def fast_compiles():
  """For compile-bound modules: skip XLA's expensive optimisation passes (the results are the same)."""
  import train_runs
  with train_runs.quick_compilations():
    yield


def _session_dir(tmp_path_factory):
  """A folder of this test session shared by all its processes: the session's own temporary root under
  pytest-xdist (each worker's lies below it), this process's otherwise."""
  base = tmp_path_factory.getbasetemp()
  return base.parent if os.environ.get('PYTEST_XDIST_WORKER') else base


@pytest.fixture(scope='session')
def train_cache(tmp_path_factory):
  """The session's persistent compilation cache, shared by its test processes and the train.py runs they start
  (tests/train_runs.py): a program one of them compiled, the others load."""
  path = _session_dir(tmp_path_factory) / 'jax_cache'
  path.mkdir(exist_ok=True)
  return str(path)


@pytest.fixture(scope='session', autouse=True)
def compilation_cache(train_cache):  # pylint: disable=redefined-outer-name
  """Every test compiles through the session's cache: many build the tiny network's programs anew (a new
  Network, a new jitted function), which then load what an earlier test compiled. It changes how fast the
  numbers come, never which (JAX keys an entry by the program, its compile options and the versions)."""
  jax.config.update('jax_compilation_cache_dir', train_cache)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)
  jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)


@pytest.fixture(scope='session')
def command_env(train_cache):  # pylint: disable=redefined-outer-name
  """The environment of a command of the repository run in a subprocess: the CPU, the session's compilation
  cache and XLA's quick compilations, as the train.py runs have (tests/train_runs.py)."""
  import train_runs
  return train_runs.env(train_cache)


@pytest.fixture(scope='session')
def train_reference(tmp_path_factory, train_cache):  # pylint: disable=redefined-outer-name
  """One uninterrupted single-process, single-device train.py run (its `run`) of the tiny config for
  train_runs.STEPS steps, which the train.py tests compare with: (workdir, per-step losses). Made once per
  session, in the first test process that asks (the others wait for it on a lock and read the same run)."""
  import fcntl
  import train_runs
  root = _session_dir(tmp_path_factory)
  workdir = root / 'train_reference'
  with open(root / 'train_reference.lock', 'w') as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    if not (root / 'train_reference.done').exists():
      shutil.rmtree(workdir, ignore_errors=True)  # a run cut short by a failed process
      train_runs.train_here(str(workdir))
      (root / 'train_reference.done').touch()
  return str(workdir), train_runs.losses(str(workdir))


# The test files that take longest, first: pytest-xdist hands files to its workers in collection order, so the
# long ones start at once and the short ones fill in around them (tests/test_train_resume.py waits for the
# reference run tests/test_train_runs.py makes, so it comes a little later, as does tests/test_train_gcs.py).
LONGEST_FIRST = ('test_train_runs.py', 'test_demo.py', 'test_model.py', 'test_train_resume.py', 'test_train_gcs.py',
                 'test_kernels.py', 'test_aot.py', 'test_train_learns.py')


def pytest_collection_modifyitems(items):
  order = {name: rank for rank, name in enumerate(LONGEST_FIRST)}
  items.sort(key=lambda item: order.get(os.path.basename(str(item.fspath)), len(order)))


def pytest_configure(config):
  config.addinivalue_line('markers', 'slow: trains, compiles a whole network or starts processes; make test-fast '
                          'leaves it out')


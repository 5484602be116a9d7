"""What the tests of train.py share (test_train_runs.py, test_train_resume.py, test_train_gcs.py): the tiny
config's settings, train.py in this process (`train_here`: its `run`) and, for the runs that need processes of
their own (a run killed, a job of two processes), its command line (`command`, `train_two_processes`) in the
environment of one persistent compilation cache (`env`); the fixtures of that cache and of the reference run
they compare with are conftest.py's `train_cache` and `train_reference`.

The runs read their batches in-process (data.num_workers = 0: no worker process to start); the killed run reads
them from a worker process, as by default, and still ends with the reference's losses (the loader makes the
same batches with any number of workers). Every run shares one persistent compilation cache, so runs of the
same program after the first load it instead of compiling it; the runs in one test process share their traced
and compiled steps too (train/step.py's recipes); `jax_disable_most_optimizations` keeps the first compilations
short. These only change how fast the numbers come, not which numbers: every run compares against the one
reference run, and subprocess and in-process runs against each other.
"""
import contextlib
import functools
import importlib.util
import io
import json
import logging
import os
import socket
import subprocess
import sys

import jax

from mixri_jax.config import load_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS, EVERY = 48, 16  # checkpoints and validation at 16, 32, 48
TINY = os.path.join(ROOT, 'configs', 'tiny.py')
SETTINGS = {'total_steps': STEPS, 'checkpoint_every': EVERY, 'keep_checkpoints': 3, 'log_every': 1,
            'validate_every': EVERY, 'optim.schedule': 'constant', 'data.num_workers': 0}
WORKER = {'data.num_workers': 1}  # the default: batches from a grain worker process, the same batches
SHORT = {'total_steps': 5}  # the constant schedule makes these 5 steps a prefix of the reference's


def env(cache, devices=1):
  """This process's environment for a command of the repository (train.py, eval.py, ...) on `devices` CPU
  devices, compiling into `cache` with XLA's quick compilations."""
  variables = {k: v for k, v in os.environ.items() if not k.startswith(('JAX_', 'XLA_', 'SLURM_', 'OMPI_'))}
  variables.update(JAX_PLATFORMS='cpu', JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS='0',
             JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES='0', JAX_DISABLE_MOST_OPTIMIZATIONS='1',
             XLA_FLAGS=f'--xla_force_host_platform_device_count={devices}')
  return variables


def command(workdir, settings=None):
  """train.py's command line for the tiny config with SETTINGS and `settings`."""
  flags = [f'--config.{name}={value}' for name, value in {**SETTINGS, **(settings or {})}.items()]
  return [sys.executable, os.path.join(ROOT, 'train.py'), f'--workdir={workdir}', '--config', TINY, *flags]


@functools.cache
def _train_py():
  """train.py as a module of this process (its flags are defined only when it runs as a script)."""
  spec = importlib.util.spec_from_file_location('train_py', os.path.join(ROOT, 'train.py'))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


@contextlib.contextmanager
def quick_compilations():
  """XLA's expensive optimisation passes skipped meanwhile in this process, as `env` skips them in a subprocess
  (jax_disable_most_optimizations: the same numbers, sooner)."""
  previous = jax.config.read('jax_disable_most_optimizations')
  jax.config.update('jax_disable_most_optimizations', True)
  try:
    yield
  finally:
    jax.config.update('jax_disable_most_optimizations', previous)


@contextlib.contextmanager
def _logs():
  """What this process logs at INFO and above meanwhile, as the text train.py would print."""
  stream, root = io.StringIO(), logging.getLogger()
  handler, level = logging.StreamHandler(stream), root.level
  root.addHandler(handler)
  root.setLevel(logging.INFO)
  try:
    yield stream
  finally:
    root.removeHandler(handler)
    root.setLevel(level)


def train_here(workdir, settings=None):
  """Runs train.py's `run` in this process on the tiny config with SETTINGS and `settings` ({dotted: value}) as
  its subprocess runs them (jax_disable_most_optimizations, as in their environment); returns its log."""
  config = load_config(TINY, {**SETTINGS, **(settings or {})})
  with quick_compilations(), _logs() as log:
    _train_py().run(config, workdir)
  return log.getvalue()


def records(workdir):
  with open(os.path.join(workdir, 'metrics.jsonl')) as f:
    return [json.loads(line) for line in f]


def losses(workdir):
  return [r['loss'] for r in records(workdir) if 'loss' in r]


def train_two_processes(workdir, cache, settings=None, devices=1):
  """Runs train.py as two processes of one job, of `devices` CPU devices each, to the end."""
  with socket.socket() as s:  # a free port for the coordinator
    s.bind(('localhost', 0))
    port = s.getsockname()[1]
  workers = [subprocess.Popen(command(workdir, {**(settings or {}), 'distributed.num_processes': 2,
                                               'distributed.coordinator_address': f'localhost:{port}',
                                               'distributed.process_id': i}),
                              env=env(cache, devices), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
  errors = [worker.communicate(timeout=600)[1] for worker in workers]
  assert [worker.returncode for worker in workers] == [0, 0], errors[0][-3000:] + errors[1][-3000:]

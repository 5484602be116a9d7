"""What the tests of train.py in subprocesses share (test_train_runs.py, test_train_resume.py): the tiny config's
command line and the environment of one persistent compilation cache; the fixtures of that cache and of the
reference run they compare with are conftest.py's `train_cache` and `train_reference`.

The runs read their batches in-process (data.num_workers = 0: no worker process to start); the killed run reads
them from a worker process, as by default, and still ends with the reference's losses (the loader makes the
same batches with any number of workers). Every run shares one persistent compilation cache, so runs of the
same program after the first load it instead of compiling it, and `jax_disable_most_optimizations` keeps the first compilations short. Both only change how
fast the numbers come, not which numbers: every run compares against the one reference run.
"""
import json
import os
import socket
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS, EVERY = 48, 16  # checkpoints and validation at 16, 32, 48
FLAGS = ['--config', os.path.join(ROOT, 'configs', 'tiny.py'), f'--config.total_steps={STEPS}',
         f'--config.checkpoint_every={EVERY}', '--config.keep_checkpoints=3', '--config.log_every=1',
         f'--config.validate_every={EVERY}', '--config.optim.schedule=constant', '--config.data.num_workers=0']
WORKER = '--config.data.num_workers=1'  # the default: batches from a grain worker process, the same batches
SHORT = ['--config.total_steps=5']  # the constant schedule makes these 5 steps a prefix of the reference's


def env(cache, devices=1):
  """This process's environment for a train.py of `devices` CPU devices compiling into `cache`."""
  variables = {k: v for k, v in os.environ.items() if not k.startswith(('JAX_', 'XLA_', 'SLURM_', 'OMPI_'))}
  variables.update(JAX_PLATFORMS='cpu', JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS='0',
             JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES='0', JAX_DISABLE_MOST_OPTIMIZATIONS='1',
             XLA_FLAGS=f'--xla_force_host_platform_device_count={devices}')
  return variables


def command(workdir, *extra):
  return [sys.executable, os.path.join(ROOT, 'train.py'), f'--workdir={workdir}', *FLAGS, *extra]


def train(workdir, cache, *extra, devices=1):
  """Runs train.py to the end; returns its stderr (absl logs there)."""
  done = subprocess.run(command(workdir, *extra), env=env(cache, devices), cwd=ROOT, capture_output=True,
                        text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-4000:]
  return done.stderr


def records(workdir):
  with open(os.path.join(workdir, 'metrics.jsonl')) as f:
    return [json.loads(line) for line in f]


def losses(workdir):
  return [r['loss'] for r in records(workdir) if 'loss' in r]


def train_two_processes(workdir, cache, *extra):
  """Runs train.py as two processes of one job, to the end."""
  with socket.socket() as s:  # a free port for the coordinator
    s.bind(('localhost', 0))
    port = s.getsockname()[1]
  workers = [subprocess.Popen(command(workdir, *extra, f'--config.distributed.coordinator_address=localhost:'
                                       f'{port}', '--config.distributed.num_processes=2',
                                       f'--config.distributed.process_id={i}'),
                              env=env(cache), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
  errors = [worker.communicate(timeout=600)[1] for worker in workers]
  assert [worker.returncode for worker in workers] == [0, 0], errors[0][-3000:] + errors[1][-3000:]

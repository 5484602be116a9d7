"""A run of train.py (the tiny config) stopped in every way a run stops, then continued by the same command: it
ends as if never stopped, bitwise (the helpers and the reference run: tests/train_runs.py). The killed run is a
subprocess, the runs that need no process of their own run train.py's `run` in this one."""
import json
import os
import re
import shutil
import signal
import subprocess
import time

import pytest

import train_runs as runs

pytestmark = pytest.mark.slow  # trains the tiny config (resume after SIGKILL, truncation, limits)


def test_a_killed_run_restarted_ends_as_if_never_stopped(train_reference, train_cache, tmp_path):
  workdir = str(tmp_path)
  run = subprocess.Popen(runs.command(workdir, runs.WORKER), env=runs.env(train_cache), cwd=runs.ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  metrics = os.path.join(workdir, 'metrics.jsonl')
  # Killed once checkpoint 16 is complete and step 17 logged: the steps after 16 are lost and must be redone.
  while run.poll() is None:
    if os.path.isdir(os.path.join(workdir, 'checkpoints', str(runs.EVERY))) and os.path.exists(metrics) and \
        any(json.loads(line)['step'] > runs.EVERY for line in open(metrics)):
      os.kill(run.pid, signal.SIGKILL)
      break
    time.sleep(0.01)
  assert run.wait() == -signal.SIGKILL, 'the run ended before it could be killed'
  log = runs.train_here(workdir, runs.WORKER)  # the data iterator's state restored in its worker
  assert f'resuming from step {runs.EVERY}' in log
  assert runs.losses(workdir) == train_reference[1]  # bitwise, though the reference read its batches in-process


def test_a_truncated_latest_checkpoint_is_reported_and_the_previous_resumed(train_reference, tmp_path):
  workdir = str(tmp_path / 'run')
  shutil.copytree(train_reference[0], workdir)
  for root, _, files in os.walk(os.path.join(workdir, 'checkpoints', str(runs.STEPS), 'state')):
    for name in files:
      path = os.path.join(root, name)
      os.truncate(path, os.path.getsize(path) // 2)
  log = runs.train_here(workdir)
  assert f'checkpoints{os.sep}{runs.STEPS} cannot be read' in log and 'cannot be restored' in log
  assert f'resuming from step {runs.STEPS - runs.EVERY}' in log
  assert runs.losses(workdir) == train_reference[1]
  assert os.path.isdir(os.path.join(workdir, 'checkpoints_unreadable', str(runs.STEPS)))


def test_runs_stopped_by_time_and_at_a_step_are_each_the_start_of_the_long_run(train_reference, tmp_path):
  """Out of time after its first step, the run saves; the same command with stop_at_step continues it and stops at
  that step, saving; the same command without a limit ends where the reference does."""
  workdir = str(tmp_path)
  log = runs.train_here(workdir, {'train_minutes': 1e-9})  # out of time after its first step
  assert 'train_minutes' in log and os.path.isdir(os.path.join(workdir, 'checkpoints', '1'))
  log = runs.train_here(workdir, {'stop_at_step': runs.STEPS - 1})
  assert re.search(r'resuming from step 1$', log, re.M) and 'stop_at_step' in log
  assert os.path.isdir(os.path.join(workdir, 'checkpoints', str(runs.STEPS - 1)))
  assert runs.losses(workdir) == train_reference[1][:runs.STEPS - 1]
  runs.train_here(workdir)
  assert runs.losses(workdir) == train_reference[1]

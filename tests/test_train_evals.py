"""config.bop_evals: train.py evaluates AR on a small BOP set at every validate_every step (the same BopEvaluator as
eval.py, built once before training) and writes it into metrics.jsonl beside the validation loss."""
import json
import os
import subprocess
import sys

import pytest

from eval_bop_dataset import small_bop_dataset
from mixri_jax.bop import csv_io

pytestmark = pytest.mark.slow  # trains the tiny config with a BOP evaluation in a subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_train_py_writes_bop_ar_at_every_eval_step(tmp_path_factory, tmp_path):
  dataset = small_bop_dataset(tmp_path_factory)
  workdir = str(tmp_path / 'run')
  env = {k: v for k, v in os.environ.items() if not k.startswith(('JAX_', 'XLA_'))}
  env.update(JAX_PLATFORMS='cpu', JAX_DISABLE_MOST_OPTIMIZATIONS='1')
  done = subprocess.run(
      [sys.executable, 'train.py', '--config', 'configs/tiny.py', f'--workdir={workdir}', '--config.total_steps=4',
       '--config.validate_every=2', '--config.log_every=1', f'--config.bop_evals.dataset_dir={dataset}',
       '--config.test.batch_sizes=(4,)', '--config.data.num_workers=0'],
      cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  with open(os.path.join(workdir, 'metrics.jsonl')) as f:
    records = [json.loads(line) for line in f]
  evaluated = [r for r in records if 'bop_AR' in r]
  assert [r['step'] for r in evaluated] == [2, 4]
  assert all('val_loss' in r and 0.0 <= r['bop_AR'] <= 1.0 and 'bop_AR_MSSD' in r for r in evaluated)
  for step in (2, 4):  # each evaluation's CSV is kept, readable by the BOP reader
    csv_io.read_results(os.path.join(workdir, 'evals', str(step), 'mixri_synth-test.csv'))

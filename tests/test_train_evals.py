"""config.bop_evals: train.py evaluates AR on a small BOP set at every validate_every step (the same BopEvaluator as
eval.py, built once before training) and writes it into metrics.jsonl beside the validation loss."""
import json
import os

import pytest

from eval_bop_dataset import small_bop_dataset
from mixri_jax.bop import csv_io
from train_runs import train_here

pytestmark = pytest.mark.slow  # trains the tiny config with a BOP evaluation


def test_train_py_writes_bop_ar_at_every_eval_step(tmp_path_factory, tmp_path):
  dataset = small_bop_dataset(tmp_path_factory)
  workdir = str(tmp_path / 'run')
  train_here(workdir, {'total_steps': 4, 'validate_every': 2, 'bop_evals.dataset_dir': dataset,
                       'test.batch_sizes': (4,)})
  with open(os.path.join(workdir, 'metrics.jsonl')) as f:
    records = [json.loads(line) for line in f]
  evaluated = [r for r in records if 'bop_AR' in r]
  assert [r['step'] for r in evaluated] == [2, 4]
  assert all('val_loss' in r and 0.0 <= r['bop_AR'] <= 1.0 and 'bop_AR_MSSD' in r for r in evaluated)
  for step in (2, 4):  # each evaluation's CSV is kept, readable by the BOP reader
    csv_io.read_results(os.path.join(workdir, 'evals', str(step), 'mixri_synth-test.csv'))

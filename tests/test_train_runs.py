"""The tiny config trained end to end by train.py: the run's records and checkpoints, and a fine-tune from
exported params, whose run on two processes of two devices each (subprocesses) gives the losses of one device
(the helpers and the reference run: tests/train_runs.py)."""
import json
import os

import numpy as np
import pytest

import train_runs as runs
from mixri_jax import pretrained
from mixri_jax.config import load_config

pytestmark = pytest.mark.slow  # trains the tiny config (devices and hosts in subprocesses, fine-tuning)


def test_tiny_trains_end_to_end(train_reference):
  workdir, losses = train_reference
  records = runs.records(workdir)
  assert [r['step'] for r in records] == list(range(1, runs.STEPS + 1))
  for name in ('loss', 'loss_occ', 'loss_loc', 'grad_norm', 'learning_rate', 'steps_per_s', 'samples_per_s'):
    assert all(np.isfinite(r[name]) for r in records), name
  assert sorted(int(d) for d in os.listdir(os.path.join(workdir, 'checkpoints')) if d.isdigit()) == [16, 32, 48]
  # The data iterator's state is saved with the train state, in the same checkpoint step.
  with open(os.path.join(workdir, 'checkpoints', '16', 'iterator', 'process_0-of-1.json')) as f:
    assert json.loads(json.loads(f.read())['iterator'])['step'] == 16
  # Every step updated the parameters at the configured rate, and validation ran at 16, 32 and 48. That the
  # step learns is asserted where floating point cannot fake or hide it, on a fixed batch
  # (test_the_train_step_fits_one_batch): in 48 steps on ever-new samples the tiny network learns only the
  # occlusion prior, and its validation loss falls by 1 to 3 % depending on the CPU's rounding (1.5 % on an
  # AMD EPYC), too close to any threshold.
  assert all(r['grad_norm'] > 0 for r in records)
  np.testing.assert_allclose([r['learning_rate'] for r in records[1:]], 1e-3, rtol=1e-6)  # after 2 warm-up steps
  assert len(set(losses)) == len(losses)
  assert [r['step'] for r in records if 'val_loss' in r] == [16, 32, 48]


def test_a_fine_tune_starts_from_exported_params_and_two_processes_of_two_devices_give_its_losses(
    train_reference, train_cache, tmp_path):
  params = str(tmp_path / 'tiny.msgpack')  # exported here; its command line: tests/test_demo.py
  pretrained.export(train_reference[0], load_config(runs.TINY), params, runs.TINY)
  workdir = str(tmp_path / 'run')
  runs.train_here(workdir, {**runs.SHORT, 'init_params': params})
  # The same batches as the reference's first 5 steps, seen by the reference's trained parameters: lower losses.
  losses = runs.losses(workdir)
  assert len(losses) == 5 and np.mean(losses) < 0.98 * np.mean(train_reference[1][:5]), (losses, train_reference[1][:5])
  # Data parallelism over four devices of two hosts (the batch split over the devices of each process and over
  # the processes) gives the losses of one device; both processes load the file, after joining the job (loading
  # touches the JAX backend).
  runs.train_two_processes(str(tmp_path / 'two'), train_cache, {**runs.SHORT, 'init_params': params}, devices=2)
  np.testing.assert_allclose(runs.losses(str(tmp_path / 'two')), losses, rtol=1e-5)
  # Parameters of another network are refused in one line naming the file, before the run writes anything.
  other = os.path.join(runs.ROOT, 'pretrained', 'cpu.msgpack')
  with pytest.raises(ValueError, match='config.model') as refused:  # train.py prints it as its one line
    runs.train_here(str(tmp_path / 'other'), {**runs.SHORT, 'init_params': other})
  assert os.path.splitext(other)[0] in str(refused.value)  # the params file or the provenance JSON beside it
  assert not os.path.exists(str(tmp_path / 'other' / 'checkpoints'))

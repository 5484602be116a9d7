"""A run whose workdir is on Google Cloud Storage (the emulator, tests/gcs_emulator.py): train.py trains into it
and resumes from it, the evaluation reads its checkpoints, the export writes its params, each as from the same
run on a local disk (conftest's train_reference): orbax's arrays go through tensorstore's GCS driver,
config.json, metrics.jsonl, the lock and the data iterator's state through etils.epath (gcsfs)."""
import json
import os

import jax
import numpy as np
import pytest

import gcs_emulator
import train_runs
from eval_bop_dataset import small_bop_dataset
from mixri_jax import pretrained
from mixri_jax.bop import csv_io
from mixri_jax.config import load_config
from mixri_jax.evaluate.network import load_params
from mixri_jax.evaluate.run import evaluate
from mixri_jax.run_store import RunStore

pytestmark = pytest.mark.slow  # two train.py runs and two evaluations


def test_a_gs_workdir_trains_resumes_evaluates_and_exports_as_a_local_one(train_reference, tmp_path,
                                                                            tmp_path_factory, monkeypatch):
  local, reference_losses = train_reference
  dataset = small_bop_dataset(tmp_path_factory)
  # A network trained 48 steps finds few PnP poses: the fallback to its own retrieval gives every detection one.
  config = load_config('configs/tiny.py', {'test.batch_sizes': (4,), 'test.pose_fallback': 'retrieval'})
  bucket = tmp_path / 'bucket'
  bucket.mkdir()
  with gcs_emulator.serve(bucket, 'mixri-test', monkeypatch) as requests:
    run = 'gs://mixri-test/run'
    train_runs.train_here(run, {'stop_at_step': 16})
    assert RunStore(run).saved_steps() == [16] and not (bucket / 'run' / 'lock').exists()
    train_runs.train_here(run)  # resumes at 16
    assert RunStore(run).saved_steps() == [16, 32, 48]
    assert [r['loss'] for r in RunStore(run).read_metrics() if 'loss' in r] == reference_losses
    assert RunStore(run).read_config()['total_steps'] == train_runs.STEPS

    params, step = load_params(run, config)
    expected, expected_step = load_params(local, config)
    assert step == expected_step == train_runs.STEPS
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(expected)))
    assert load_params(f'{run}/checkpoints/32', config)[1] == 32

    outputs = {name: str(tmp_path / name / 'mixri_synth-test.csv') for name in ('gs', 'local')}
    detections = os.path.join(dataset, 'detections_cnos.json')
    scores = {name: evaluate(config, source, dataset, detections, outputs[name], progress=False)
              for name, source in (('gs', run), ('local', local))}
    assert scores['gs']['checkpoint_step'] == train_runs.STEPS and scores['gs']['AR'] == scores['local']['AR']
    gs, here = (csv_io.read_results(outputs[name]) for name in ('gs', 'local'))
    assert len(gs.score) > 0 and np.array_equal(gs.T_m2c, here.T_m2c) and np.array_equal(gs.score, here.score)

    exported = {name: pretrained.export(source, config, str(tmp_path / f'{name}.msgpack'))
                for name, source in (('gs', run), ('local', local))}
  assert exported['gs']['sha256'] == exported['local']['sha256'] and exported['gs']['step'] == train_runs.STEPS
  assert exported['gs']['validation'] == exported['local']['validation'] is not None
  with open(tmp_path / 'gs.json') as f:
    assert json.load(f)['workdir'] == run
  served = {method for method, path, _ in requests if 'checkpoints' in path}
  assert {'GET', 'POST'} <= served  # the checkpoints were written to and read from the bucket

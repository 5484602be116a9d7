"""`python -m mixri_jax.predict` on several examples in one process: what the first example costs (compiles,
onboarding) and what the next ones cost (none of the compiles).

  python bench/bench_predict.py [--config configs/cpu.py] [--params pretrained/cpu.msgpack] [--examples 3]

Writes --examples example folders from the embedded novel-object test set (images 0, 1, ... of scene 0, with
its CNOS detections and masks) under --out, then runs one Predictor over them, as the command does, timing each
example (wall and process CPU) and counting the network's compiled shapes before and after it. Banks come from
a fresh cache folder the first time (their rendering is part of onboarding). Prints one JSON object as its last
line.
"""
import json
import os
import shutil
import sys
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from timing import machine  # noqa: E402
from mixri_jax import predict, pretrained  # noqa: E402
from mixri_jax.datasets.preparation import embedded  # noqa: E402
from mixri_jax.evaluate.estimator import PoseEstimator  # noqa: E402
from mixri_jax.evaluate.network import load_params  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', 'configs/cpu.py', 'Experiment config file.', lock_config=True)
_PARAMS = flags.DEFINE_string('params', None, 'Params file; default the shipped one of --config.')
_EXAMPLES = flags.DEFINE_integer('examples', 3, 'Example folders to run in one process.')
_PICTURES = flags.DEFINE_bool('pictures', False, 'Also write the pictures (timed with the example).')


def main(argv):
  del argv
  config = _CONFIG.value
  params_path = _PARAMS.value or pretrained.default_path(config_flags.get_config_filename(flags.FLAGS['config']))
  dataset_dir, detections = embedded.ensure_bop_test_set(config, progress=False)
  out = tempfile.mkdtemp(prefix='bench-predict-')
  examples = [predict.write_bop_example(dataset_dir, detections, 0, im_id, os.path.join(out, f'{im_id:02d}'))
              for im_id in range(_EXAMPLES.value)]
  estimator = PoseEstimator(config, load_params(params_path, config)[0], bank_cache=os.path.join(out, 'banks'))
  predictor = predict.Predictor(estimator)
  network = estimator.network
  rows = []
  for example in examples:
    before = network.predict.num_compiled + network.encode.num_compiled + network.match.num_compiled
    wall, cpu = time.perf_counter(), time.process_time()
    outcome = predictor.run(example, pictures=_PICTURES.value)
    rows.append({'example': os.path.basename(example), 'detections': len(outcome.poses),
                 'wall_s': round(time.perf_counter() - wall, 3), 'cpu_s': round(time.process_time() - cpu, 3),
                 'new_compiles': network.predict.num_compiled + network.encode.num_compiled
                 + network.match.num_compiled - before})
    print(rows[-1], flush=True)
  shutil.rmtree(out)
  print(json.dumps({'machine': machine(), 'params': params_path, 'examples': rows}))


if __name__ == '__main__':
  app.run(main)

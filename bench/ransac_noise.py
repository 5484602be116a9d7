"""How large an AR difference one evaluation resolves: MixRI's matches moved by jitter the size of float
rounding (N(0, jitter_px) crop pixels, 1e-4 by default; the feature cache's path and the whole forward differ
by up to 3e-5), then PnP and the scorer as usual, once without and `repeats` times with jitter, on one BOP set.

  python bench/ransac_noise.py --config configs/cpu.py --params pretrained/cpu.msgpack --dataset_dir DATA \
    --detections DATA/detections_cnos.json --out results/noise [--repeats 5] [--jitter_px 1e-4] [--config.eval...]

Prints one line per evaluation and the spread; OUT/noise.json holds the ARs.
"""
import json
import os
import sys

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from mixri_jax import pretrained  # noqa: E402
from mixri_jax.evaluate.network import Network  # noqa: E402
from mixri_jax.evaluate.run import BopEvaluator  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Evaluation config (configs/NAME.py[:arg]).')
_PARAMS = flags.DEFINE_string('params', None, 'Params file exported by mixri_jax.pretrained.')
_DATASET_DIR = flags.DEFINE_string('dataset_dir', None, 'BOP dataset folder.')
_DETECTIONS = flags.DEFINE_string('detections', 'gt', "'gt' or a CNOS-format JSON.")
_OUT = flags.DEFINE_string('out', None, 'Folder for the CSVs and noise.json.')
_REPEATS = flags.DEFINE_integer('repeats', 5, 'Evaluations with jitter.')
_JITTER = flags.DEFINE_float('jitter_px', 1e-4, 'Standard deviation of the jitter on u0, crop pixels.')
flags.mark_flags_as_required(['config', 'params', 'dataset_dir', 'out'])


class _Jittered:
  """A Network batch function (PaddedJit) whose 'uv' outputs are moved by N(0, sigma) pixels."""

  def __init__(self, jitted, rng: np.random.Generator, sigma: float):
    self.jitted, self.rng, self.sigma = jitted, rng, sigma
    self.prepare = jitted.prepare

  def submit(self, *arrays):
    pending = self.jitted.submit(*arrays)

    def collect():
      outputs = dict(pending())
      outputs['uv'] = outputs['uv'] + self.rng.normal(0.0, self.sigma, outputs['uv'].shape).astype(np.float32)
      return outputs
    return collect


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  network = Network(config, pretrained.load(_PARAMS.value, config))
  predict, match = network.predict, network.match
  evaluator = BopEvaluator(config, _DATASET_DIR.value, _DETECTIONS.value, progress=False)
  ars = []
  for repeat in range(_REPEATS.value + 1):
    sigma = 0.0 if repeat == 0 else _JITTER.value
    rng = np.random.default_rng(repeat)
    network.predict, network.match = _Jittered(predict, rng, sigma), _Jittered(match, rng, sigma)
    output = os.path.join(_OUT.value, f'repeat{repeat}', 'mixri_set-test.csv')
    _, scores = evaluator.run(output=output, network=network)
    ars.append(float(scores['AR']))
    print(f'jitter {sigma:g} px, repeat {repeat}: AR {100 * ars[-1]:.1f}', flush=True)
  jittered = np.array(ars[1:]) * 100
  print(f'with jitter: mean {jittered.mean():.1f}, std {jittered.std(ddof=1):.1f}, range {jittered.min():.1f} to '
        f'{jittered.max():.1f}; without: {100 * ars[0]:.1f}')
  with open(os.path.join(_OUT.value, 'noise.json'), 'w') as f:
    json.dump({'jitter_px': _JITTER.value, 'AR_without': ars[0], 'AR_with': ars[1:]}, f)


if __name__ == '__main__':
  app.run(main)

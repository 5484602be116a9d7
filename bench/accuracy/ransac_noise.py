"""How large an AR difference one evaluation resolves: MixRI's matches moved by jitter the size of float
rounding (N(0, jitter_px) crop pixels, 1e-4 by default; the feature cache's path and the whole forward differ
by up to 3e-5), then PnP and the scorer as usual, once without and `repeats` times with jitter, on one BOP set.

  python bench/accuracy/ransac_noise.py --config configs/cpu.py --params pretrained/cpu.msgpack --dataset_dir DATA \
    --detections DATA/detections_cnos.json --out results/noise [--repeats 5] [--jitter_px 1e-4] [--config.test...]

Prints one line per evaluation and the spread; OUT/noise.json holds the ARs. With --compare_cache it instead
evaluates once without and once with config.test.cache_reference_features and compares the two paths' matches
and poses detection by detection.
"""
import json
import os
import sys

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import numpy as np  # noqa: E402

from mixri_jax.evaluate.network import Network, load_params  # noqa: E402
from mixri_jax.evaluate.run import BopEvaluator  # noqa: E402
from mixri_jax.evaluate.sweep import Setting, evaluate_settings  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Evaluation config (configs/NAME.py[:arg]).')
_PARAMS = flags.DEFINE_string('params', None, 'Params file exported by mixri_jax.pretrained.')
_DATASET_DIR = flags.DEFINE_string('dataset_dir', None, 'BOP dataset folder.')
_DETECTIONS = flags.DEFINE_string('detections', 'gt', "'gt' or a CNOS-format JSON.")
_OUT = flags.DEFINE_string('out', None, 'Folder for the CSVs and noise.json.')
_REPEATS = flags.DEFINE_integer('repeats', 5, 'Evaluations with jitter.')
_JITTER = flags.DEFINE_float('jitter_px', 1e-4, 'Standard deviation of the jitter on u0, crop pixels.')
_COMPARE_CACHE = flags.DEFINE_bool('compare_cache', False, "Compare the feature cache's path with the whole "
                                   'forward instead of jittering.')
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


def compare_cache(config, params) -> None:
  """Both paths of the network on the same detections: how far their matches and poses lie apart."""
  settings = []
  for cache in (False, True):
    run_config = config.copy_and_resolve_references()
    run_config.test.cache_reference_features = cache
    settings.append(Setting(f'cache_reference_features={cache}', run_config,
                            os.path.join(_OUT.value, f'cache={cache}', 'mixri_set-test.csv'),
                            network=Network(run_config, params)))
  runs = []
  for done in evaluate_settings(settings, _DATASET_DIR.value, _DETECTIONS.value, progress=False, keep_going=False):
    runs.append([estimate for _, estimate in done.estimates])
    print(f'{done.setting.name}: AR {100 * done.scores["AR"]:.1f}', flush=True)
  moved = np.concatenate([np.abs(a.uv - b.uv).max(-1) for a, b in zip(*runs) if a.uv is not None])
  print(f'matches: {len(moved)}; moved by more than 0.01 px: {(moved > 0.01).sum()} (the most: {moved.max():.3g} '
        f'px); the others at most {moved[moved <= 0.01].max():.2g} px')
  both = [(a, b) for a, b in zip(*runs) if a.T_m2c is not None and b.T_m2c is not None]
  shift = np.array([np.abs(a.T_m2c[:3, 3] - b.T_m2c[:3, 3]).max() for a, b in both])
  still = np.array([np.abs(a.uv - b.uv).max() < 1e-3 for a, b in both])
  print(f'poses in both: {len(both)}; translation moved by more than 1 mm: {np.mean(shift > 1e-3):.0%} (median '
        f'{1000 * np.median(shift):.1f} mm); of the {still.sum()} whose matches moved less than 1e-3 px: '
        f'{(still & (shift > 1e-3)).sum()}')


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  if _COMPARE_CACHE.value:
    compare_cache(config, load_params(_PARAMS.value, config)[0])
    return
  network = Network(config, load_params(_PARAMS.value, config)[0])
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

"""Inference costs of the evaluation: per-object latency split into reference features, network and
PnP at S = 12 and 24, objects per second with batching, and the onboarding of a new object.

  python bench/bench_eval.py --config configs/paper.py [--num_refs 12,24] [--batch 4] [--repeats 3]

The network is randomly initialised (the cost does not depend on the weights). One object of the synthetic
test range is the stand-in: its references are rendered and corresponded as eval.py does, the query is a
224 crop of one of its views. Figures, all wall-clock medians over --repeats runs after a compiling call:
- `ref_features_ms`: f_enc over the S references alone (the part of the network that MixRI spends on them; the
  network recomputes them per query, as the paper does: no cached features);
- `network_ms`: MixRI's whole forward pass for one detection (query + S references, mixer, heads);
- `cached_network_ms`: the same detection with config.test.cache_reference_features: MixRI.match on the query
  and the object's references encoded beforehand (encode_references, kept per object);
  `ref_features_bytes`: what that cache holds per object (float32 [S, R/8, R/8, D]);
- `pnp_ms`: RANSAC + SQPnP on the N matches; since an untrained network's matches would be pure outliers, PnP
  gets the ground-truth u0 of the query with 2 px noise and 30% of the points replaced by random pixels;
- `objects_per_s_batch_B`: detections per second of the forward pass at batch B (B = 1 and --batch);
- `onboarding_s`: a new object's S = config.test.num_refs references rendered directly (FPS on the 162
  icosphere directions, no bank) and their correspondences (docs/PROTOCOL.md); with the cache, onboarding
  also encodes them once (`ref_features_ms`).
Each figure has a `cpu_` twin: the process's CPU time (all threads), which is what to compare on a machine
shared with other jobs; `load_average` says how busy it was. The last line printed is one JSON object.
"""
import json
import os
import statistics
import sys
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402  (after the path set-up, so the repository's package is found without installing)
import numpy as np  # noqa: E402

from mixri_jax import correspond  # noqa: E402
from mixri_jax.datasets import references  # noqa: E402
from mixri_jax.datasets.engine import synthetic  # noqa: E402
from mixri_jax.evaluate import oracle  # noqa: E402
from mixri_jax.evaluate.network import init_params  # noqa: E402
from mixri_jax.evaluate.onboarding import reference_crop  # noqa: E402
from mixri_jax.geometry.icosphere import icosphere  # noqa: E402
from mixri_jax.model import MixRI  # noqa: E402
from mixri_jax.pose import solve_pose  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file.', lock_config=True)
_NUM_REFS = flags.DEFINE_list('num_refs', ['12', '24'], 'Values of S to time.')
_BATCH = flags.DEFINE_integer('batch', 4, 'Batch of detections for the objects-per-second figure.')
_REPEATS = flags.DEFINE_integer('repeats', 3, 'Timed runs of each figure, after one compiling run.')
flags.mark_flags_as_required(['config'])


def median_seconds(fn, repeats: int) -> tuple[float, float]:
  """Median wall and process-CPU seconds of fn() (which blocks until its result is ready) over `repeats` runs
  after a first one. CPU time adds up every thread: on a machine shared with other jobs it is the figure to
  compare, wall time is what a user waits."""
  fn()
  walls, cpus = [], []
  for _ in range(repeats):
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    walls.append(time.perf_counter() - wall)
    cpus.append(time.process_time() - cpu)
  return statistics.median(walls), statistics.median(cpus)


def record(result: dict, name: str, seconds: tuple[float, float], scale: float = 1e3, digits: int = 1):
  """result[name] = wall time and result['cpu_' + name] = CPU time, both times `scale` (ms by default)."""
  result[name] = round(scale * seconds[0], digits)
  result['cpu_' + name] = round(scale * seconds[1], digits)


def onboard(mesh, config, num_refs: int, seed: int):
  """Deployment onboarding: S references rendered without a bank, and their correspondences."""
  rng = np.random.default_rng(seed)
  directions = icosphere(2)[0]
  chosen = references.select_views(references.view_cameras(mesh, directions, config.image_size)[1], num_refs, rng)
  views = references.render_views(mesh, directions[chosen], config.image_size)
  points, uv, occ = correspond.reference_correspondences(views.depth, views.mask, views.K, views.T_m2c,
                                                         config.data.num_points, rng, config.data.occlusion_tau,
                                                         config.data.erode_iterations)
  return views, points, uv, occ


def pnp_inputs(bank, points, config, rng):
  """A query crop of bank view 0 (as eval.py crops a detection) and noisy ground-truth matches with outliers."""
  crop = reference_crop(bank, 0, config)
  uv, occ = oracle.query_truth(points, np.asarray(bank.T_m2c[0], np.float64), crop.K_crop, crop.M,
                               bank.depth[0], config.image_size, config.data.occlusion_tau)
  uv = oracle.add_noise(uv, occ, 2.0, rng)
  outliers = rng.uniform(size=len(uv)) < 0.3
  uv[outliers] = rng.uniform(0, config.image_size - 1, (outliers.sum(), 2))
  return crop, uv, occ


def main(argv):
  del argv
  config = _CONFIG.value
  mesh = synthetic.generated_meshes(config.seed, synthetic.object_ids('test', 1))[synthetic.TEST_START]
  model = MixRI(config.model)
  params = init_params(config)
  forward = jax.jit(lambda p, *inputs: model.apply({'params': p}, *inputs))
  encode = jax.jit(lambda p, images: model.apply({'params': p}, images, method=MixRI.encode))
  match = jax.jit(lambda p, *inputs: model.apply({'params': p}, *inputs, method=MixRI.match))
  rng = np.random.default_rng(config.seed)
  bank = references.render_views(mesh, icosphere(2)[0][:1], config.image_size)

  result = {'config': config_flags.get_config_filename(flags.FLAGS['config']), 'device': jax.devices()[0].device_kind,
            'image_size': config.image_size, 'num_points': config.data.num_points, 'batch': _BATCH.value}
  onboarding = median_seconds(lambda: onboard(mesh, config, config.test.num_refs, config.seed), _REPEATS.value)
  record(result, f'onboarding_s_S{config.test.num_refs}', onboarding, scale=1.0, digits=4)
  for num_refs in (int(s) for s in _NUM_REFS.value):
    views, points, ref_uv, ref_occ = onboard(mesh, config, num_refs, config.seed)
    crop, uv, occ = pnp_inputs(bank, points, config, rng)
    for batch in sorted({1, _BATCH.value}):
      inputs = (np.repeat(crop.rgb[None], batch, 0), np.repeat(views.rgb[None], batch, 0),
                np.repeat(ref_uv[None], batch, 0), np.repeat(ref_occ[None], batch, 0))
      compiled = forward.lower(params, *inputs).compile()
      seconds = median_seconds(lambda: jax.block_until_ready(compiled(params, *inputs)), _REPEATS.value)
      result[f'objects_per_s_batch{batch}_S{num_refs}'] = round(batch / seconds[0], 3)
      result[f'cpu_s_per_object_batch{batch}_S{num_refs}'] = round(seconds[1] / batch, 3)
      if batch == 1:
        record(result, f'network_ms_S{num_refs}', seconds)
        result[f'network_gflop_S{num_refs}'] = round(compiled.cost_analysis()['flops'] / 1e9, 3)
    ref_features = median_seconds(lambda: jax.block_until_ready(encode(params, views.rgb)), _REPEATS.value)
    record(result, f'ref_features_ms_S{num_refs}', ref_features)
    features = np.asarray(encode(params, views.rgb), np.float32)
    result[f'ref_features_bytes_S{num_refs}'] = int(features.nbytes)
    cached_inputs = (crop.rgb[None], features[None], ref_uv[None], ref_occ[None])
    compiled = match.lower(params, *cached_inputs).compile()
    cached = median_seconds(lambda: jax.block_until_ready(compiled(params, *cached_inputs)), _REPEATS.value)
    record(result, f'cached_network_ms_S{num_refs}', cached)
    pnp = median_seconds(lambda: solve_pose(points, uv, occ, crop.K_crop, config.test.tau_occ,
                                            config.test.ransac_reproj_px, config.test.ransac_iters,
                                            config.test.min_points), _REPEATS.value)
    record(result, f'pnp_ms_S{num_refs}', pnp, digits=2)
  result['load_average'] = round(os.getloadavg()[0], 1)
  print(json.dumps(result))


if __name__ == '__main__':
  app.run(main)

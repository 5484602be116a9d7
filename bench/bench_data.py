"""The data engine's throughput: synthetic scenes, preparation, and the training loader.

  python bench/bench_data.py --config configs/paper.py [--images 12] [--objects 8] [--batches 20] [--workers 0,1,2]

Synthetic images: 640 x 480 (--width, --height) with five objects each (plus distractors), rendered, encoded and
written as MegaPose-GSO shards. Preparation: reference banks (162 views at config.image_size) and samples
(crop, FPS, correspondences) from those scenes, timed apart. Loader: the grain pipeline's batches of
config.batch_size at the config's sizes, query augmentation on, through `Loader.iterate`, once for each worker
count of --workers (config.data.num_workers), each after two warm-up batches (worker start-up, opening the
shards and banks). Each figure is wall-clock time on this machine; `cpu_` twins are CPU time: of this process
for the engine, of this process and its worker processes together for the loader. The last line printed is one
JSON object; `loader_samples_per_s` and `cpu_loader_samples_per_s` map each worker count to its rate.
"""
import json
import os
import platform
import sys
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mixri_jax.datasets.engine import scenes, synthetic  # noqa: E402
from mixri_jax.datasets.formats import shards  # noqa: E402
from mixri_jax.datasets.preparation import prepare  # noqa: E402
from mixri_jax.datasets.input import loader  # noqa: E402
from bench.timing import tree_cpu_seconds  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file.', lock_config=True)
_IMAGES = flags.DEFINE_integer('images', 12, 'Synthetic images to render.')
_OBJECTS = flags.DEFINE_integer('objects', 8, 'Objects to generate (five appear in each image).')
_BATCHES = flags.DEFINE_integer('batches', 20, 'Timed loader batches per worker count.')
_WORKERS = flags.DEFINE_list('workers', ['0', '1', '2'], 'Loader worker counts to time, in one run.')
_PREPARED = flags.DEFINE_string('prepared', '', 'Time only the loader, over this prepared dataset (made for the '
                                'config, e.g. by an earlier run with --keep).')
_KEEP = flags.DEFINE_string('keep', '', 'Prepare into this folder and keep it, for later --prepared runs.')
_HEIGHT = flags.DEFINE_integer('height', 480, 'Synthetic image height.')
_WIDTH = flags.DEFINE_integer('width', 640, 'Synthetic image width.')
flags.mark_flags_as_required(['config'])


def _machine():
  """The CPU model name (lscpu's) and the core count."""
  name = platform.processor() or 'unknown'
  try:
    with open('/proc/cpuinfo') as f:
      name = next(line.split(':', 1)[1].strip() for line in f if line.startswith('model name'))
  except (OSError, StopIteration):
    pass
  return f'{name}, {os.cpu_count()} cores'


class _Timer:
  def __enter__(self):
    self.wall, self.cpu = time.perf_counter(), time.process_time()
    return self

  def __exit__(self, *exc):
    self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu


def _time_loader(config, dataset_dir, workers, num_batches):
  """(samples/s wall, samples per CPU second of the process tree) of the loader with `workers` workers."""
  with config.unlocked():
    config.data.num_workers = workers
  batches = loader.Loader(config, dataset_dir=dataset_dir).iterate(0)
  try:
    for _ in range(2):  # warm-up: workers started, shards and banks opened
      next(batches)
    wall, cpu = time.perf_counter(), tree_cpu_seconds()
    for _ in range(num_batches):
      next(batches)
    wall, cpu = time.perf_counter() - wall, tree_cpu_seconds() - cpu
  finally:
    batches.close()
  samples = num_batches * config.batch_size
  return samples / wall, samples / cpu


def _engine(config, tmp, results):
  """Times the synthetic scenes, the banks and the preparation into `results`; returns the prepared folder."""
  meshes = synthetic.generated_meshes(config.seed, synthetic.object_ids('train', _OBJECTS.value),
                                      config.data.synthetic_texture_size)
  scene_config = scenes.SceneConfig(height=_HEIGHT.value, width=_WIDTH.value, objects=(5, 5))
  source = os.path.join(tmp, 'scenes')
  with _Timer() as t:
    synthetic.write_training_set(source, meshes, _IMAGES.value, config.seed, 'train', scene_config,
                                 images_per_shard=max(1, _IMAGES.value // 3), progress=False)
  results.update(synthetic_images=_IMAGES.value, synthetic_resolution=f'{_WIDTH.value}x{_HEIGHT.value}',
                 synthetic_images_per_s=_IMAGES.value / t.wall, cpu_synthetic_images_per_s=_IMAGES.value / t.cpu)

  out = _KEEP.value or os.path.join(tmp, 'prepared')
  banks = prepare.bank_cache(out, prepare.open_source(source), config.image_size)
  with _Timer() as t:
    for obj_id in meshes:
      banks.ensure(obj_id, views=True)
  results.update(bank_s_per_object=t.wall / len(meshes), cpu_bank_s_per_object=t.cpu / len(meshes))
  with _Timer() as t:
    prepare.prepare_split(source, out, config, progress=False)
  count = sum(c for _, c in shards.read_index(os.path.join(out, 'train')))
  results.update(prepared_samples=count, prepared_samples_per_s=count / t.wall,
                 cpu_prepared_samples_per_s=count / t.cpu)
  return out


def main(argv):
  del argv
  config = _CONFIG.value
  results = {'config': f'image_size={config.image_size}, S={config.data.num_refs}, '
             f'N={config.data.num_points}, batch={config.batch_size}', 'machine': _machine()}
  with tempfile.TemporaryDirectory() as tmp:
    out = _PREPARED.value or _engine(config, tmp, results)
    rates, cpu_rates = {}, {}
    for workers in _WORKERS.value:
      rates[workers], cpu_rates[workers] = _time_loader(config, out, int(workers), _BATCHES.value)
      print(f'loader, {workers} workers: {rates[workers]:.1f} samples/s, {cpu_rates[workers]:.1f} per CPU second',
            flush=True)
    results.update(loader_batches=_BATCHES.value, loader_samples_per_s=rates, cpu_loader_samples_per_s=cpu_rates,
                   load_average=os.getloadavg()[0])
  print(json.dumps(results))


if __name__ == '__main__':
  app.run(main)

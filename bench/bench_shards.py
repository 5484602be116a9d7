"""The prepared shards' format and per-record compression: bytes per sample and loader rate, against .npy.

  python bench/bench_shards.py --config configs/paper.py --prepared DIR [--formats npy,uncompressed,...]
      [--batches 10] [--rounds 2]

DIR is a prepared dataset made for the config (`bench/bench_data.py --keep DIR`). Its train split is written
again once per format, beside the same banks (a symlink): `npy` (the memory-mapped arrays of before) and
ArrayRecord with each record compressed alone by one of array_record's options (uncompressed, snappy, zstd:L,
brotli:L), the split's samples in their order in one file. Per format: bytes per sample (the shard files' sizes over their samples); samples per CPU second of
reading and decoding records alone (ShardSource, every sample once in shuffled order); and of the whole loader
(Loader.iterate with 0 workers, GigaPose augmentations on, after two warm-up batches). Formats are timed
interleaved, round after round, so that a change in what else runs on the machine touches them all alike. The
last line printed is one JSON object.
"""
import json
import os
import sys
import tempfile
import time

import numpy as np
from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mixri_jax.datasets.input import loader  # noqa: E402
from mixri_jax.datasets.formats import shards  # noqa: E402
from mixri_jax.files import write_json  # noqa: E402
from bench.timing import machine  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file.', lock_config=True)
_PREPARED = flags.DEFINE_string('prepared', None, 'A prepared dataset made for the config.')
_FORMATS = flags.DEFINE_list('formats', ['npy', 'uncompressed', 'snappy', 'zstd:1', 'zstd:3', 'brotli:1'],
                             'Shard formats: npy, or an ArrayRecord compression option.')
_BATCHES = flags.DEFINE_integer('batches', 10, 'Timed loader batches per format and round.')
_ROUNDS = flags.DEFINE_integer('rounds', 2, 'Rounds (each times every format once).')
flags.mark_flags_as_required(['config', 'prepared'])


def _rewrite(prepared, target, shard_format, dtype):
  """The train split of `prepared` in `shard_format` under `target`, beside its banks, all in one shard (an
  ArrayRecord file is padded to 64 KiB blocks: one file keeps that from the per-sample figure); bytes per
  sample."""
  os.makedirs(os.path.join(target, 'train'))
  os.symlink(os.path.join(os.path.abspath(prepared), 'banks'), os.path.join(target, 'banks'))
  samples = np.concatenate([shards.load_shard(path, dtype)
                            for path, _ in shards.read_index(os.path.join(prepared, 'train'))])
  name = shards.shard_name(0, shards.NPY if shard_format == 'npy' else shards.RECORDS)
  shards.save_shard(os.path.join(target, 'train', name), samples, None if shard_format == 'npy' else shard_format)
  size = os.path.getsize(os.path.join(target, 'train', name))
  entries = [{'file': name, 'count': len(samples)}]
  with open(os.path.join(prepared, 'train', 'meta.json'), 'rb') as f:
    meta = json.load(f)
  write_json(os.path.join(target, 'train', 'meta.json'), meta)
  write_json(os.path.join(target, 'train', 'index.json'), {'shards': entries})
  return size / sum(entry['count'] for entry in entries)


def _read_rate(config, dataset_dir):
  """Samples per CPU second of reading and decoding every record once, in a shuffled order."""
  index, dtype = loader.check_split(os.path.join(dataset_dir, 'train'), config)
  source = loader.ShardSource(index, dtype)
  order = np.random.default_rng(0).permutation(len(source))
  cpu = time.process_time()
  for key in order:
    source[int(key)]
  return len(order) / (time.process_time() - cpu)


def _loader_rate(config, dataset_dir, num_batches):
  """Samples per CPU second of the loader (0 workers, so all of it in this process)."""
  batches = loader.Loader(config, dataset_dir=dataset_dir).iterate(0)
  try:
    for _ in range(2):
      next(batches)
    cpu = time.process_time()
    for _ in range(num_batches):
      next(batches)
    cpu = time.process_time() - cpu
  finally:
    batches.close()
  return num_batches * config.batch_size / cpu


def main(argv):
  del argv
  config = _CONFIG.value
  with config.unlocked():
    config.data.num_workers = 0
    config.data.augment = True
  dtype = shards.sample_dtype(config.image_size, config.data.num_refs, config.data.num_points)
  results = {'machine': machine(), 'config': f'image_size={config.image_size}, S={config.data.num_refs}, '
             f'N={config.data.num_points}, batch={config.batch_size}', 'record_bytes': dtype.itemsize, 'formats': {}}
  with tempfile.TemporaryDirectory(dir=os.path.dirname(os.path.abspath(_PREPARED.value))) as tmp:
    folders = {}
    for shard_format in _FORMATS.value:
      folders[shard_format] = os.path.join(tmp, shard_format.replace(':', '-'))
      per_sample = _rewrite(_PREPARED.value, folders[shard_format], shard_format, dtype)
      results['formats'][shard_format] = {'bytes_per_sample': per_sample, 'read': [], 'loader': []}
    for round_index in range(_ROUNDS.value):
      for shard_format, folder in folders.items():
        row = results['formats'][shard_format]
        row['read'].append(_read_rate(config, folder))
        row['loader'].append(_loader_rate(config, folder, _BATCHES.value))
        print(f'round {round_index} {shard_format}: {row["bytes_per_sample"]:.0f} bytes/sample, '
              f'{row["read"][-1]:.0f} records and {row["loader"][-1]:.1f} loader samples per CPU second',
              flush=True)
  results['load_average'] = os.getloadavg()[0]
  print(json.dumps(results))


if __name__ == '__main__':
  app.run(main)

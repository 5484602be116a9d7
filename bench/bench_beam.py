"""The Beam pipeline on DirectRunner's worker processes against the in-process preparation, interleaved.

  python bench/bench_beam.py --config configs/paper.py [--images 96] [--objects 8] [--images_per_shard 6]
      [--repeat 4] [--rounds 2] [--workers 2] [--keep DIR]

A synthetic MegaPose-GSO source (--images of 320 x 240, five objects each, in shards of --images_per_shard, the
shards written --repeat times over under other keys) and its reference banks are made once (in --keep, when given, and reused by a later run). Then, round after round,
the same split is prepared into a fresh folder holding a copy of those banks, once by prepare.prepare_split (one
process) and once by beam.run with `--direct_running_mode=multi_processing --direct_num_workers=W`: what is
timed is the samples (crop, FPS, correspondences, ArrayRecord write) and the pipeline's own start-up, not the
banks. Per run: prepared samples/s of wall time, and CPU seconds of this process and its finished child processes
(os.times). Interleaving keeps both under the same load from whatever else the machine runs. The outputs of the
two are compared byte for byte. The last line printed is one JSON object.
"""
import filecmp
import json
import os
import shutil
import sys
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mixri_jax.datasets.engine import scenes, synthetic  # noqa: E402
from mixri_jax.datasets.formats import megapose_gso, records  # noqa: E402
from mixri_jax.files import load_json  # noqa: E402
from mixri_jax.datasets.formats import shards  # noqa: E402
from mixri_jax.datasets.preparation import beam, prepare  # noqa: E402
from bench.timing import machine  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file.', lock_config=True)
_IMAGES = flags.DEFINE_integer('images', 96, 'Synthetic images of the source.')
_OBJECTS = flags.DEFINE_integer('objects', 8, 'Objects of the source (five appear in each image).')
_PER_SHARD = flags.DEFINE_integer('images_per_shard', 6, 'Images per source shard.')
_ROUNDS = flags.DEFINE_integer('rounds', 2, 'Rounds (each runs both preparations once).')
_WORKERS = flags.DEFINE_integer('workers', 2, 'DirectRunner worker processes.')
_REPEAT = flags.DEFINE_integer('repeat', 4, 'The source\'s shards written this many times over (under other keys): '
                               'more work per run for the same rendering time.')
_KEEP = flags.DEFINE_string('keep', '', 'Folder for the source and its banks, kept and reused.')
flags.mark_flags_as_required(['config'])


def _cpu():
  times = os.times()
  return times.user + times.system + times.children_user + times.children_system


def _source(config, root):
  """(source folder, folder of its banks), made once under `root`."""
  source, banks = os.path.join(root, 'source'), os.path.join(root, 'banks_only')
  if not os.path.exists(os.path.join(source, 'train_pbr_web', 'key_to_shard.json')):
    meshes = synthetic.generated_meshes(config.seed, synthetic.object_ids('train', _OBJECTS.value),
                                        config.data.synthetic_texture_size)
    synthetic.write_training_set(source, meshes, _IMAGES.value, config.seed, 'train',
                                 scenes.SceneConfig(height=240, width=320, objects=(5, 5)), _PER_SHARD.value,
                                 progress=False)
  web = os.path.join(source, megapose_gso.WEB_DIR)
  key_to_shard = load_json(os.path.join(web, 'key_to_shard.json'))
  count = len(set(key_to_shard.values()))
  if count == -(-_IMAGES.value // _PER_SHARD.value):  # not repeated yet
    for copy in range(1, _REPEAT.value):
      for j in range(count):
        samples = [(f'r{copy}_{key}', files) for key, files in
                   records.iter_tar_samples(os.path.join(web, megapose_gso.shard_name(j)))]
        records.write_tar_samples(os.path.join(web, megapose_gso.shard_name(copy * count + j)), samples)
        key_to_shard.update({key: copy * count + j for key, _ in samples})
    megapose_gso.write_key_to_shard(source, key_to_shard)
  if not os.path.exists(os.path.join(banks, 'done')):
    cache = prepare.bank_cache(banks, prepare.open_source(source), config.image_size)
    for obj_id in prepare.open_source(source).objects:
      cache.ensure(obj_id, views=True)
    open(os.path.join(banks, 'done'), 'w').close()
  return source, os.path.join(banks, 'banks')


def _same_tree(a, b):
  comparison = filecmp.dircmp(a, b, ignore=['meta.json'])
  files = [name for name in comparison.common_files]
  _, mismatch, errors = filecmp.cmpfiles(a, b, files, shallow=False)
  return (not mismatch and not errors and not comparison.left_only and not comparison.right_only
          and all(_same_tree(os.path.join(a, d), os.path.join(b, d)) for d in comparison.common_dirs))


def main(argv):
  del argv
  config = _CONFIG.value
  results = {'machine': machine(), 'config': f'image_size={config.image_size}, S={config.data.num_refs}, '
             f'N={config.data.num_points}', 'images': _IMAGES.value, 'workers': _WORKERS.value, 'runs': []}
  with tempfile.TemporaryDirectory() as tmp:
    source, banks = _source(config, _KEEP.value or tmp)
    args = ['--direct_running_mode=multi_processing', f'--direct_num_workers={_WORKERS.value}']
    outputs = {}
    for round_index in range(_ROUNDS.value):
      for kind in ('in_process', 'beam'):
        out = os.path.join(tmp, f'{kind}-{round_index}')
        shutil.copytree(banks, os.path.join(out, 'banks'))
        wall, cpu = time.perf_counter(), _cpu()
        if kind == 'beam':
          beam.run(source, out, config, pipeline_args=args)
        else:
          assert prepare.prepare_split(source, out, config, progress=False)
        wall, cpu = time.perf_counter() - wall, _cpu() - cpu
        count = sum(c for _, c in shards.read_index(os.path.join(out, 'train')))
        results['runs'].append({'round': round_index, 'kind': kind, 'samples': count, 'samples_per_s': count / wall,
                                'cpu_s': cpu, 'load_average': os.getloadavg()[0]})
        print(json.dumps(results['runs'][-1]), flush=True)
        outputs.setdefault(kind, out)
    results['identical'] = _same_tree(outputs['in_process'], outputs['beam'])
  print(json.dumps(results))


if __name__ == '__main__':
  app.run(main)

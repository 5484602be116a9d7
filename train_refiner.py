"""Trains the refiner (the paper's Table 5) with MegaPose's recipe (mixri_jax/train/refiner.py, docs/model.md):

  python train_refiner.py --config configs/refiner_cpu.py --workdir DIR [--config.refiner_train.dataset_dir=SCENES]
  python train_refiner.py --config configs/refiner_cpu.py --workdir DIR --export OUT.msgpack

SCENES is a MegaPose-GSO folder; by default the embedded synthetic training scenes, made first if absent. Started
again with the same workdir, a run resumes from its newest checkpoint; at the end DIR/refiner.msgpack is the
params file test.refiner takes. --export only writes the newest verified checkpoint as a params file.
"""
import json

from absl import app, flags
from ml_collections import config_flags

from mixri_jax import user_errors
from mixri_jax.config import check_values
from mixri_jax.datasets.preparation import embedded
from mixri_jax.train import refiner

_CONFIG = config_flags.DEFINE_config_file('config', None, 'A refiner training config (configs/refiner_*.py).')
_WORKDIR = flags.DEFINE_string('workdir', None, "The run's folder: checkpoints, metrics.jsonl, refiner.msgpack.")
_EXPORT = flags.DEFINE_string('export', None, 'Only write the newest verified checkpoint as this params file.')
flags.mark_flags_as_required(['config', 'workdir'])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  check_values(config)
  if _EXPORT.value:
    print(json.dumps(refiner.export_newest(config, _WORKDIR.value, _EXPORT.value)))
    return
  # The data stage first: refiner_train.dataset_dir, or the embedded synthetic training scenes (made if absent).
  refiner.train(config, _WORKDIR.value, config.refiner_train.dataset_dir or embedded.ensure_scenes(config, 'train'))


if __name__ == '__main__':
  user_errors.run(main, 'train_refiner.py')

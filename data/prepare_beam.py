"""Prepares training data with Apache Beam: the files of data/prepare.py, by a pipeline on every core or a cluster.

  # this machine, every core (DirectRunner):
  python data/prepare_beam.py --config configs/paper.py --source MEGAPOSE_GSO_DIR --out data/prepared_gso -- \
      --direct_running_mode=multi_processing --direct_num_workers=0
  # Dataflow, Flink or Spark: their pipeline options after `--` (docs/TRAINING.md has Dataflow's)

Everything before `--` is this program's (the flags of data/prepare.py, without the manual --shard_index /
--num_shards split: the runner spreads the work); everything after it goes to Beam's PipelineOptions. Needs
`pip install -e '.[beam]'`. Prints the pipeline's counters at the end; a failed element is named and leaves the
split without index.json.
"""
import os
import sys

from absl import flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from mixri_jax import user_errors  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config (configs/NAME.py).', lock_config=True)
_SOURCE = flags.DEFINE_string('source', None, 'MegaPose-GSO (or gso_1M) dataset folder.', required=True)
_OUT = flags.DEFINE_string('out', None, 'Prepared dataset folder (config.data.dataset_dir).', required=True)
_SPLIT = flags.DEFINE_enum('split', 'train', ['train', 'val'], 'Which split the source becomes.')
_MODELS_DIR = flags.DEFINE_string('models_dir', None, 'models_normalized/ folder, if not inside --source.')
_RETRIES = flags.DEFINE_integer('retries', 2, 'Further tries of an element that failed with an OSError.')
flags.mark_flags_as_required(['config'])


def main(argv):
  try:
    from mixri_jax.datasets.preparation import beam  # pylint: disable=import-outside-toplevel
  except ImportError as error:
    raise user_errors.UserError(f'apache_beam is not installed ({error}): pip install -e \'.[beam]\', or prepare '
                                'in process with data/prepare.py') from None
  counters = beam.run(_SOURCE.value, _OUT.value, _CONFIG.value, _SPLIT.value, _MODELS_DIR.value, argv[1:],
                      _RETRIES.value)
  print(f'{_OUT.value}/{_SPLIT.value}: complete; ' + ', '.join(f'{k}={v}' for k, v in sorted(counters.items())))


if __name__ == '__main__':
  user_errors.run(main, 'prepare_beam.py')

"""Trains MixRI: `python train.py --config configs/NAME.py --workdir DIR [--config.field=value ...]`.

Started again with the same workdir, a run resumes from its newest checkpoint. With
--config.init_params=PATH.msgpack (exported by mixri_jax.pretrained) a new run starts from those parameters.
With --config.bop_evals.dataset_dir=BOP_DIR, AR on that BOP set goes into metrics.jsonl at every validate_every step.
Several processes: see docs/TRAINING.md.
"""
import logging as std_logging
import os
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from mixri_jax import user_errors
from mixri_jax.config import check_values
from mixri_jax.datasets.preparation import embedded
from mixri_jax.evaluate.network import load_params
from mixri_jax.evaluate.run import training_evaluation
from mixri_jax.train import checkpoints, distributed
from mixri_jax.train.loop import train_and_validate

_ORBAX = f'{os.sep}orbax{os.sep}'


def _quiet_orbax(record: std_logging.LogRecord) -> bool:
  """Orbax narrates every save at INFO, burying the progress bar: dropped. Its warnings and errors show as their
  first line: a failed background save logs its traceback from each of its threads, and the run's own error
  (checkpoints.SaveFailed) says once what failed."""
  if _ORBAX not in record.pathname:
    return True
  if record.levelno < std_logging.WARNING:
    return False
  lines = record.getMessage().splitlines()
  record.msg, record.args = lines[0] if lines else '', ()
  record.exc_info = record.exc_text = record.stack_info = None
  return True


def run(config, workdir: str):
  """What train.py does with its config and workdir once the command line is read (the tests call it too)."""
  check_values(config)  # every field, before the params, the BOP evaluation or the model are touched
  distributed.initialize(config.distributed)  # before anything touches a JAX backend, as loading params does
  # A fine-tune's starting params, checked against config.model before anything is written.
  init_params = load_params(config.init_params, config)[0] if config.init_params else None
  # The BOP evaluation of config.bop_evals (none by default) checks its inputs before training starts.
  on_validation = training_evaluation(config, workdir)
  # The data stage: config.data.dataset_dir, or the embedded dataset, prepared before training starts.
  dataset_dir = embedded.training_data(config)
  return train_and_validate(config, workdir, dataset_dir, on_validation=on_validation, init_params=init_params)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  logging.get_absl_handler().addFilter(_quiet_orbax)
  sys.unraisablehook = checkpoints.quiet_closed_loops(sys.unraisablehook)
  run(flags.FLAGS.config, flags.FLAGS.workdir)


if __name__ == '__main__':
  # Defined when train.py runs, not when it is imported for `run` (beside other modules that define --config).
  config_flags.DEFINE_config_file('config', None, 'Experiment config file (configs/NAME.py[:arg]).',
                                  lock_config=True)
  flags.DEFINE_string('workdir', None, 'Directory for checkpoints, metrics.jsonl and config.json.')
  flags.mark_flags_as_required(['config', 'workdir'])
  user_errors.run(main, 'train.py')

"""Whether the refiner's training step can learn at all: the step of `python train_refiner.py` on one fixed
batch for --steps steps (train.refiner.fixed_batch_losses; docs/RESULTS.md, "Refinement").

  python bench/accuracy/refiner_fixed_batch.py --config configs/refiner_cpu.py --dataset_dir SCENES [--steps 400]

Prints the loss every 25 steps; the last line is one JSON object: the first and last losses and the seconds.
"""
import json
import os
import sys
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from mixri_jax.train import refiner  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'A refiner training config (configs/refiner_*.py).')
_DATASET_DIR = flags.DEFINE_string('dataset_dir', None, 'A MegaPose-GSO folder (the refiner training scenes).')
_STEPS = flags.DEFINE_integer('steps', 400, 'Training steps on the one batch.')
flags.mark_flags_as_required(['config', 'dataset_dir'])


def main(argv):
  del argv
  config = _CONFIG.value
  config.refiner_train.steps = _STEPS.value
  config.refiner_train.warmup_steps = min(config.refiner_train.warmup_steps, _STEPS.value // 10)
  start = time.perf_counter()
  losses = refiner.fixed_batch_losses(config, _DATASET_DIR.value, _STEPS.value)
  for step in range(0, _STEPS.value, 25):
    print(f'step {step}: loss {losses[step]:.5f}')
  print(json.dumps({'first_loss': losses[0], 'last_loss': losses[-1], 'steps': _STEPS.value,
                    'batch_size': config.refiner_train.batch_size, 'seconds': time.perf_counter() - start}))


if __name__ == '__main__':
  app.run(main)

"""The refiner that trains on a 2-core CPU in about an hour (MegaPose's recipe at configs/cpu.py's refiner
layout: a ResNet-10 of width 16, one view, 96 x 128), on a MegaPose-GSO folder:

  python train_refiner.py --config configs/refiner_cpu.py --workdir runs/refiner_cpu \
    --config.refiner_train.dataset_dir=SCENES

Its params (WORKDIR/refiner.msgpack) refine under configs/cpu.py: --config.test.refiner=WORKDIR/refiner.msgpack.
"""
from configs import cpu


def get_config(arg=None):
  c = cpu.get_config(arg)
  c.refiner_train.steps = 3500
  c.refiner_train.batch_size = 16
  c.refiner_train.learning_rate = 1e-3
  c.refiner_train.warmup_steps = 200
  c.refiner_train.iterations_warmup = 1200
  c.refiner_train.checkpoint_every = 100
  return c

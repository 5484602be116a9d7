"""configs/cpu.py at a 160 px crop: 20 x 20 feature cells instead of 14 x 14, the same network and parameters'
shapes. pretrained/cpu160.msgpack holds the shipped network fine-tuned at this size (pretrained/README.md):

  python -m mixri_jax.demo --config configs/cpu160.py
  python eval.py --config configs/cpu160.py --params pretrained/cpu160.msgpack --dataset_dir BOP_DIR ...

Trained with configs/cpu_mix.py:SCANS --config.image_size=160; slower to train and to evaluate than
configs/cpu.py (docs/RESULTS.md, "A larger crop").
"""
from configs import cpu


def get_config(arg=None):
  c = cpu.get_config(arg)
  c.image_size = 160
  return c

"""The paper's configuration (MixRI, ICCV 2025; docs/PROTOCOL.md): every other config starts from this one.

Every field's default is the paper's value, kept with its rule and what it does in one table,
mixri_jax/schema.py (as a page: docs/CONFIG.md).

Usage: python train.py --config configs/paper.py --workdir runs/paper [--config.model.dim=128 ...]
"""
from mixri_jax import schema


def get_config(arg=None):
  del arg
  return schema.defaults()

"""The MixRI network (paper 3.3-3.4): `MixRI(config.model)`."""
from mixri_jax.model.mixri import MixRI, STRIDE

__all__ = ['MixRI', 'STRIDE']

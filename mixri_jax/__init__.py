"""MixRI in JAX/Flax."""

"""Where MixRI's time goes: the encoder and each mixer module alone, forward and forward + backward.

Usage: python bench/bench_modules.py --config configs/paper.py [--batch 2] [--config.model.dtype=bfloat16]
Each part runs jitted on random inputs of the config's shapes (the encoder on the S + 1 images of every
sample; SAP, SAF and MARQ as the mixer with only that module switched on, all its iterations); the backward
pass is the gradient of a scalar of the output with respect to the parameters, compiled with the trainer's
XLA options. Prints one row per part (best wall s and median CPU s per sample, XLA's GFLOP per sample, peak
memory) and, as its last line, one JSON object.
"""
import json
import os
import sys

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench.timing import compiled_stats, machine, matmul_peak, seconds_per_call  # noqa: E402
from mixri_jax.model import kernels  # noqa: E402
from mixri_jax.model.encoder import Encoder  # noqa: E402
from mixri_jax.model.mixer import Mixer  # noqa: E402
from mixri_jax.train.step import compiler_options  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', 'configs/paper.py', 'Experiment config file.', lock_config=True)
_BATCH = flags.DEFINE_integer('batch', 2, 'Samples per call.')
_ITERS = flags.DEFINE_integer('iters', 3, 'Timed calls of each part, after one warm-up call.')


def parts(c, batch, image_size, num_refs, num_points):
  """{name: (flax module, its input arrays, output -> one float32 array)} at the config's shapes."""
  dtype = jnp.dtype(c.dtype)
  keys = jax.random.split(jax.random.key(0), 3)
  cells = (image_size // 8) ** 2
  images = jax.random.randint(keys[0], (batch * (num_refs + 1), image_size, image_size, 3), 0, 256, jnp.uint8)
  tokens = jax.random.normal(keys[1], (batch, num_refs, num_points, c.dim)).astype(dtype)
  visible = jax.random.uniform(keys[2], (batch, num_refs, num_points)) > 0.3
  query = jax.random.normal(keys[2], (batch, cells, c.dim)).astype(dtype)
  path = kernels.resolve(c.kernels)
  attention = kernels.resolve_attention(c.attention, path, dtype, c.dim // c.num_heads)
  encoder = Encoder(c.dim, c.rotations, c.stem_fields, tuple(c.stage_fields), tuple(c.stage_strides),
                    c.blocks_per_stage, dtype, kernels=path, remat=c.remat)
  out = {'encoder': (encoder, (images,), lambda y: y.astype(jnp.float32))}
  for name in ('sap', 'saf', 'marq'):
    mixer = Mixer(c.num_heads, c.mlp_ratio, c.mixer_iters, c.sap_iters, c.saf_iters, c.marq_iters,
                  use_sap=name == 'sap', use_saf=name == 'saf', use_marq=name == 'marq', dtype=dtype,
                  attention=attention, remat=c.remat, scan=kernels.resolve_iterations(c.iterations))
    out[name] = (mixer, (tokens, visible, query),
                 lambda y: y[0].astype(jnp.float32).sum() + y[1].astype(jnp.float32).sum())
  return out


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  config, batch_size = _CONFIG.value, _BATCH.value
  peak, _ = matmul_peak()
  result = {'config': config_flags.get_config_filename(flags.FLAGS['config']),
            'overrides': config_flags.get_override_values(flags.FLAGS['config']), 'machine': machine(),
            'batch': batch_size,
            'matmul_peak_gflops_per_s': peak, 'load_average_before': os.getloadavg()[0]}
  print(f'{"part":10s} {"pass":9s} {"wall s":>7s} {"CPU s":>7s} {"GFLOP":>7s} {"peak MiB":>9s}  (per sample)')
  for name, (module, inputs, scalar) in parts(config.model, batch_size, config.image_size, config.data.num_refs,
                                              config.data.num_points).items():
    params = jax.jit(module.init)(jax.random.key(0), *inputs)['params']
    forward = lambda p, *x: module.apply({'params': p}, *x)
    backward = jax.grad(lambda p, *x: jnp.sum(jnp.sin(scalar(forward(p, *x)))))
    for label, fn, options in (('forward', forward, {}), ('fwd+bwd', backward, compiler_options('cpu'))):
      compiled = jax.jit(fn, compiler_options=options).lower(params, *inputs).compile()
      flops, peak_bytes = compiled_stats(compiled)
      best, _, cpu = seconds_per_call(compiled, params, *inputs, iters=_ITERS.value)
      row = {'wall_s': best / batch_size, 'cpu_s': cpu / batch_size, 'gflop': flops / batch_size / 1e9,
             'peak_mib': peak_bytes / 2 ** 20}
      result[f'{name}_{label}'] = row
      print(f'{name:10s} {label:9s} {row["wall_s"]:7.3f} {row["cpu_s"]:7.3f} {row["gflop"]:7.1f} '
            f'{row["peak_mib"]:9.0f}')
  result['load_average_after'] = os.getloadavg()[0]
  print(json.dumps(result))


if __name__ == '__main__':
  app.run(main)

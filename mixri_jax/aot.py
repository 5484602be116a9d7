"""Compiles the real train step for a TPU slice ahead of time, on a machine without the hardware.

  python -m mixri_jax.aot --config configs/paper.py --topology v5p:4x4x4 [--global_batch 2048]
      [--config.model.dtype=bfloat16] [--config.model.remat=True]
  python -m mixri_jax.aot --config configs/refiner_paper.py --topology v5e:2x2 --part refiner

It lowers and compiles `train.step.jit_train_step`, the function `train.py` runs, over a 'data' mesh of the
topology's chips with the same shardings (the state replicated and donated, the batch split on 'data'), or with
--part refiner one iteration of the refiner's training (train/refiner.iteration_step), and
reads the compiled program's memory analysis, FLOP count and collectives. The host needs `libtpu` (the `aot`
extra) but no TPU: `jax.experimental.topologies` describes the slice. Each line of the report is printed; the
last line is one JSON object.

HBM, peak bf16 FLOP/s and interconnect per chip are the datasheet figures of the chip's generation
(`CHIPS`), because a topology description carries no memory size.
"""
import os

# The host compiles for the TPU from its CPU: JAX must not look for TPU hardware on it, nor libtpu for the
# cloud metadata of a TPU VM (whose absence it reports at length).
os.environ.setdefault('JAX_PLATFORMS', 'cpu')
os.environ.setdefault('TPU_SKIP_MDS_QUERY', '1')
os.environ.setdefault('TPU_WORKER_HOSTNAMES', 'localhost')
# libtpu takes a machine-wide lock for the TPU it drives; a compile-only process drives none, so several
# (a sweep and the tests, say) may run at once.
os.environ.setdefault('ALLOW_MULTIPLE_LIBTPU_LOAD', '1')

import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from absl import flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from mixri_jax import batch as batch_lib  # noqa: E402
from mixri_jax import flops as flop_count  # noqa: E402
from mixri_jax import user_errors  # noqa: E402
from mixri_jax.config import check_values  # noqa: E402
from mixri_jax.model import kernels  # noqa: E402
from mixri_jax.refine.network import init_variables, input_channels  # noqa: E402
from mixri_jax.train import distributed  # noqa: E402
from mixri_jax.train import refiner as refiner_training  # noqa: E402
from mixri_jax.train.step import recipe  # noqa: E402

GIB = 2 ** 30
# Per chip, from Google Cloud's TPU datasheets: HBM, dense bf16 peak, inter-chip interconnect (ICI).
CHIPS = {
    'TPU v4': {'name': 'v4', 'hbm_bytes': 32 * GIB, 'bf16_tflops': 275, 'ici_gbit_per_s': 2400},
    'TPU v5 lite': {'name': 'v5e', 'hbm_bytes': 16 * GIB, 'bf16_tflops': 197, 'ici_gbit_per_s': 1600},
    'TPU v5': {'name': 'v5p', 'hbm_bytes': 95 * GIB, 'bf16_tflops': 459, 'ici_gbit_per_s': 4800},
    'TPU v6 lite': {'name': 'v6e', 'hbm_bytes': 32 * GIB, 'bf16_tflops': 918, 'ici_gbit_per_s': 3584},
}
_COLLECTIVES = ('all-reduce', 'all-gather', 'reduce-scatter', 'all-to-all', 'collective-permute')
_BYTES = {'pred': 1, 's8': 1, 'u8': 1, 'bf16': 2, 'f16': 2, 's16': 2, 'u16': 2, 'f32': 4, 's32': 4, 'u32': 4,
          'f64': 8, 's64': 8, 'u64': 8}


def topology_devices(name: str):
  """The devices of TPU topology `name`; a one-line ValueError naming --topology if there is no such slice."""
  from jax.experimental import topologies
  try:
    return topologies.get_topology_desc(name, 'tpu').devices
  except Exception as error:  # noqa: BLE001  (libtpu's JaxRuntimeError; its first line says why)
    reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    raise ValueError(f'--topology {name!r}: not a TPU slice libtpu can describe ({reason})') from None


def collectives(hlo_text: str) -> list[dict]:
  """Every collective of a compiled HLO module: [{'kind', 'bytes'}], bytes of the op's result (each part of a
  tuple result counted; an async '-start' op counted once, its '-done' not)."""
  found = []
  for line in hlo_text.splitlines():
    match = re.search(r'=\s*(.+?)\s+(' + '|'.join(_COLLECTIVES) + r')(-start)?\(', line)
    if not match:
      continue
    shapes = re.findall(r'\b([a-z]+\d*)\[([\d,]*)\]', match.group(1))
    size = sum(_BYTES.get(dtype, 4) * math.prod(int(d) for d in dims.split(',') if d) for dtype, dims in shapes)
    found.append({'kind': match.group(2), 'bytes': size})
  return found


def for_tpu(config):
  """`config` with 'auto' kernels resolved for the TPU rather than for this host's CPU backend."""
  config.model.kernels = kernels.resolve(config.model.kernels, 'tpu')
  if config.model.kernels == 'xla':
    head_dim = config.model.dim // config.model.num_heads
    config.model.attention = kernels.resolve_attention(config.model.attention, 'xla', config.model.dtype,
                                                       head_dim, 'tpu')
  return config


class OutOfMemory:
  """What the TPU compiler says of a step that does not fit: it refuses to compile it, naming the bytes of
  temporaries it needs. Stands in for the compiled step in `report` (no FLOP count, no collectives)."""

  def __init__(self, temp_bytes: int, argument_bytes: int, message: str):
    self.temp_bytes, self.argument_bytes, self.message = temp_bytes, argument_bytes, message


def _out_of_memory(error, state, batch, chips) -> OutOfMemory:
  """The compiler's refusal for lack of HBM as an OutOfMemory; any other compile error is raised again."""
  text = str(error)
  match = re.search(r'RESOURCE_EXHAUSTED: .*?HLO temporaries \(([\d.]+)([KMGT]?)\)', text)
  if not match:
    raise error
  temp = float(match.group(1)) * 1024 ** ' KMGT'.index(match.group(2) or ' ')
  leaf_bytes = lambda tree, split: sum(math.prod(x.shape) * x.dtype.itemsize // split for x in jax.tree.leaves(tree))
  arguments = leaf_bytes(state, 1) + leaf_bytes(batch, chips)
  return OutOfMemory(int(temp), arguments, text.strip().splitlines()[0])


def compile_train_step(config, devices, global_batch: int):
  """(compiled train step or OutOfMemory, {'wall', 'cpu'} compile seconds, FLOPs per step) for `global_batch`
  samples over a 'data' mesh of `devices`."""
  mesh = distributed.data_mesh(devices)
  if global_batch <= 0 or global_batch % mesh.devices.size:
    raise ValueError(f'--global_batch {global_batch} does not split over the {mesh.devices.size} chips of the '
                     f'topology; pick a positive multiple of {mesh.devices.size}')
  parts = recipe(config)
  abstract_state = jax.eval_shape(parts.init, jax.random.PRNGKey(0))
  with_sharding = lambda tree, sharding: jax.tree.map(
      lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding), tree)
  state = with_sharding(abstract_state, distributed.replicated(mesh))
  batch = with_sharding(batch_lib.train_batch_shapes(config, global_batch), distributed.data_sharded(mesh))
  step = parts.jit_step(mesh)
  start, cpu_start = time.perf_counter(), time.process_time()
  try:
    compiled = step.lower(state, batch).compile()
  except jax.errors.JaxRuntimeError as error:
    compiled = _out_of_memory(error, state, batch, mesh.devices.size)
  compile_s = {'wall': time.perf_counter() - start, 'cpu': time.process_time() - cpu_start}
  flops = parts.flops(abstract_state, batch)
  return compiled, compile_s, flops


def compile_refiner_step(config, devices, global_batch: int):
  """As compile_train_step, for one unrolled iteration of the refiner's training (train/refiner.iteration_step)
  at config.refiner's layout: the variables and optimiser state replicated, the iteration's batch split on
  'data' (XLA inserts the gradients' all-reduce)."""
  mesh = distributed.data_mesh(devices)
  if global_batch <= 0 or global_batch % mesh.devices.size:
    raise ValueError(f'--global_batch {global_batch} does not split over the {mesh.devices.size} chips of the '
                     f'topology; pick a positive multiple of {mesh.devices.size}')
  r = config.refiner
  height, width = r.input_size
  optimizer = refiner_training.make_optimizer(config)
  variables = jax.eval_shape(lambda: init_variables(r))
  opt_state = jax.eval_shape(optimizer.init, variables['params'])
  replicated, split = distributed.replicated(mesh), distributed.data_sharded(mesh)
  with_sharding = lambda tree, sharding: jax.tree.map(
      lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding), tree)
  state = with_sharding((variables['params'], variables['batch_stats'], opt_state), replicated)
  shapes = [(height, width, input_channels(r)), (3, 3), (4, 4), (4, 4), (refiner_training.LOSS_POINTS, 3)]
  batch = tuple(jax.ShapeDtypeStruct((global_batch,) + shape, jnp.float32, sharding=split) for shape in shapes)
  step = refiner_training.iteration_step(config, optimizer)
  jitted = jax.jit(step, out_shardings=(replicated,) * 4, donate_argnums=(0, 1, 2))
  start, cpu_start = time.perf_counter(), time.process_time()
  try:
    compiled = jitted.lower(*state, *batch).compile()
  except jax.errors.JaxRuntimeError as error:
    compiled = _out_of_memory(error, state, batch, mesh.devices.size)
  compile_s = {'wall': time.perf_counter() - start, 'cpu': time.process_time() - cpu_start}
  return compiled, compile_s, flop_count.count(step, *state, *batch)


def report(config, topology: str, global_batch: int, part: str = 'mixri') -> dict:
  """Compiles the train step for `topology` and returns the report's fields."""
  check_values(config)  # before the compile of minutes
  devices = topology_devices(topology)
  chip = CHIPS.get(devices[0].device_kind)
  if chip is None:
    raise ValueError(f'--topology {topology!r}: no datasheet figures for {devices[0].device_kind!r} '
                     f'(known: {", ".join(c["name"] for c in CHIPS.values())})')
  if part == 'refiner':
    global_batch = global_batch or config.refiner_train.batch_size
    compiled, compile_s, flops = compile_refiner_step(config, devices, global_batch)
  else:
    global_batch = global_batch or config.batch_size
    compiled, compile_s, flops = compile_train_step(for_tpu(config), devices, global_batch)
  if isinstance(compiled, OutOfMemory):
    arguments, temp, found = compiled.argument_bytes, compiled.temp_bytes, []
    peak, fits = arguments + temp, False
  else:
    memory = compiled.memory_analysis()
    arguments, temp = memory.argument_size_in_bytes, memory.temp_size_in_bytes
    peak = arguments + memory.output_size_in_bytes - memory.alias_size_in_bytes + temp
    fits, found = peak <= chip['hbm_bytes'], collectives(compiled.as_text())
  return {
      'part': part, 'topology': topology, 'chip': chip['name'], 'chips': len(devices), 'global_batch': global_batch,
      'per_chip_batch': global_batch // len(devices),
      **({'dtype': config.model.dtype, 'remat': config.model.remat, 'kernels': config.model.kernels,
          'iterations': config.model.iterations} if part == 'mixri'
         else {'dtype': 'float32', 'refiner': json.loads(config.refiner.to_json())}),
      'peak_bytes_per_chip': peak, 'hbm_bytes_per_chip': chip['hbm_bytes'],
      'fits': fits, 'argument_bytes_per_chip': arguments, 'temp_bytes_per_chip': temp, 'flops_per_step': flops,
      'bf16_tflops_per_chip': chip['bf16_tflops'], 'ici_gbit_per_s_per_chip': chip['ici_gbit_per_s'],
      'collectives': found, 'collective_bytes_per_step': sum(c['bytes'] for c in found),
      # The CPU seconds of this process hardly depend on what else the host runs; the wall seconds do.
      'compile_s': round(compile_s['wall'], 2), 'compile_cpu_s': round(compile_s['cpu'], 2),
  }


def _define_flags():
  """The command line's flags; defined only when this module runs as the program, so importing it (tests,
  notebooks) leaves absl's global flags alone."""
  config = config_flags.DEFINE_config_file('config', None, 'Experiment config file (configs/NAME.py[:arg]).',
                                           lock_config=True)
  topology = flags.DEFINE_string('topology', None, "TPU slice, e.g. 'v5e:2x2', 'v5p:4x4x4', 'v6e:4x4'.")
  global_batch = flags.DEFINE_integer('global_batch', 0, 'Global batch; 0 = config.batch_size '
                                      '(config.refiner_train.batch_size with --part refiner).')
  part = flags.DEFINE_enum('part', 'mixri', ['mixri', 'refiner'], "What to compile: MixRI's train step or one "
                           "iteration of the refiner's (mixri_jax/train/refiner.py).")
  flags.mark_flags_as_required(['config', 'topology'])
  return config, topology, global_batch, part


def main(argv, config, topology, global_batch, part):
  if len(argv) > 1:
    raise ValueError(f'unexpected arguments: {argv[1:]}')
  result = report(config.value, topology.value, global_batch.value, part.value)
  print(f"{result['topology']}: {result['chips']} x {result['chip']}, batch {result['per_chip_batch']} per chip, "
        f"{result['dtype']}{', remat' if result.get('remat') else ''}: peak {result['peak_bytes_per_chip'] / GIB:.2f} "
        f"of {result['hbm_bytes_per_chip'] / GIB:.0f} GiB per chip ({'fits' if result['fits'] else 'does not fit'}), "
        f"compiled in {result['compile_s']:.1f} s")
  print(json.dumps(result))


if __name__ == '__main__':
  command_line = _define_flags()
  user_errors.run(lambda argv: main(argv, *command_line), 'python -m mixri_jax.aot')

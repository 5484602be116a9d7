"""Shipped parameters: a trained run's params in one file, PATH.msgpack, and its provenance in PATH.json.

  python -m mixri_jax.pretrained --config configs/cpu.py --workdir runs/cpu --out pretrained/cpu.msgpack \
    [--config.field=value ...] [--train_command 'python train.py ...']

The params file is flax.serialization.msgpack_serialize of the params pytree (checkpoint_format, which reads
it): flax's own format, it keeps the nested module names exactly as the model builds them and holds only arrays
(nothing executes when it is read, unlike a pickle). The JSON beside it records the config file and the
overrides of the export command, the training command, the crop size (config.image_size) it was trained at, the
step, the commit, the validation metrics at or before that step, the number of parameters and the file's
sha256. Each is written whole or not at all, the JSON first: a failure never leaves params without their JSON.

`export` reads the newest checkpoint of WORKDIR that restores and verifies against the checksums the trainer
recorded (evaluate/network.restore_params over checkpoint_format), read-only: it may run beside the training
that writes them. A params file is read back by evaluate/network.load_params (as any other source of params),
which checks it against the model built from the config and warns where the config's crop size is not the one
the params were trained at (the network runs at any size, but does worse at another: docs/RESULTS.md).
"""
import hashlib
import json
import os
import shlex
import subprocess

import jax
import ml_collections

from mixri_jax import checkpoint_format
from mixri_jax.evaluate.network import restore_params
from mixri_jax.run_store import RunStore

REPOSITORY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DIRECTORY = os.path.join(REPOSITORY, 'pretrained')


def config_name(config_file: str) -> str:
  """'configs/cpu.py' -> 'cpu'; 'configs/paper.py:arg' -> 'paper-arg'."""
  path, _, arg = config_file.partition(':')
  name = os.path.splitext(os.path.basename(path))[0]
  return f'{name}-{arg}' if arg else name


def default_path(config_file: str) -> str:
  """Where the parameters shipped for a config file lie: REPOSITORY/pretrained/NAME.msgpack."""
  return os.path.join(DIRECTORY, config_name(config_file) + '.msgpack')


def _commit() -> str | None:
  """The repository's HEAD commit, '+dirty' appended where tracked files differ from it; None outside git."""
  try:
    head = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=REPOSITORY, capture_output=True, text=True,
                          check=True).stdout.strip()
    dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'], cwd=REPOSITORY,
                           capture_output=True, text=True, check=True).stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return None
  return head + ('+dirty' if dirty else '')


def validation_at(workdir: str, step: int) -> dict | None:
  """The newest record of WORKDIR/metrics.jsonl at or before `step` with validation metrics (val_*, bop_*):
  {'step': ..., name: value}; None where there is none."""
  for record in reversed(RunStore(workdir).read_metrics()):
    scores = {k: v for k, v in record.items() if k.startswith(('val_', 'bop_'))}
    if record['step'] <= step and scores:
      return {'step': record['step'], **scores}
  return None


def export(workdir: str, config: ml_collections.ConfigDict, out: str, config_file: str = '',
           overrides: dict | None = None, train_command: str = '') -> dict:
  """Writes the params of WORKDIR's newest verified checkpoint to `out` and the provenance JSON beside it;
  returns that JSON's dict. FileNotFoundError where WORKDIR has no checkpoint."""
  if config.test.random_init:
    raise ValueError('test.random_init: export ships trained params; unset it')
  commit = _commit()  # before `out` is written: re-exporting over a tracked file would read as '+dirty'
  params, step = restore_params(config, workdir)
  data = checkpoint_format.params_bytes(params)
  overrides = {k: v if isinstance(v, (bool, int, float, str, type(None))) else repr(v)
               for k, v in (overrides or {}).items()}
  command = train_command or shlex.join(['python', 'train.py', '--config', config_file or '?', '--workdir',
                                         str(workdir)] + [f'--config.{k}={v}' for k, v in overrides.items()])
  info = {'params': os.path.basename(out), 'sha256': hashlib.sha256(data).hexdigest(),
          'num_params': int(sum(leaf.size for leaf in jax.tree.leaves(params))),
          'config': config_file, 'overrides': overrides, 'train_command': command, 'workdir': str(workdir),
          'image_size': int(config.image_size),
          'step': int(step), 'commit': commit, 'validation': validation_at(workdir, step),
          'model': json.loads(config.model.to_json_best_effort())}
  checkpoint_format.write_params_file(out, data, info)
  return info


if __name__ == '__main__':
  from absl import app, flags
  from ml_collections import config_flags

  from mixri_jax import user_errors

  _CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file the run was trained with.',
                                            lock_config=True)
  _WORKDIR = flags.DEFINE_string('workdir', None, 'Training directory whose newest verified checkpoint is exported.')
  _OUT = flags.DEFINE_string('out', None, 'Params file to write (PATH.msgpack; PATH.json is written beside it).')
  _TRAIN_COMMAND = flags.DEFINE_string('train_command', '', 'The command that trained the run, recorded in the '
                                       'JSON; default: the train.py command of --config, --workdir and overrides.')
  flags.mark_flags_as_required(['config', 'workdir', 'out'])

  def _main(argv):
    if len(argv) > 1:
      raise app.UsageError(f'unexpected arguments: {argv[1:]}')
    info = export(_WORKDIR.value, _CONFIG.value, _OUT.value, config_flags.get_config_filename(flags.FLAGS['config']),
                  config_flags.get_override_values(flags.FLAGS['config']), _TRAIN_COMMAND.value)
    print(json.dumps(info, indent=2))

  user_errors.run(_main, 'mixri_jax.pretrained')

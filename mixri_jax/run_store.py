"""A training run's folder, WORKDIR, known in one place: where each of its files lies, and its small files read
and written.

  WORKDIR/config.json                  the run's config, recorded once it is known to fit the checkpoints
  WORKDIR/metrics.jsonl                one record per logged step (train/metrics.py appends them)
  WORKDIR/lock                         the pid and host of the run that writes there (train/workdir_lock.py)
  WORKDIR/checkpoints/STEP             orbax checkpoints (checkpoint_format.py: their items and checksums)
  WORKDIR/checkpoints_unreadable/STEP  checkpoints a resume could not read, set aside for inspection
  WORKDIR/events.out.tfevents.*        TensorBoard's events, with config.tensorboard
  WORKDIR/evals/STEP/                  the BOP evaluation's CSV at each validation, with config.bop_evals
  WORKDIR/refiner.msgpack              the refiner trainer's params, at the end of its run

WORKDIR may be a local folder (made absolute: orbax needs that) or any path etils.epath reads (gs://...): every
file here goes through etils.epath, and config.json and metrics.jsonl are written whole or not at all (a
temporary file renamed, or on an object store one upload). Trained params leave a run through `evaluate/network.load_params` (any source)
and `mixri_jax.pretrained` (a params file and its provenance).
"""
from etils import epath

from mixri_jax.config import upgrade_recorded
from mixri_jax.files import FormatError, atomic_write, forget_listings, is_local, load_json, read_json_lines

CHECKPOINTS = 'checkpoints'
UNREADABLE = CHECKPOINTS + '_unreadable'


class RunStore:
  """The files of the run in `workdir` (a local folder or an etils.epath URL; it need not exist yet)."""

  def __init__(self, workdir):
    path = epath.Path(workdir)
    self.root = path.resolve() if is_local(str(workdir)) else path
    self.config_path = self.root / 'config.json'
    self.metrics_path = self.root / 'metrics.jsonl'
    self.lock_path = self.root / 'lock'
    self.checkpoints = self.root / CHECKPOINTS
    self.unreadable = self.root / UNREADABLE
    self.refiner_params = self.root / 'refiner.msgpack'

  def evals(self, step: int) -> epath.Path:
    """The folder of the BOP evaluation's outputs at step `step`."""
    return self.root / 'evals' / str(step)

  def __str__(self) -> str:
    return str(self.root)

  @classmethod
  def of_checkpoint(cls, path) -> tuple['RunStore', int] | None:
    """(the run, the step) of a path naming one checkpoint, WORKDIR/checkpoints/STEP; None for any other."""
    path = epath.Path(path)
    if path.parent.name == CHECKPOINTS and path.name.isdigit():
      return cls(path.parent.parent), int(path.name)
    return None

  def saved_steps(self) -> list[int]:
    """The steps of the checkpoint folders in WORKDIR/checkpoints, in order ([] where there are none yet), as
    they are now: a remote folder is listed anew (files.forget_listings), not from what this process saw of it
    before (a training run beside an evaluation adds checkpoints). Orbax names a checkpoint by its step once it
    is complete (a save in progress has a temporary name)."""
    forget_listings(str(self.checkpoints))
    if not self.checkpoints.is_dir():
      return []
    return sorted(int(p.name) for p in self.checkpoints.iterdir() if p.name.isdigit())

  def read_config(self) -> dict | None:
    """The config the run recorded (config.json as nested dicts, every renamed field under its name now); None
    where there is none yet; FormatError naming the file where it is not JSON."""
    if not self.config_path.exists():
      return None
    recorded = load_json(str(self.config_path))
    if not isinstance(recorded, dict):
      raise FormatError(f'{self.config_path}: not a config (a JSON object)')
    return upgrade_recorded(recorded)

  def write_config(self, config) -> None:
    """Records `config` (a ConfigDict) as WORKDIR/config.json."""
    self.write_text(self.config_path, config.to_json_best_effort(indent=2))

  def read_metrics(self) -> list[dict]:
    """Every record of WORKDIR/metrics.jsonl, in order ([] where there is none); a tail a crash left cut is
    dropped with a warning (files.read_json_lines)."""
    if not self.metrics_path.exists():
      return []
    return read_json_lines(str(self.metrics_path), torn_tail=True)

  def write_text(self, path: epath.Path, text: str) -> None:
    """Writes one of the run's files whole or not at all (files.atomic_write: a temporary file renamed, or on an
    object store one upload)."""
    atomic_write(str(path), lambda f: f.write(text.encode()))


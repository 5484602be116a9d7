"""WORKDIR/metrics.jsonl: one JSON object per logged step, written by process 0 only.

With `tensorboard` set (config.tensorboard) the same scalars also go to TensorBoard event files in WORKDIR
(tensorboardX, the optional `tensorboard` dependency), so `tensorboard --logdir runs/` shows every run.

WORKDIR is any path etils.epath reads. On a local disk records are appended and flushed one by one; an object
store has no append, so there the file is rewritten whole (it holds one line per logged step) at each record.
A crash can leave the appended file with its last line cut or NUL bytes at its end: reading drops those lines
with a warning (RunStore.read_metrics), and a resumed run rewrites the file without them.
"""
import json
import math
import os

import numpy as np

from mixri_jax.files import is_local
from mixri_jax.run_store import RunStore


def _plain(value):
  """A JSON-ready Python number for a scalar metric (NaN and Inf written as null, which JSON can hold)."""
  value = float(np.asarray(value))
  return value if math.isfinite(value) else None


def _event_writer(store: RunStore, resume_step: int):
  """A tensorboardX SummaryWriter on WORKDIR. A resumed run purges the events a killed run wrote after
  `resume_step`, as it drops their metrics.jsonl records."""
  try:
    import tensorboardX  # optional: only runs that ask for TensorBoard files need it
  except ImportError:
    raise ImportError('config.tensorboard=True needs tensorboardX: pip install tensorboardX==2.6.5') from None
  # The suffix keeps two writers of one second (a quick resume) from sharing, and truncating, one file.
  return tensorboardX.SummaryWriter(str(store.root), purge_step=resume_step + 1 if resume_step > 0 else None,
                                    filename_suffix=f'.{os.getpid()}.from{resume_step}')


class MetricsWriter:
  """Appends records {'step': int, name: float, ...} to WORKDIR/metrics.jsonl.

  A resumed run first drops the records after its resume step (they were written by the killed run after its
  last checkpoint and will be written again), so the file reads as one uninterrupted run.
  """

  def __init__(self, store: RunStore, resume_step: int, enabled: bool = True, tensorboard: bool = False):
    self.store, self.path = store, store.metrics_path
    self._events = _event_writer(store, resume_step) if enabled and tensorboard else None
    self.enabled = enabled
    self._append = is_local(str(store.root))
    self._lines = []
    if enabled:
      self._lines = [json.dumps(r) + '\n' for r in store.read_metrics() if r['step'] <= resume_step]
      self._rewrite()

  def _rewrite(self) -> None:
    self.store.write_text(self.path, ''.join(self._lines))

  def close(self) -> None:
    """Writes out and closes the TensorBoard events (metrics.jsonl is complete after every write)."""
    if self._events is not None:
      self._events.close()

  def write(self, step: int, scalars: dict) -> None:
    """Appends one record (none for empty `scalars`); flushed at once, so a killed run loses no written line."""
    if not self.enabled or not scalars:
      return
    record = {'step': int(step), **{name: _plain(value) for name, value in scalars.items()}}
    self._lines.append(json.dumps(record) + '\n')
    if self._events is not None:
      for name, value in record.items():
        if name != 'step' and value is not None:
          self._events.add_scalar(name, value, int(step))
      self._events.flush()  # tensorboardX writes on a thread: what it still holds is written by close()
    if self._append:
      with self.path.open('a') as f:
        f.write(self._lines[-1])
    else:
      self._rewrite()

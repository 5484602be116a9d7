"""WORKDIR/metrics.jsonl: one JSON object per logged step, written by process 0 only.

With `tensorboard` set (config.tensorboard) the same scalars also go to TensorBoard event files in WORKDIR
(tensorboardX, the optional `tensorboard` dependency), so `tensorboard --logdir runs/` shows every run.

WORKDIR is any path etils.epath reads. On a local disk records are appended and flushed one by one. An object
store has no append, so there the file is uploaded whole (it holds one line per logged step): at every `flush`
(the trainers flush before each checkpoint save, so every record up to the newest checkpoint is kept; the later
ones a crash loses, a resumed run writes again anyway), at the end, and otherwise at most every
REMOTE_EVERY_S seconds, not at each record, which would upload the whole log every step.
A crash can leave the appended file with its last line cut or NUL bytes at its end: reading drops those lines
with a warning (RunStore.read_metrics), and a resumed run rewrites the file without them.
"""
import json
import math
import os
import time

import numpy as np

from mixri_jax.files import is_local
from mixri_jax.run_store import RunStore

REMOTE_EVERY_S = 30.0  # at most this long between uploads of a remote metrics.jsonl, unless flushed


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
  """Appends records {'step': int, name: float, ...} to WORKDIR/metrics.jsonl (on an object store: see above).

  A resumed run first drops the records after its resume step (they were written by the killed run after its
  last checkpoint and will be written again), so the file reads as one uninterrupted run.
  """

  def __init__(self, store: RunStore, resume_step: int, enabled: bool = True, tensorboard: bool = False):
    self.store, self.path = store, store.metrics_path
    self._events = _event_writer(store, resume_step) if enabled and tensorboard else None
    self.enabled = enabled
    self._append = is_local(str(store.root))
    self._lines, self._written, self._uploaded = [], 0, 0.0
    if enabled:  # the file as this run starts: without the records after resume_step
      self._lines = [json.dumps(r) + '\n' for r in store.read_metrics() if r['step'] <= resume_step]
      self._write_whole()

  def _write_whole(self) -> None:
    self.store.write_text(self.path, ''.join(self._lines))
    self._written, self._uploaded = len(self._lines), time.monotonic()

  def flush(self) -> None:
    """Uploads a remote metrics.jsonl with every record so far (a local one is written at each record)."""
    if self.enabled and not self._append and self._written < len(self._lines):
      self._write_whole()

  def close(self) -> None:
    """Writes out metrics.jsonl, and the TensorBoard events, and closes them."""
    self.flush()
    if self._events is not None:
      self._events.close()

  def write(self, step: int, scalars: dict) -> None:
    """Appends one record (none for empty `scalars`): on a local disk flushed at once, so a killed run loses no
    written line; on an object store uploaded by the next `flush`, or now if the last upload is REMOTE_EVERY_S
    old."""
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
    elif time.monotonic() - self._uploaded >= REMOTE_EVERY_S:
      self.flush()

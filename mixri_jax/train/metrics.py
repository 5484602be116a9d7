"""WORKDIR/metrics.jsonl: one JSON object per logged step, written by process 0 only."""
import json
import math
import os

import numpy as np


def read_metrics(workdir: str) -> list[dict]:
  """Every record of WORKDIR/metrics.jsonl, in order ([] when there is none)."""
  path = os.path.join(workdir, 'metrics.jsonl')
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def _plain(value):
  """A JSON-ready Python number for a scalar metric (NaN and Inf written as null, which JSON can hold)."""
  value = float(np.asarray(value))
  return value if math.isfinite(value) else None


class MetricsWriter:
  """Appends records {'step': int, name: float, ...} to WORKDIR/metrics.jsonl.

  A resumed run first drops the records after its resume step (they were written by the killed run after its
  last checkpoint and will be written again), so the file reads as one uninterrupted run.
  """

  def __init__(self, workdir: str, resume_step: int, enabled: bool = True):
    self.path = os.path.join(workdir, 'metrics.jsonl')
    self.enabled = enabled
    if enabled:
      kept = [r for r in read_metrics(workdir) if r['step'] <= resume_step]
      temporary = self.path + '.tmp'
      with open(temporary, 'w') as f:
        f.writelines(json.dumps(r) + '\n' for r in kept)
      os.replace(temporary, self.path)

  def write(self, step: int, scalars: dict) -> None:
    """Appends one record (none for empty `scalars`); flushed at once, so a killed run loses no written line."""
    if not self.enabled or not scalars:
      return
    record = {'step': int(step), **{name: _plain(value) for name, value in scalars.items()}}
    with open(self.path, 'a') as f:
      f.write(json.dumps(record) + '\n')

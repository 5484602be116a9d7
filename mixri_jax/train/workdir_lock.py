"""One writer per workdir: WORKDIR/lock holds the pid and host of the run that writes there.

Two runs on one workdir would race on metrics.jsonl and on each other's temporary checkpoints, so the second
is refused. The lock is removed when its run ends, however it ends short of SIGKILL; a lock left by a killed
run (a pid no longer alive on this same host) is taken over with a warning. A lock from another host cannot be
checked from here and is never taken over: the message says which host and pid hold it. A lock file is created,
then written: one that still cannot be read TORN_AFTER_S seconds after it was made is what a crash between the
two leaves (or a power loss, NUL bytes), never a live run, and is taken over with a warning too.
"""
import json
import os
import socket
import time

from absl import logging
from etils import epath

from mixri_jax.files import is_local
from mixri_jax.run_store import RunStore
from mixri_jax.user_errors import UserError

TORN_AFTER_S = 30  # a live run writes its lock within a moment of creating it


class WorkdirLocked(UserError, RuntimeError):
  """Another live run holds the workdir's lock."""


def _alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # alive, owned by another user
    return True
  return True


def _read(path: epath.Path) -> dict:
  try:
    holder = json.loads(path.read_text())
    return holder if isinstance(holder, dict) else {}
  except (OSError, ValueError):
    return {}


def _age_s(path: epath.Path) -> float | None:
  """Seconds since `path` was last written; None where it is gone."""
  try:
    return time.time() - path.stat().mtime
  except OSError:
    return None


class WorkdirLock:
  """acquire() takes WORKDIR/lock or raises WorkdirLocked naming its holder; release() removes it if it is
  still this process's. Also a context manager."""

  def __init__(self, store: RunStore):
    self.workdir, self.path = store.root, store.lock_path
    self.holder = {'pid': os.getpid(), 'host': socket.gethostname(), 'since': time.strftime('%Y-%m-%d %H:%M:%S')}
    self._local = is_local(str(store.root))

  def _create(self) -> bool:
    """Writes the lock file unless one exists (atomically so on a local file system); returns whether it did."""
    content = json.dumps(self.holder).encode()
    if not self._local:
      if self.path.exists():
        return False
      self.path.write_bytes(content)
      return True
    try:
      handle = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
      return False
    with os.fdopen(handle, 'wb') as f:
      f.write(content)
    return True

  def acquire(self) -> 'WorkdirLock':
    self.workdir.mkdir(parents=True, exist_ok=True)
    for _ in range(3):  # a stale lock removed by a competing process can make one attempt lose the race
      if self._create():
        return self
      holder = _read(self.path)
      pid, host = holder.get('pid'), holder.get('host')
      dead = isinstance(pid, int) and host == self.holder['host'] and not _alive(pid)
      age = None if holder else _age_s(self.path)
      if not (dead or (age is not None and age > TORN_AFTER_S)):
        if not holder and age is None:
          continue  # released between our attempt and the read
        who = f'pid {pid} on host {host}' if holder else 'an unreadable lock file'
        raise WorkdirLocked(f'{self.path}: the workdir is in use by {who} (since {holder.get("since", "?")}); '
                            'one run per workdir. If that run is gone, delete the lock file')
      if dead:
        logging.warning('%s: taking over the lock of pid %d on this host, which is no longer running', self.path,
                        pid)
      else:
        logging.warning('%s: taking over a lock file that cannot be read %d s after it was made (a crash while '
                        'it was written)', self.path, age)
      stale = self.path.parent / f'{self.path.name}.stale.{os.getpid()}'
      try:
        self.path.rename(stale)
        stale.unlink()
      except OSError:
        pass  # another process took it over first; the next attempt finds its lock
    raise WorkdirLocked(f'{self.path}: could not take the lock (other processes keep taking it)')

  def release(self) -> None:
    if _read(self.path) == self.holder:
      try:
        self.path.unlink()
      except OSError:
        pass

  def __enter__(self):
    return self.acquire()

  def __exit__(self, *exc):
    self.release()

"""Files written whole or not at all, and JSON read and written with one-line errors: the project's one atomic
writer, one JSON reader, one JSON-lines reader and one JSON writer (the readers and writers of every format call
these).

A path with a scheme (gs://bucket/..., s3://...) is read through etils.epath (fsspec: gcsfs for gs://); a plain
path with the standard library. Writing stays local: a writer on a cluster writes a local file and copies it
whole to where it belongs (`copy_out`), which object stores make appear at once.
"""
import io
import json
import os
import tempfile

from absl import logging


class FormatError(ValueError):
  """Bad input data; the message is one line that starts with the offending file."""


class MissingFileError(FormatError, FileNotFoundError):
  """A file the input must have is absent: bad input (a FormatError) and a FileNotFoundError alike, so that
  callers catching either see it."""


def _umask():
  """The process's umask, read without changing it where /proc tells it (os.umask can only be read by setting
  it, which would race with other threads creating files)."""
  try:
    with open('/proc/self/status') as status:
      for line in status:
        if line.startswith('Umask:'):
          return int(line.split()[1], 8)
  except OSError:
    pass
  mask = os.umask(0o022)
  os.umask(mask)
  return mask


def is_local(path) -> bool:
  """Whether `path` names a file of this machine (no scheme such as gs://)."""
  return '://' not in os.fspath(path)


REMOTE_BUFFER = 16 << 20  # bytes asked for at once from an object store: a 1 GB tar is 64 requests


def open_binary(path, sequential=True):
  """`path` opened for reading bytes, from this machine or (a path with a scheme) through etils.epath; there,
  for a `sequential` reader, read ahead REMOTE_BUFFER bytes at a time (the reader's small blocks come from that
  buffer), else as asked (random reads of a few records: each seek and read is one request)."""
  if is_local(path):
    return open(path, 'rb')
  from etils import epath  # pylint: disable=import-outside-toplevel
  remote = epath.Path(path).open('rb')
  return io.BufferedReader(remote, buffer_size=REMOTE_BUFFER) if sequential else remote


def exists(path) -> bool:
  """os.path.exists, for a local path or (through etils.epath) one with a scheme."""
  if is_local(path):
    return os.path.exists(path)
  from etils import epath  # pylint: disable=import-outside-toplevel
  return epath.Path(path).exists()


def forget_listings(path) -> None:
  """For a path with a scheme: forgets the listings of the folder `path` and of the folders above it that this
  process's fsspec file system keeps (etils.epath's gs://), so that the next listing asks the store: another
  process (a training run) may have written there since. Nothing for a local path."""
  if is_local(path):
    return
  from etils.epath import backend  # pylint: disable=import-outside-toplevel  (epath's own fsspec instance)
  backend.fsspec_backend.fs(os.fspath(path)).invalidate_cache(os.fspath(path))


def copy_out(local_path, path):
  """Copies the finished local file to `path` (a local path: an atomic rename-in; else through etils.epath, in
  one upload that the object store makes visible whole)."""
  if is_local(path):
    def copy(f):
      with open(local_path, 'rb') as source:
        while chunk := source.read(1 << 24):
          f.write(chunk)
    atomic_write(path, copy)
    return
  from etils import epath  # pylint: disable=import-outside-toplevel
  with open(local_path, 'rb') as source, epath.Path(path).open('wb') as f:  # object stores have no folders
    while chunk := source.read(1 << 24):
      f.write(chunk)


def copy_in(path, local_path):
  """Copies `path` (local, or through etils.epath) to the local `local_path`, atomically."""
  def copy(f):
    with open_binary(path) as source:
      while chunk := source.read(1 << 24):
        f.write(chunk)
  atomic_write(local_path, copy)


def remove(path):
  """Removes the file at `path` (local, or through etils.epath)."""
  if is_local(path):
    os.remove(path)
    return
  from etils import epath  # pylint: disable=import-outside-toplevel
  epath.Path(path).unlink()


def _upload_whole(path, write):
  """write(a local temporary path), then that file uploaded to `path` in one piece (copy_out)."""
  with tempfile.TemporaryDirectory(prefix='mixri-upload-') as staging:
    local = os.path.join(staging, 'file')
    write(local)
    copy_out(local, path)


def atomic_path(path, write):
  """Calls write(temporary path) for a writer that takes a file name (array_record's), then renames the file to
  `path`, as atomic_write does (or, for a path with a scheme, uploads it whole)."""
  if not is_local(path):
    _upload_whole(path, write)
    return
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  handle, temporary = tempfile.mkstemp(dir=folder, prefix='.' + os.path.basename(path), suffix='.tmp')
  try:
    os.fchmod(handle, 0o666 & ~_umask())
    os.close(handle)
    write(temporary)
    os.replace(temporary, path)
  except BaseException:
    if os.path.exists(temporary):
      os.unlink(temporary)
    raise


def atomic_write(path, write):
  """Calls write(binary file) on a fresh temporary file beside `path`, then renames it to `path`: a file that
  exists is complete, and processes writing the same file at once do not mix their bytes. The file gets the
  mode a plain open() would give it (0666 less the umask), not the 0600 of a temporary file. A path with a
  scheme (gs://...) is written to a local temporary file first, then uploaded whole (copy_out)."""
  def write_file(temporary):
    with open(temporary, 'wb') as f:
      write(f)
  atomic_path(path, write_file)


def user_cache_dir(*parts: str) -> str:
  """A folder of the user's cache: $XDG_CACHE_HOME/mixri-jax/PARTS (~/.cache/mixri-jax/PARTS)."""
  base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
  return os.path.join(base, 'mixri-jax', *parts)


def parse_json(data, source):
  """Decodes JSON bytes/str; FormatError naming `source` if it is not valid JSON."""
  try:
    return json.loads(data)
  except (UnicodeDecodeError, json.JSONDecodeError) as error:
    raise FormatError(f'{source}: invalid JSON ({error})') from None


def load_json(path):
  """The content of a JSON file. A missing file raises MissingFileError, a malformed one FormatError, each one
  line that starts with the path."""
  try:
    with open_binary(path) as f:
      return parse_json(f.read(), path)
  except FileNotFoundError:
    raise MissingFileError(f'{path}: no such file') from None


def read_json_lines(path, torn_tail=False):
  """The values of a JSON-lines file (one JSON value per line, blank lines skipped), local or through
  etils.epath. A line that is not JSON is a FormatError naming the file and the line, except, with `torn_tail`,
  at the end of a file the program appends to, which a crash leaves cut: a kill mid-write cuts the last line
  short, a power loss while the file grew leaves NUL bytes where the unwritten lines were. Those trailing lines
  are dropped with a warning that names the file and the lines. A missing file raises MissingFileError."""
  try:
    with open_binary(path) as f:
      lines = f.read().split(b'\n')
  except FileNotFoundError:
    raise MissingFileError(f'{path}: no such file') from None
  values, unreadable = [], []
  for number, line in enumerate(lines, start=1):
    if not line.strip():  # NUL bytes are not whitespace: a line of them stays, and is unreadable
      continue
    try:
      value = json.loads(line)
    except ValueError:  # json.JSONDecodeError, or UnicodeDecodeError on bytes that are not UTF-8
      unreadable.append(number)
      continue
    if unreadable:  # a readable line after an unreadable one: not what a crash leaves
      raise FormatError(f'{path}: line {unreadable[0]} is not JSON')
    values.append(value)
  if unreadable and not torn_tail:
    raise FormatError(f'{path}: line {unreadable[0]} is not JSON')
  if unreadable:
    shown = f'line {unreadable[0]}' if len(unreadable) == 1 else f'lines {unreadable[0]}-{unreadable[-1]}'
    logging.warning('%s: %s cut short or NUL bytes (a crash while the file was appended to): dropped', path, shown)
  return values


def write_json(path, content):
  """Writes `content` as JSON atomically, laid out as the BOP toolkit writes its files: one entry of a top-level
  dict (in key order) or list per line, keys sorted inside entries; anything else on one line."""
  if isinstance(content, dict):
    items = sorted(content.items(), key=lambda kv: kv[0])
    text = '{\n' + ',\n'.join(f'  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}' for k, v in items) + '\n}'
  elif isinstance(content, list):
    text = '[\n' + ',\n'.join(f'  {json.dumps(v, sort_keys=True)}' for v in content) + '\n]'
  else:
    text = json.dumps(content, sort_keys=True)
  atomic_write(path, lambda f: f.write((text + '\n').encode()))

"""Prepared training data on disk: fixed-shape sample shards, their index, and one reference bank per object.

  DIR/banks/obj_{obj_id:06d}.npz        references.RefBank (rgb, depth, mask, K, T_m2c of 162 views), compressed
  DIR/banks/obj_{obj_id:06d}.views.npy  the same views uncompressed (views_dtype), memory-mapped by the
                                        preparation (depth, cameras) and the loader (rgb of S views)
  DIR/banks/obj_{obj_id:06d}.key.json   what the bank was rendered from (datasets/references/cache.py)
  DIR/{split}/shard-{index:06d}.array_record  an ArrayRecord file of n records, record k the bytes of sample k
                                        (one sample_dtype record), each compressed alone (COMPRESSION)
  DIR/{split}/shard-{index:06d}.banks.json  the keys of the banks the shard's samples were made from
  DIR/{split}/meta.json                 what the shards were prepared with (source, shard count, the config
                                        fields of prepare.RECIPE_FIELDS)
  DIR/{split}/index.json                written once every shard exists: [{"file", "count"}] in shard order

Every file is written to a temporary name and renamed, so a file that exists is complete: a preparation killed
mid-way resumes by skipping the shards already there (a shard counts once its .banks.json, written after it,
exists). The shards are read through grain's ArrayRecordDataSource, from a local folder or gs:// (the banks'
views through etils.epath there); the earlier format, a plain .npy of the same records memory-mapped
(allow_pickle=False), is still read, and written with shard_format='.npy'.
"""
import dataclasses
import os

import numpy as np

from mixri_jax.files import FormatError, atomic_path, atomic_write, exists, is_local, load_json, open_binary, \
    write_json

RECORDS, NPY = '.array_record', '.npy'
SHARD_FORMATS = (RECORDS, NPY)
# Each record is compressed alone (group_size 1: a read inflates one sample). zstd level 1 was chosen by
# measurement over uncompressed, snappy, zstd 1/3 and brotli (docs/BENCHMARKS.md, "Prepared shards").
COMPRESSION = 'zstd:1'

KEY_LENGTH = 32  # bytes of a scene key kept in a sample, for messages


def sample_dtype(image_size, num_refs, num_points):
  """The record of one training sample (docs/DATA.md). Occlusion flags are stored as uint8 (0/1).

  query: the query crop I_0 [R, R, 3]; K_crop: K' = M K; T_m2c: metres; ref_ids: S bank views (FPS);
  points: p [N, 3] object frame, metres; ref_uv, ref_occ: u, O [S, N] in reference pixels; query_uv,
  query_occ: u0, O0 [N] in crop pixels, (-1, -1) outside the crop; obj_id, key, instance: where it came from.
  """
  R, S, N = image_size, num_refs, num_points
  return np.dtype([
      ('query', np.uint8, (R, R, 3)), ('K_crop', np.float32, (3, 3)), ('T_m2c', np.float32, (4, 4)),
      ('obj_id', np.int32), ('ref_ids', np.int16, (S,)), ('points', np.float32, (N, 3)),
      ('ref_uv', np.float32, (S, N, 2)), ('ref_occ', np.uint8, (S, N)), ('query_uv', np.float32, (N, 2)),
      ('query_occ', np.uint8, (N,)), ('key', f'S{KEY_LENGTH}'), ('instance', np.int16)])


def shard_name(index, shard_format=RECORDS):
  return f'shard-{index:06d}{shard_format}'


def shard_format(path):
  """The format of a shard file, by its name: RECORDS or NPY (anything else is a FormatError naming it)."""
  for extension in SHARD_FORMATS:
    if path.endswith(extension):
      return extension
  raise FormatError(f'{path}: not a shard file (expected a name ending in one of {SHARD_FORMATS})')


def shard_banks_path(shard_path):
  """The bank keys {obj_id: key} a shard was made from, beside it: shard-NNNNNN.banks.json."""
  return shard_path[:-len(shard_format(shard_path))] + '.banks.json'


def bank_path(root, obj_id):
  return os.path.join(root, 'banks', f'obj_{obj_id:06d}.npz')


def bank_views_path(root, obj_id):
  return os.path.join(root, 'banks', f'obj_{obj_id:06d}.views.npy')


def views_dtype(image_size):
  """One reference view as stored for random access: rgb [R, R, 3] uint8, depth [R, R] float32 metres (0 =
  background, so the mask is depth > 0), K [3, 3], T_m2c [4, 4] float32. Reading S views of a bank touches
  only those S records, where the compressed .npz must be inflated whole (its cost: docs/BENCHMARKS.md, data engine)."""
  R = image_size
  return np.dtype([('rgb', np.uint8, (R, R, 3)), ('depth', np.float32, (R, R)), ('K', np.float32, (3, 3)),
                   ('T_m2c', np.float32, (4, 4))])


def views_of_bank(bank):
  """A references.RefBank -> its [V] array of views_dtype."""
  views = np.zeros(len(bank), views_dtype(bank.rgb.shape[1]))
  for name in ('rgb', 'depth', 'K', 'T_m2c'):
    views[name] = getattr(bank, name)
  return views


def save_array(path, array):
  """np.save(path, array) atomically."""
  atomic_write(path, lambda f: np.save(f, np.ascontiguousarray(array), allow_pickle=False))


def open_array(path):
  """Memory-maps a .npy written by save_array; a missing or damaged file is a FormatError naming it."""
  if not os.path.exists(path):
    raise FormatError(f'{path}: no such file')
  try:
    return np.load(path, mmap_mode='r', allow_pickle=False)
  except (OSError, ValueError) as error:
    raise FormatError(f'{path}: unreadable array ({error})') from None


def save_records(path, samples, compression=COMPRESSION):
  """Writes the [n] samples as an ArrayRecord file at `path` (local), record k = samples[k]'s bytes, each
  record compressed alone with `compression` (array_record's option: 'uncompressed', 'snappy', 'zstd:L',
  'brotli:L'); atomically."""
  from array_record.python import array_record_module  # pylint: disable=import-outside-toplevel
  samples = np.ascontiguousarray(samples)

  def write(temporary):
    writer = array_record_module.ArrayRecordWriter(temporary, f'group_size:1,{compression}')
    try:
      for k in range(len(samples)):
        writer.write(samples[k:k + 1].tobytes())
    finally:
      writer.close()
  atomic_path(path, write)


def save_shard(path, samples, compression=COMPRESSION):
  """The samples of one shard at `path`, in the format its name says (save_records or save_array)."""
  if shard_format(path) == NPY:
    save_array(path, samples)
  else:
    save_records(path, samples, compression)


def open_record_file(path):
  """An array_record reader of `path` (local or gs://) opened for random reads; a missing, truncated or foreign
  file is a FormatError naming it."""
  from array_record.python import array_record_module  # pylint: disable=import-outside-toplevel
  try:
    reader = array_record_module.ArrayRecordReader(path, 'readahead_buffer_size:0')
    if not reader.ok():
      reader.close()  # raises the reason
  except (RuntimeError, OSError, ValueError) as error:
    missing = is_local(path) and not os.path.exists(path)
    raise FormatError(f'{path}: no such file' if missing else
                      f'{path}: not a readable ArrayRecord file (truncated or foreign? '
                      f'{str(error).splitlines()[0] if str(error) else type(error).__name__})') from None
  return reader


def check_shard(path, count, record_size):
  """Opens the shard at `path` once and checks it holds `count` records of `record_size` bytes (the first one
  read); a missing, truncated, foreign or differently sized shard is a FormatError naming the file."""
  if shard_format(path) == NPY:
    array = open_array(path)
    found, size = len(array), array.dtype.itemsize if array.dtype.names else None
  else:
    reader = open_record_file(path)
    try:
      found = reader.num_records()
      size = len(reader.read([0])[0]) if found else record_size
    except (RuntimeError, OSError, ValueError) as error:
      raise FormatError(f'{path}: unreadable record ({str(error).splitlines()[0]})') from None
    finally:
      reader.close()
  if found != count:
    raise FormatError(f'{path}: {found} samples where index.json records {count} (truncated?)')
  if size != record_size:
    raise FormatError(f'{path}: records of {size} bytes, not the {record_size} of this config\'s samples (a '
                      'foreign file, or prepared with other sizes?)')


def count_samples(path):
  """The number of samples in a shard file."""
  if shard_format(path) == NPY:
    return int(len(open_array(path)))
  reader = open_record_file(path)
  try:
    return int(reader.num_records())
  finally:
    reader.close()


def load_shard(path, dtype):
  """All samples of a shard file as an [n] array of `dtype` (for tools and tests: the loader reads records one at
  a time)."""
  if shard_format(path) == NPY:
    return np.array(open_array(path))
  reader = open_record_file(path)
  try:
    return np.frombuffer(b''.join(reader.read_all()), dtype)
  finally:
    reader.close()


def find_shard(split_dir, index):
  """The path of shard `index` of a split in whichever format it was written (the default format's name if
  neither exists)."""
  paths = [os.path.join(split_dir, shard_name(index, extension)) for extension in SHARD_FORMATS]
  return next((p for p in paths if exists(p)), paths[0])


def write_index(split_dir, num_shards):
  """Writes index.json once all `num_shards` shards exist; returns whether the split is complete."""
  paths = [find_shard(split_dir, i) for i in range(num_shards)]
  if not all(exists(p) and exists(shard_banks_path(p)) for p in paths):
    return False
  write_json(os.path.join(split_dir, 'index.json'),
             {'shards': [{'file': os.path.basename(p), 'count': count_samples(p)} for p in paths]})
  return True


def read_index(split_dir):
  """The shard list [(path, count)] of a prepared split (a local folder or gs://...); a split still being
  prepared is a clear error."""
  path = os.path.join(split_dir, 'index.json')
  if not exists(path):
    meta_path = os.path.join(split_dir, 'meta.json')
    if is_local(meta_path) and os.path.exists(meta_path):
      expected = load_json(meta_path).get('num_shards', '?')
      done = sum(name.startswith('shard-') and name.endswith(SHARD_FORMATS) for name in os.listdir(split_dir))
      raise FormatError(f'{path}: no such file (preparation incomplete: {done} of {expected} shards)')
    raise FormatError(f'{path}: no such file (not a prepared split; run data/prepare.py)')
  index = load_json(path)
  try:
    return [(os.path.join(split_dir, s['file']), int(s['count'])) for s in index['shards']]
  except (KeyError, TypeError) as error:
    raise FormatError(f'{path}: bad index ({error})') from None


@dataclasses.dataclass(frozen=True)
class FileInstruction:
  """All `examples_in_shard` records of one ArrayRecord file, as grain's ArrayRecordDataSource takes it (so that
  it need not open every file to count them: index.json has)."""
  filename: str
  skip: int
  take: int
  examples_in_shard: int


class BankViews:
  """The reference views of one bank's .views.npy (views_dtype), for reading the rgb of a few: memory-mapped
  for a local file; through etils.epath (one ranged read per view) for gs:// and other paths with a scheme.

  len(views); views.rgb(ids) -> [len(ids), R, R, 3] uint8. A missing or damaged file is a FormatError."""

  def __init__(self, path):
    self.path = path
    if is_local(path):
      self._array, self._file = open_array(path), None
      self._count = len(self._array)
      return
    self._array = None
    try:
      self._file = open_binary(path, sequential=False)
      version = np.lib.format.read_magic(self._file)
      read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
      shape, fortran, dtype = read_header(self._file)
    except FileNotFoundError:
      raise FormatError(f'{path}: no such file') from None
    except (OSError, ValueError) as error:
      raise FormatError(f'{path}: unreadable array ({error})') from None
    if fortran or len(shape) != 1 or dtype.names is None or 'rgb' not in dtype.names or dtype.names[0] != 'rgb':
      raise FormatError(f'{path}: not the views of a bank ({dtype}, shape {shape})')
    self._count, self._dtype, self._offset = shape[0], dtype, self._file.tell()

  def __len__(self):
    return self._count

  def rgb(self, ids):
    if self._array is not None:
      return np.asarray(self._array['rgb'][ids])
    rgb = self._dtype['rgb']
    out = np.empty((len(ids),) + rgb.shape, rgb.base)
    for i, view in enumerate(ids):  # rgb is the record's first field: read only its bytes
      self._file.seek(self._offset + int(view) * self._dtype.itemsize)
      data = self._file.read(rgb.itemsize)
      if len(data) != rgb.itemsize:
        raise FormatError(f'{self.path}: truncated (view {int(view)} cut short)')
      out[i] = np.frombuffer(data, rgb.base).reshape(rgb.shape)
    return out

  def __getstate__(self):
    raise TypeError('BankViews holds an open file: open it in each process')

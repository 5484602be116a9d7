"""The training input (docs/DESIGN.md, Loader contract): a grain pipeline over the prepared shards.

  ShardSource           grain RandomAccessDataSource: sample k of the split, through grain's ArrayRecordDataSource
                        (local or gs:// shards), or from a memory-mapped .npy shard
  IndexSampler          the split's samples in an order shuffled per epoch from config.seed (grain's sampler)
  Decode                position g of the stream -> one sample (its record and S reference images), skipping
                        bad samples for the next positions of the stream
  Augment               GigaPose's query augmentations (training split), a grain RandomMap seeded per position
  [p::P]                this process's positions (grain's ShardByJaxProcess: process p of P reads the positions
                        g = i * P + p), then
  Collate               local_batch consecutive positions of this process -> one batch

Step t's global batch is positions t * B .. (t + 1) * B - 1 of the stream (B = config.batch_size); process p
of P holds positions t * B + i * P + p, i < B / P, of it. Every transform before the batch is a function of the
position g alone, and grain's worker processes (config.data.num_workers; 0 = in this process) each produce
whole batches, so a batch is a pure function of (config.seed, step) whatever the worker count, and the
processes' slices together are the same global batch for any process count.

A sample that cannot be decoded (a missing or damaged bank, views outside it, non-finite values) is replaced by
the next position's sample and reported with the batch; the loader warns once per distinct sample, naming its
shard file and scene key, and raises after config.data.max_bad_samples of them. The split is checked once when
the loader is made (check_split): a missing, truncated, foreign or differently prepared shard is an error
naming it, before training starts. config.data.dataset_dir may be gs://...: every file is read from there.
"""
import concurrent.futures
import hashlib
import json
import os
import threading
import time
import warnings

import grain
import grain.python as grain_python
import numpy as np

from mixri_jax.config import check_value, upgrade_flat
from mixri_jax.datasets.formats import shards
from mixri_jax.datasets.input import augment
from mixri_jax.files import FormatError, load_json

BATCH_KEYS = ('query', 'refs', 'ref_uv', 'ref_occ', 'query_uv', 'query_occ', 'points', 'K_crop', 'T_m2c')
# What the model and the loss read (train/step.py, losses.py): the rest of a batch stays on the host.
DEVICE_KEYS = ('query', 'refs', 'ref_uv', 'ref_occ', 'query_uv', 'query_occ')
_ENDLESS = 2 ** 62  # positions of the stream: it repeats the split epoch after epoch


class BadSample(Exception):
  """A sample that cannot be used; the message names the shard file and the scene key."""


def check_split(split_dir, config):
  """The split's shards [(path, count)] and their record dtype, checked once before training: the sizes the
  split was prepared for (meta.json) against the config's, then each shard opened and checked against
  index.json (its record count, one format for all) and the record size those sizes make.

  A meta.json of other sizes names the field; a missing, truncated or foreign shard, or one of another count
  than index.json or another record size, is a FormatError naming the file."""
  meta_path = os.path.join(split_dir, 'meta.json')
  meta = load_json(meta_path)
  meta = upgrade_flat(meta) if isinstance(meta, dict) else {}
  for key, wanted in (('image_size', config.image_size), ('data.num_refs', config.data.num_refs),
                      ('data.num_points', config.data.num_points)):
    if meta.get(key) != wanted:
      raise FormatError(f'{meta_path}: prepared with {key}={meta.get(key)}, but the config has {wanted}; '
                        f'prepare the data for this config (data/prepare.py)')
  index = shards.read_index(split_dir)
  dtype = shards.sample_dtype(config.image_size, config.data.num_refs, config.data.num_points)
  formats = {shards.shard_format(path) for path, _ in index}
  if len(formats) > 1:
    raise FormatError(f'{os.path.join(split_dir, "index.json")}: shards of several formats {sorted(formats)}')
  with concurrent.futures.ThreadPoolExecutor(16) as pool:  # gs:// opens are round trips: overlap them
    for checked in pool.map(lambda entry: shards.check_shard(*entry, dtype.itemsize), index):
      del checked
  return index, dtype


class ShardSource(grain.sources.RandomAccessDataSource):
  """Sample k of a prepared split as (shard path, index in the shard, record): through grain's
  ArrayRecordDataSource for ArrayRecord shards (local or gs://), memory-mapped for .npy shards.

  Picklable for grain's worker processes: each process opens the files itself, on first use."""

  def __init__(self, index, dtype):
    self._paths = [path for path, _ in index]
    self._starts = np.concatenate([[0], np.cumsum([count for _, count in index])]).astype(np.int64)
    self._dtype = dtype
    self._records = None
    if index and shards.shard_format(index[0][0]) == shards.RECORDS:
      self._records = grain.sources.ArrayRecordDataSource(
          [shards.FileInstruction(path, 0, count, count) for path, count in index])
    self._arrays = {}

  def __len__(self):
    return int(self._starts[-1])

  def __getitem__(self, key):
    shard = int(np.searchsorted(self._starts, key, side='right')) - 1
    path = self._paths[shard]
    offset = int(key - self._starts[shard])
    if self._records is None:
      if path not in self._arrays:
        self._arrays[path] = shards.open_array(path)
      return path, offset, np.array(self._arrays[path][offset])
    try:
      data = self._records[int(key)]
    except (RuntimeError, OSError, ValueError) as error:
      raise BadSample(f'{path}: sample {offset} unreadable ({str(error).splitlines()[0]})') from None
    if len(data) != self._dtype.itemsize:
      raise BadSample(f'{path}: sample {offset} has {len(data)} bytes, not {self._dtype.itemsize}')
    return path, offset, np.frombuffer(data, self._dtype)[0]  # read-only, over bytes nobody else holds

  def __repr__(self):
    return f'ShardSource({len(self._paths)} shards, {len(self)} samples, first {self._paths[0]})'

  def __getstate__(self):
    return {**self.__dict__, '_arrays': {}}


class Decode(grain.transforms.Map):
  """Position g of the stream -> {'sample': {BATCH_KEYS}, 'bad': (messages of the bad samples skipped)}.

  The sample is the sampler's record at position g, or, if that one is bad, at g + 1, g + 2, ... (at most
  max_bad + 1 tries, after which the batch carries them all and the loader stops)."""

  def __init__(self, source, sampler, dataset_dir, max_bad):
    self._source, self._sampler, self._dataset_dir, self._max_bad = source, sampler, dataset_dir, max_bad
    self._views = {}

  def __getstate__(self):
    return {**self.__dict__, '_views': {}}

  def _sample(self, key):
    path, offset, record = self._source[key]
    where = f"{path}: sample {offset} (key {np.asarray(record['key']).item().decode(errors='replace')})"
    try:
      bank_path = shards.bank_views_path(self._dataset_dir, int(record['obj_id']))
      if bank_path not in self._views:
        self._views[bank_path] = shards.BankViews(bank_path)
      views = self._views[bank_path]
      ids = record['ref_ids'].astype(np.int64)
      if ids.min() < 0 or ids.max() >= len(views):
        raise BadSample(f'{where} names views outside {bank_path}')
      refs = views.rgb(ids)
    except (FormatError, OSError, ValueError, IndexError) as error:
      raise BadSample(f'{where}: {str(error).splitlines()[0]}') from None
    for name in ('K_crop', 'T_m2c', 'points', 'ref_uv', 'query_uv'):
      if not np.isfinite(record[name]).all():
        raise BadSample(f'{where} has non-finite {name}')
    return {'query': record['query'], 'refs': refs, 'ref_uv': record['ref_uv'],
            'ref_occ': record['ref_occ'].astype(np.float32), 'query_uv': record['query_uv'],
            'query_occ': record['query_occ'].astype(np.float32), 'points': record['points'],
            'K_crop': record['K_crop'], 'T_m2c': record['T_m2c']}

  def map(self, position):
    bad = []
    for k in range(self._max_bad + 1):
      try:
        return {'sample': self._sample(self._sampler[position + k].record_key), 'bad': tuple(bad)}
      except BadSample as error:
        bad.append(str(error))
    return {'sample': None, 'bad': tuple(bad)}


class Augment(grain.transforms.RandomMap):
  """The query augmentations of one decoded sample (augment.py), from the generator grain seeds for its
  position: GigaPose's chain (when `p` > 0) with `ranges`, or SAM-6D's (`ranges` 'sam6d'), then the camera's
  (when `sensor`)."""

  def __init__(self, p, keep_background, ranges='gigapose', sensor=False):
    self._p, self._keep_background, self._ranges, self._sensor = p, keep_background, ranges, sensor

  def random_map(self, element, rng):
    if element['sample'] is None:
      return element
    sample = dict(element['sample'])
    if self._p > 0 and self._ranges == 'sam6d':
      sample['query'] = augment.augment_sam6d(sample['query'], rng, self._p, self._keep_background)
    elif self._p > 0:
      sample['query'] = augment.augment_query(sample['query'], rng, self._p, self._keep_background, self._ranges)
    if self._sensor:
      sample['query'] = augment.sensor(sample['query'], rng, self._keep_background)
    return {**element, 'sample': sample}


class Collate:
  """Decoded samples -> {key: stacked array} plus 'bad' (every bad sample met, in order); a batch with a
  position that found no good sample holds no arrays, only 'bad' and 'failed'.

  shared_memory: stack straight into shared memory (in grain's worker processes), which the training process
  maps instead of receiving a copy."""

  def __init__(self, shared_memory=False):
    self._shared_memory = shared_memory

  def _stack(self, arrays):
    if not self._shared_memory:
      return np.stack(arrays)
    out = grain_python.SharedMemoryArray((len(arrays),) + arrays[0].shape, arrays[0].dtype)
    return np.stack(arrays, out=out)

  def __call__(self, elements):
    bad = tuple(message for element in elements for message in element['bad'])
    if any(element['sample'] is None for element in elements):
      return {'bad': bad, 'failed': True}
    return {**{key: self._stack([element['sample'][key] for element in elements]) for key in BATCH_KEYS},
            'bad': bad}


def _digest(text):
  return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


class IteratorState:
  """A loader iterator's position as grain's checkpoint handler saves and restores it (get_state / set_state
  of bytes): JSON of {'step', 'start', 'num_workers', 'grain'} with a blake2b checksum of that JSON, verified
  when read."""

  def __init__(self, state=None):
    self.state = state

  def get_state(self):
    body = json.dumps(self.state, sort_keys=True)
    return json.dumps({'iterator': body, 'checksum': _digest(body)}).encode()

  def set_state(self, data):
    try:
      wrapper = json.loads(data)
      body = wrapper['iterator']
      if _digest(body) != wrapper['checksum']:
        raise ValueError('differs from its checksum')
      self.state = json.loads(body)
    except (ValueError, KeyError, TypeError) as error:
      raise ValueError(f'data iterator state unreadable: {error}') from None

  def start_prefetch(self):  # grain's handler calls it after set_state; the loop starts the iterator itself
    pass


class _ExitWithParent:
  """Run in each grain worker: a daemon thread that ends the worker once the training process has gone (a
  SIGKILLed run would otherwise leave its workers blocked on a full queue)."""

  def __init__(self):
    self._parent = os.getpid()

  def __call__(self, *unused_worker_index_and_count):
    def watch():
      while os.getppid() == self._parent:
        time.sleep(1.0)
      os._exit(1)  # pylint: disable=protected-access
    threading.Thread(target=watch, name='exit-with-parent', daemon=True).start()


class LoaderIterator:
  """batch(step), batch(step + 1), ... from grain's iterator; state_at(step) is the IteratorState from which
  iteration yields the batch of `step` next (kept for the last few batches yielded)."""

  def __init__(self, loader, dataset, start, num_workers, grain_state=None):
    self._loader, self._start, self._num_workers = loader, start, num_workers
    iterable = dataset[start:].to_iter_dataset(grain.ReadOptions(num_threads=1,
                                                                   prefetch_buffer_size=loader.prefetch))
    if num_workers:
      iterable = iterable.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers,
                                                                   per_worker_buffer_size=loader.prefetch),
                                      worker_init_fn=_ExitWithParent())
    self._iterator = iter(iterable)
    self.step = start
    if grain_state is not None:
      self._iterator.set_state(grain_state)
      self.step = None  # set by the caller, which knows the step the state was saved at
    self._states = {}

  def __iter__(self):
    return self

  def __next__(self):
    self._states[self.step] = {'step': self.step, 'start': self._start, 'num_workers': self._num_workers,
                               'grain': self._iterator.get_state()}
    self._states.pop(self.step - 8, None)
    batch = self._loader._account(next(self._iterator))
    self.step += 1
    return batch

  def state_at(self, step):
    """The IteratorState that resumes at the batch of `step` (one of the last few asked for)."""
    if step == self.step:
      return IteratorState({'step': step, 'start': self._start, 'num_workers': self._num_workers,
                            'grain': self._iterator.get_state()})
    return IteratorState(self._states[step])

  def close(self):
    close = getattr(self._iterator, 'close', None)
    if close is not None:
      close()


class Loader:
  """Batches of one split of a prepared dataset (`dataset_dir`, by default config.data.dataset_dir).

  batch(step) -> {key: numpy array with leading axis batch_size // process_count} (keys BATCH_KEYS; see
  docs/DESIGN.md for shapes), computed in this process; iterate(start_step, state) yields batch(start_step),
  batch(start_step + 1), ... through grain with config.data.num_workers worker processes, prefetched
  config.data.prefetch batches ahead, from an IteratorState saved with a checkpoint when given.
  bad_samples: the distinct samples skipped so far (their messages).
  """

  def __init__(self, config, split='train', process_index=0, process_count=1, dataset_dir=None):
    if config.batch_size % process_count:
      raise ValueError(f'batch_size {config.batch_size} is not divisible by {process_count} processes')
    check_value('data.num_workers', config.data.num_workers)  # a Loader may be made without check_values
    self.num_workers = config.data.num_workers
    dataset_dir = dataset_dir or config.data.dataset_dir
    if not dataset_dir:
      raise ValueError("config.data.dataset_dir is '' (the embedded data): the loader reads prepared data only; "
                       'embedded.training_data(config) prepares it and names its folder')
    self.config, self.split, self.dataset_dir = config, split, dataset_dir
    self.process_index, self.process_count = process_index, process_count
    self.local_batch = config.batch_size // process_count
    self.prefetch = max(1, config.data.prefetch)
    split_dir = os.path.join(dataset_dir, split)
    index, dtype = check_split(split_dir, config)
    self.num_samples = sum(count for _, count in index)
    if self.num_samples == 0:
      raise FormatError(f'{os.path.join(split_dir, "index.json")}: the split has no samples')
    self.bad_samples = set()
    sampler = grain.samplers.IndexSampler(num_records=self.num_samples, shard_options=grain.sharding.NoSharding(),
                                          shuffle=True, seed=int(config.seed))
    stream = grain.MapDataset.range(_ENDLESS).map(
        Decode(ShardSource(index, dtype), sampler, dataset_dir, int(config.data.max_bad_samples)))
    if split == 'train' and (config.data.augment or config.data.sensor_augment):
      augmentation = Augment(config.data.augment_p if config.data.augment else 0.0, config.data.mask_background,
                             config.data.augment_ranges, config.data.sensor_augment)
      stream = stream.random_map(augmentation, seed=int(config.seed))
    shard = self._shard_options()
    local = stream[shard.shard_index::shard.shard_count]
    self._batches = local.batch(self.local_batch, batch_fn=Collate())
    self._worker_batches = local.batch(self.local_batch, batch_fn=Collate(shared_memory=True))

  def _shard_options(self):
    """grain's ShardByJaxProcess when this loader is this JAX process's; the same split for a stated one."""
    import jax  # pylint: disable=import-outside-toplevel
    if (self.process_index, self.process_count) == (jax.process_index(), jax.process_count()):
      return grain.sharding.ShardByJaxProcess(drop_remainder=True)
    return grain.sharding.ShardOptions(self.process_index, self.process_count, drop_remainder=True)

  def _account(self, batch):
    """Warns about the bad samples a batch met, counts the distinct ones, and returns its arrays."""
    for message in batch['bad']:
      if message not in self.bad_samples:
        self.bad_samples.add(message)
        warnings.warn(f'skipping bad sample ({len(self.bad_samples)} so far): {message}', stacklevel=3)
      if len(self.bad_samples) > self.config.data.max_bad_samples:
        raise RuntimeError(f'more than config.data.max_bad_samples={self.config.data.max_bad_samples} bad '
                           f'samples in {self.dataset_dir}/{self.split}; the last: {message}')
    if batch.get('failed'):
      raise RuntimeError(f'{self.dataset_dir}/{self.split}: more than {self.config.data.max_bad_samples} bad '
                         'samples in a row')
    return {key: np.asarray(batch[key]) for key in BATCH_KEYS}

  def batch(self, step):
    """This process's slice of the global batch of `step`: {key: [batch_size // process_count, ...]}."""
    return self._account(self._batches[step])

  def iterate(self, start_step=0, state=None):
    """A LoaderIterator yielding batch(start_step), batch(start_step + 1), ...; with `state` (an
    IteratorState saved at start_step) grain's own iterator state is restored where the worker count is the
    saved one, and iteration starts afresh at start_step otherwise (the same batches either way)."""
    if state is not None and state.state is not None:
      saved = state.state
      if saved['step'] != start_step:
        raise ValueError(f'the data iterator state is at step {saved["step"]}, the train state at {start_step}')
      if saved['num_workers'] == self.num_workers:
        iterator = LoaderIterator(self, self._iterated(), saved['start'], self.num_workers, saved['grain'])
        iterator.step = start_step
        return iterator
    return LoaderIterator(self, self._iterated(), start_step, self.num_workers)

  def _iterated(self):
    """The batches iterate() reads: stacked into shared memory where worker processes make them."""
    return self._worker_batches if self.num_workers else self._batches

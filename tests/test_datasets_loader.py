"""The loader (grain): contract shapes, determinism in (seed, step) whatever the worker count, per-host slices,
iterator state, bad samples and bad shards; the embedded synthetic dataset; the query augmentations."""
import json
import os
import shutil
import warnings

import numpy as np
import pytest

from mixri_jax.config import load_config
from mixri_jax.datasets.formats import shards
from mixri_jax.datasets.preparation import embedded, prepare
from mixri_jax.datasets.input import augment, loader
from mixri_jax.files import FormatError, load_json

import gcs_emulator


@pytest.fixture(scope='module')
def config(tmp_path_factory):
  """The tiny config on its embedded synthetic dataset, generated once for this module."""
  root = str(tmp_path_factory.mktemp('synthetic'))
  c = load_config('configs/tiny.py', {'data.synthetic_dir': root})
  c.unlock()
  c.data.dataset_dir = embedded.ensure_synthetic(c, progress=False)
  c.lock()
  return c


def _copy(config, tmp_path, **overrides):
  """A private copy of the prepared dataset (tests that damage it), and a config pointing at it."""
  target = str(tmp_path / 'prepared')
  shutil.copytree(config.data.dataset_dir, target)
  c = load_config('configs/tiny.py', {'data.dataset_dir': target, 'data.synthetic_dir': config.data.synthetic_dir,
                                      **overrides})
  return c


def _equal(a, b):
  return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_batches_follow_the_contract(config):
  batch = loader.Loader(config).batch(0)
  B, S, N, R = config.batch_size, config.data.num_refs, config.data.num_points, config.image_size
  expected = {'query': ((B, R, R, 3), np.uint8), 'refs': ((B, S, R, R, 3), np.uint8),
              'ref_uv': ((B, S, N, 2), np.float32), 'ref_occ': ((B, S, N), np.float32),
              'query_uv': ((B, N, 2), np.float32), 'query_occ': ((B, N), np.float32),
              'points': ((B, N, 3), np.float32), 'K_crop': ((B, 3, 3), np.float32), 'T_m2c': ((B, 4, 4), np.float32)}
  assert {k: (v.shape, v.dtype) for k, v in batch.items()} == expected
  assert set(np.unique(batch['query_occ'])) <= {0.0, 1.0}
  np.testing.assert_array_equal(batch['query_uv'][batch['query_occ'] == 0].min() >= -0.5, True)
  assert batch['refs'].any(axis=(2, 3, 4)).all()  # every reference shows the object


def test_the_embedded_dataset_lives_under_the_repositorys_data_folder():
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  assert embedded.REPOSITORY == root and os.path.exists(os.path.join(embedded.REPOSITORY, 'pyproject.toml'))
  default = load_config('configs/tiny.py', {'data.synthetic_dir': ''})
  assert embedded.synthetic_root(default) == os.path.join(root, 'data', 'synthetic')


def test_the_embedded_dataset_is_reused(config, monkeypatch):
  def fail(*args, **kwargs):
    raise AssertionError('regenerated an existing dataset')
  monkeypatch.setattr(embedded.synthetic, 'write_training_set', fail)
  monkeypatch.setattr(embedded.prepare, 'prepare_split', fail)
  assert embedded.ensure_synthetic(config, progress=False) == config.data.dataset_dir
  assert loader.Loader(config, 'val').num_samples > 0


def test_same_seed_and_step_give_the_same_batch(config):
  a, b = loader.Loader(config), loader.Loader(config)
  assert _equal(a.batch(3), b.batch(3))
  assert not _equal(a.batch(3), a.batch(4))
  iterator = a.iterate(2)
  assert _equal(next(iterator), b.batch(2)) and _equal(next(iterator), b.batch(3))
  iterator.close()
  c = config.copy_and_resolve_references()
  c.seed = 1
  assert not _equal(loader.Loader(c).batch(3), a.batch(3))


def test_two_processes_read_halves_of_the_global_batch(config):
  whole = loader.Loader(config).batch(5)
  halves = [loader.Loader(config, process_index=i, process_count=2).batch(5) for i in range(2)]
  assert all(h['query'].shape[0] == config.batch_size // 2 for h in halves)
  # Position i of process p's slice is position 2 i + p of the global batch (grain's ShardByJaxProcess).
  assert _equal(whole, {k: np.stack([h[k] for h in halves], axis=1).reshape(whole[k].shape) for k in whole})


@pytest.mark.slow  # starts grain worker processes
def test_zero_one_and_two_workers_give_the_same_batches_and_resume_from_their_state(config):
  c = config.copy_and_resolve_references()
  c.data.augment = True  # the random transform too
  expected = [loader.Loader(c).batch(step) for step in range(2, 6)]
  assert not _equal(expected[0], expected[1])
  for workers in (0, 1, 2):
    c.data.num_workers = workers
    data = loader.Loader(c)
    batches = data.iterate(2)
    got = [next(batches) for _ in range(2)]
    state = batches.state_at(4)
    batches.close()
    saved = loader.IteratorState()
    saved.set_state(state.get_state())  # through the bytes grain's checkpoint handler writes
    resumed = data.iterate(4, saved)
    got += [next(resumed) for _ in range(2)]
    resumed.close()
    assert all(_equal(a, b) for a, b in zip(got, expected)), workers


def test_epochs_cover_every_sample(config):
  data = loader.Loader(config, 'val')
  c = config.copy_and_resolve_references()
  c.batch_size = data.num_samples
  seen = loader.Loader(c, 'val').batch(0)['points']
  flat = [tuple(x.ravel()[:6]) for x in seen]
  assert len(set(flat)) == data.num_samples  # one epoch: each sample once


@pytest.mark.parametrize('damage', ['truncate', 'remove'])
def test_a_truncated_or_missing_shard_is_a_one_line_error_naming_it_before_any_batch(config, tmp_path, damage):
  c = _copy(config, tmp_path)
  path = shards.read_index(os.path.join(c.data.dataset_dir, 'train'))[1][0]
  if damage == 'truncate':
    with open(path, 'r+b') as f:
      f.truncate(os.path.getsize(path) - 100)
  else:
    os.remove(path)
  with pytest.raises(FormatError) as error:
    loader.Loader(c)
  assert str(error.value).startswith(path) and '\n' not in str(error.value)


def _dtype(c):
  return shards.sample_dtype(c.image_size, c.data.num_refs, c.data.num_points)


def test_array_record_shards_hold_the_samples_of_npy_shards_and_give_the_same_batches(config, tmp_path):
  """The earlier format prepared again from the same source, beside the same banks: the same sample bytes, and
  bit for bit the same batches for every (seed, step)."""
  c = _copy(config, tmp_path, **{'data.augment': True})
  for split in ('train', 'val'):
    split_dir = os.path.join(c.data.dataset_dir, split)
    for name in os.listdir(split_dir):
      if name.endswith(shards.RECORDS) or name == 'index.json':
        os.remove(os.path.join(split_dir, name))
    meta = load_json(os.path.join(split_dir, 'meta.json'))
    assert prepare.prepare_split(meta['source'], c.data.dataset_dir, c, split, progress=False,
                                 shard_format=shards.NPY)
  records, arrays = (shards.read_index(os.path.join(d, 'train')) for d in (config.data.dataset_dir,
                                                                           c.data.dataset_dir))
  assert [os.path.splitext(p)[1] for p, _ in records + arrays] == ['.array_record'] * len(records) + ['.npy'] * len(
      arrays)
  for (a, _), (b, _) in zip(records, arrays):
    assert shards.load_shard(a, _dtype(c)).tobytes() == shards.load_shard(b, _dtype(c)).tobytes()
  reference = config.copy_and_resolve_references()
  reference.data.augment = True
  for split in ('train', 'val'):
    ours, theirs = loader.Loader(reference, split), loader.Loader(c, split)
    for step in range(4):
      assert _equal(ours.batch(step), theirs.batch(step)), (split, step)


def test_the_loader_reads_a_split_from_gs_as_from_its_local_folder(config, tmp_path, monkeypatch):
  """Through a GCS emulator on 127.0.0.1: grain's ArrayRecordDataSource (array_record's own GCS client) for the
  shards, etils.epath (gcsfs) for index.json, meta.json and the banks' views."""
  bucket = tmp_path / 'bucket'
  shutil.copytree(config.data.dataset_dir, bucket / 'prepared')
  c = config.copy_and_resolve_references()
  c.data.dataset_dir = 'gs://mixri-test/prepared'
  local = loader.Loader(config)
  with gcs_emulator.serve(bucket, 'mixri-test', monkeypatch) as requests:
    remote = loader.Loader(c)
    assert remote.num_samples == local.num_samples
    for step in (0, 1, 5):
      assert _equal(remote.batch(step), local.batch(step)), step
  served = ' '.join(path for _, path, _ in requests)
  assert 'array_record' in served and 'views.npy' in served and 'index.json' in served


@pytest.mark.parametrize('foreign', ['noise', 'npy', 'other records'])
def test_a_foreign_record_file_is_a_one_line_error_naming_it(config, tmp_path, foreign):
  c = _copy(config, tmp_path)
  path, count = shards.read_index(os.path.join(c.data.dataset_dir, 'train'))[0]
  if foreign == 'noise':
    with open(path, 'wb') as f:
      f.write(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
  elif foreign == 'npy':
    with open(path, 'wb') as f:
      np.save(f, np.zeros(count, _dtype(c)))
  else:
    shards.save_records(path, np.zeros(count, [('x', np.float32, (4,))]))
  with pytest.raises(FormatError) as error:
    loader.Loader(c)
  assert str(error.value).startswith(f'{path}: ') and '\n' not in str(error.value)


@pytest.mark.slow  # starts a grain worker process
def test_a_sample_that_fails_to_decode_is_skipped_counted_and_named_then_an_error(config, tmp_path):
  c = _copy(config, tmp_path, **{'data.num_workers': 1})
  path = shards.read_index(os.path.join(c.data.dataset_dir, 'train'))[0][0]
  records = shards.load_shard(path, shards.sample_dtype(c.image_size, c.data.num_refs, c.data.num_points)).copy()
  records['points'][0] = np.nan
  key = records['key'][0].decode()
  shards.save_shard(path, records)
  data = loader.Loader(c)
  batches = data.iterate(0)
  with pytest.warns(UserWarning, match=f'{path}: sample 0 \\(key {key}\\) has non-finite points'):
    got = [next(batches) for _ in range(6)]  # 24 positions: every sample of the split at least once
  batches.close()
  assert all(b['query'].shape[0] == c.batch_size and np.isfinite(b['points']).all() for b in got)
  assert len(data.bad_samples) == 1
  c.data.max_bad_samples = 0
  with warnings.catch_warnings(), pytest.raises(RuntimeError, match='max_bad_samples=0'):
    warnings.simplefilter('ignore')
    [loader.Loader(c).batch(step) for step in range(6)]


def test_missing_bank_is_a_bad_sample(config, tmp_path):
  c = _copy(config, tmp_path)
  bank = sorted(f for f in os.listdir(os.path.join(c.data.dataset_dir, 'banks')) if f.endswith('.views.npy'))[0]
  os.remove(os.path.join(c.data.dataset_dir, 'banks', bank))
  with pytest.warns(UserWarning, match=bank):
    for step in range(4):
      loader.Loader(c).batch(step)


def test_a_mismatched_config_is_refused(config, tmp_path):
  c = config.copy_and_resolve_references()
  c.data.num_points = config.data.num_points * 2
  with pytest.raises(ValueError, match='meta.json: prepared with data.num_points'):
    loader.Loader(c)
  # Shards whose records do not match the config, behind a meta.json that does: the shard file and the field.
  c = _copy(config, tmp_path, image_size=config.image_size * 2)
  meta_path = os.path.join(c.data.dataset_dir, 'train', 'meta.json')
  with open(meta_path) as f:
    meta = json.load(f)
  with open(meta_path, 'w') as f:
    json.dump({**meta, 'image_size': c.image_size}, f)
  first = shards.read_index(os.path.join(c.data.dataset_dir, 'train'))[0][0]
  with pytest.raises(FormatError, match=f'^{first}: records of [0-9]+ bytes, not the [0-9]+ of this config'):
    loader.Loader(c)


@pytest.mark.parametrize('workers', [-1, 1.5, 'auto'])
def test_an_unknown_worker_count_is_a_one_line_error_naming_the_field(config, workers):
  c = config.copy_and_resolve_references()
  with c.ignore_type():
    c.data.num_workers = workers
  with pytest.raises(ValueError, match=r'^config\.data\.num_workers: .* is not an integer >= 0'):
    loader.Loader(c)


def _check_pure_and_keeps_the_background(chain, image):
  """`chain` gives the same output for the same generator, uint8 of the input's shape, its zero rows kept."""
  for seed in range(20):
    a = chain(image, np.random.default_rng(seed), p=1.0)
    np.testing.assert_array_equal(a, chain(image, np.random.default_rng(seed), p=1.0))
    assert a.dtype == np.uint8 and a.shape == image.shape and (a[:8] == 0).all()
  assert chain(image, np.random.default_rng(1), p=0.0) is image


def test_augmentation_is_pure_and_keeps_the_masked_background():
  image = np.random.default_rng(0).integers(1, 256, (32, 32, 3), dtype=np.uint8)
  image[:8] = 0
  _check_pure_and_keeps_the_background(augment.augment_query, image)
  changed = [not np.array_equal(augment.augment_query(image, np.random.default_rng(s)), image) for s in range(200)]
  assert 0.6 < np.mean(changed) < 0.85  # the chain (p = 0.8) changes the image unless all its steps are skipped


def test_sam6d_chain_is_pure_keeps_the_background_and_draws_the_same_whatever_runs():
  image = np.random.default_rng(0).integers(1, 256, (40, 40, 3), dtype=np.uint8)
  image[:8] = 0
  _check_pure_and_keeps_the_background(augment.augment_sam6d, image)
  # A fixed number of draws per call: the generator is in the same state after a skipped or an applied chain.
  skipped, applied = np.random.default_rng(3), np.random.default_rng(3)
  augment.augment_sam6d(image, skipped, p=0.0)
  augment.augment_sam6d(image, applied, p=1.0)
  assert skipped.uniform() == applied.uniform()
  # Each step alone does what its name says, on a mid-grey image.
  grey = np.full((40, 40, 3), 100.0, np.float32)
  arrays = (np.full((2, 2), 0.5), np.zeros((40, 40, 3), np.float32))
  assert (augment._sam6d_step('invert', grey, [0.1, 0.5, 0.5, 0.9], arrays)[..., 0] == 155).all()
  assert augment._sam6d_step('multiply', grey, [1.0, 0, 0, 0], arrays).max() == pytest.approx(140.0)
  assert augment._sam6d_step('add', grey, [0.0, 1.0, 0.5, 0.1], arrays)[0, 0].tolist() == [75.0, 125.0, 100.0]
  dropped = augment._sam6d_step('dropout', grey, [0, 0, 0, 0], (np.array([[0.1, 0.9], [0.9, 0.9]]), arrays[1]))
  assert (dropped[:20, :20] == 0).all() and (dropped[20:, 20:] == 100).all()


def test_an_iterator_state_whose_bytes_changed_is_refused():
  saved = loader.IteratorState({'step': 3, 'start': 0, 'num_workers': 0, 'grain': {'next_index': 3}}).get_state()
  restored = loader.IteratorState()
  restored.set_state(saved)
  assert restored.state['step'] == 3
  with pytest.raises(ValueError, match='differs from its checksum'):
    loader.IteratorState().set_state(saved.replace(b'3', b'4'))

"""config.test.cache_reference_features: MixRI's forward split into encode_references (once per object) and
match (per detection) gives the whole forward's outputs, and an evaluation with the cache encodes each object's
references once instead of once per detection, to the same poses."""
import os

import jax
import numpy as np
import pytest

from eval_bop_dataset import small_bop_dataset
from random_batch import random_batch
from mixri_jax.bop import csv_io
from mixri_jax.config import load_config
from mixri_jax.evaluate.network import Network, init_params
from mixri_jax.evaluate.run import BopEvaluator
from mixri_jax.model import MixRI

pytestmark = pytest.mark.usefixtures('fast_compiles')


def test_encode_references_then_match_equals_the_whole_forward():
  config = load_config('configs/tiny.py')
  model = MixRI(config.model)
  params = init_params(config)
  batch = random_batch(config, batch_size=2, seed=3)
  # Jitted, each a whole program (op by op, the first pass compiles every op of the network on its own).
  apply = jax.jit(model.apply, static_argnames='method')
  whole = apply({'params': params}, batch['query'], batch['refs'], batch['ref_uv'], batch['ref_occ'])
  features = apply({'params': params}, batch['refs'], method=MixRI.encode_references)
  assert features.shape == (*batch['refs'].shape[:2], config.image_size // 8, config.image_size // 8,
                            config.model.dim)
  split = apply({'params': params}, batch['query'], features, batch['ref_uv'], batch['ref_occ'],
                method=MixRI.match)
  assert split.keys() == whole.keys()
  for key in whole:
    np.testing.assert_allclose(split[key], whole[key], rtol=1e-4, atol=1e-4, err_msg=key)
  # The references matter: other features give other outputs (the split does not ignore them).
  other = apply({'params': params}, batch['query'], features[:, ::-1], batch['ref_uv'], batch['ref_occ'],
                method=MixRI.match)
  assert np.abs(other['heatmap'] - whole['heatmap']).max() > 1e-3


class _CountingEncode:
  """Network.encode that counts the images it encodes."""

  def __init__(self, encode):
    self.encode, self.images, self.prepare = encode, 0, encode.prepare

  def __call__(self, images):
    self.images += len(images)
    return self.encode(images)


def test_an_evaluation_with_the_cache_encodes_each_objects_references_once_to_the_same_poses(tmp_path_factory,
                                                                                             tmp_path):
  dataset = small_bop_dataset(tmp_path_factory)
  detections = os.path.join(dataset, 'detections_cnos.json')
  outputs, encoded = [], []
  for cache in (False, True):
    config = load_config('configs/tiny.py', {'test.batch_sizes': (4,), 'test.cache_reference_features': cache})
    network = Network(config, init_params(config))
    network.encode = _CountingEncode(network.encode)
    evaluator = BopEvaluator(config, dataset, detections, progress=False)
    outputs.append(str(tmp_path / str(cache) / 'mixri_synth-test.csv'))
    estimates, scores = evaluator.run(output=outputs[-1], network=network)
    encoded.append(network.encode.images)
    assert len(estimates) == scores['num_detections'] - scores['num_left_out']
  assert encoded[0] == 0  # without the cache the references go through predict, every detection again
  assert encoded[1] == len(evaluator.objects) * config.test.num_refs  # with it: once per object
  first, second = (csv_io.read_results(p) for p in outputs)
  np.testing.assert_array_equal(first.obj_id, second.obj_id)
  np.testing.assert_allclose(first.T_m2c[:, :3, 3], second.T_m2c[:, :3, 3], rtol=1e-3, atol=1e-4)


def test_reference_features_on_disk_are_read_back_for_the_same_weights_only(tmp_path, caplog):
  import types  # pylint: disable=import-outside-toplevel
  from mixri_jax.evaluate import methods  # pylint: disable=import-outside-toplevel
  from mixri_jax.datasets.references import References  # pylint: disable=import-outside-toplevel
  calls = []

  def encode(images):
    calls.append(len(images))
    return np.full((len(images), 2, 2, 4), float(len(calls)), np.float32)
  refs = References(views=np.array([3, 7]), rgb=np.zeros((2, 16, 16, 3), np.uint8), uv=np.zeros((2, 5, 2)),
                    occ=np.zeros((2, 5)), points=np.zeros((5, 3)))

  def fresh_object():
    return types.SimpleNamespace(obj_id=4, features={}, fps=refs, retrieved={})
  network = types.SimpleNamespace(encode=encode, digest='a1')
  first = methods.reference_features(network, fresh_object(), refs, str(tmp_path))
  assert calls == [2] and len(os.listdir(tmp_path)) == 1
  again = methods.reference_features(network, fresh_object(), refs, str(tmp_path))  # a new process, in effect
  assert calls == [2]
  np.testing.assert_array_equal(again, first)
  other = types.SimpleNamespace(encode=encode, digest='b2')  # other weights: encoded, never read
  methods.reference_features(other, fresh_object(), refs, str(tmp_path))
  assert calls == [2, 2] and len(os.listdir(tmp_path)) == 2
  (path,) = [p for p in os.listdir(tmp_path) if '_a1_' in p]
  (tmp_path / path).write_bytes(b'not an array')
  with caplog.at_level('WARNING'):
    repaired = methods.reference_features(network, fresh_object(), refs, str(tmp_path))
  assert calls == [2, 2, 2] and 'unreadable reference features' in caplog.text
  assert np.load(tmp_path / path).shape == repaired.shape
  # The same views and weights on another mesh (other reference images): encoded again, the old file removed.
  changed = References(views=refs.views, rgb=np.ones_like(refs.rgb), uv=refs.uv, occ=refs.occ, points=refs.points)
  caplog.clear()
  with caplog.at_level('WARNING'):
    methods.reference_features(network, types.SimpleNamespace(obj_id=4, features={}, fps=changed, retrieved={}),
                               changed, str(tmp_path))
  assert calls == [2, 2, 2, 2] and 'its mesh or bank changed' in caplog.text
  assert not (tmp_path / path).exists() and len([p for p in os.listdir(tmp_path) if '_a1_' in p]) == 1

"""test.fps_per_query: the paper's FPS references drawn for each inference, against the fixed set per object:
per-query sets differ between detections of one object, are reproducible, and are not kept."""
import os

import numpy as np
import pytest

from eval_bop_dataset import small_bop_dataset
from mixri_jax.config import check_values, load_config
from mixri_jax.evaluate import methods
from mixri_jax.evaluate.detections import Detection
from mixri_jax.evaluate.onboarding import onboard


def test_fps_per_query_draws_a_set_per_detection_and_the_fixed_mode_one_per_object(tmp_path_factory):
  dataset = small_bop_dataset(tmp_path_factory)
  obj_id = min(int(name[4:10]) for name in os.listdir(os.path.join(dataset, 'models')) if name.endswith('.ply'))
  detections = [Detection(0, 0, obj_id, (0, 0, 10, 10), 1.0)] * 4
  fixed = load_config('configs/tiny.py')
  per_query = load_config('configs/tiny.py', {'test.fps_per_query': True})
  objects = {obj_id: onboard(obj_id, dataset, fixed)}
  chosen = methods.select_references(None, objects, detections, [None] * 4, fixed, [0, 1, 2, 3])
  assert all(r is objects[obj_id].fps for r in chosen)
  drawn = methods.select_references(None, objects, detections, [None] * 4, per_query, [0, 1, 2, 3])
  assert all(len(r.views) == per_query.test.num_refs and len(set(r.views.tolist())) == len(r.views) for r in drawn)
  assert len({tuple(r.views.tolist()) for r in drawn}) > 1  # another start per detection
  again = methods.select_references(None, objects, detections, [None] * 4, per_query, [0, 1, 2, 3])
  for a, b in zip(drawn, again):  # reproducible: the draw is seeded by the detection
    np.testing.assert_array_equal(a.views, b.views)
    np.testing.assert_array_equal(a.uv, b.uv)
  assert not objects[obj_id].features  # nothing kept per query


def test_fps_per_query_needs_fps_references():
  with pytest.raises(ValueError, match='test.fps_per_query'):
    check_values(load_config('configs/mixri_plus.py:tiny', {'test.fps_per_query': True}))


def test_retrieval_among_the_references_needs_fps_references():
  plus = {'test.method': 'retrieval'}
  with pytest.raises(ValueError, match="test.retrieval_among='bank'"):
    check_values(load_config('configs/mixri_plus.py:tiny', plus))
  check_values(load_config('configs/mixri_plus.py:tiny', {**plus, 'test.retrieval_among': 'bank'}))

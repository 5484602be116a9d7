"""Setting up a BOP evaluation, before any weights: the detections read and every input checked, each object
onboarded, the usable detections indexed by image. (The config is checked by config.check_values.)"""
import collections
import time

import ml_collections
from absl import logging
from tqdm import tqdm

from mixri_jax.bop import csv_io
from mixri_jax.evaluate import detections as detections_lib
from mixri_jax.evaluate.failures import Failures
from mixri_jax.evaluate.onboarding import onboard


def output_split(output: str, split: str) -> None:
  """Raises ValueError where the results file's name (METHOD_DATASET-SPLIT.csv) names another split."""
  _, _, name_split = csv_io.parse_results_filename(output)
  if name_split != split:
    raise ValueError(f'{output}: the file name says split {name_split!r} but --split is {split!r}')


def needs_network(config: ml_collections.ConfigDict) -> bool:
  """Whether config.test's method or references use the network's weights."""
  c = config.test
  return c.method in ('network', 'retrieval') or c.reference_selection == 'retrieval'


def checked_inputs(dataset_dir: str, split: str, detections: str, shared: dict):
  """(all detections, the usable ones, their cameras, the input failures, the detection count with malformed
  entries) of a dataset split and detection source ('gt' or a CNOS-format JSON), every input checked
  (detections.check_inputs); kept in `shared` for the evaluators of the same inputs."""
  key = ('inputs', dataset_dir, split, detections)
  if key not in shared:
    failures = Failures()
    loaded = detections_lib.load_detections(dataset_dir, split, detections, failures)
    count = len(loaded) + failures.num_detections  # malformed entries count as detections
    usable, cameras = detections_lib.check_inputs(dataset_dir, split, loaded, detections, failures)
    shared[key] = (loaded, usable, cameras, failures.items, count)
  return shared[key]


def onboard_objects(usable, dataset_dir: str, config, failures: Failures, progress: bool = True):
  """({obj_id: onboarded object}, seconds) of the objects of the `usable` detections; an object that cannot be
  onboarded is recorded in `failures` with the count of its detections."""
  objects = {}
  start = time.perf_counter()
  for obj_id in tqdm(sorted({d.obj_id for d in usable}), desc='onboarding', disable=not progress):
    try:
      objects[obj_id] = onboard(obj_id, dataset_dir, config)
    except (OSError, ValueError) as e:
      file, _, reason = str(e).partition(': ')
      failures.add('object', file, reason or f'object {obj_id} cannot be onboarded',
                   sum(d.obj_id == obj_id for d in usable))
  return objects, time.perf_counter() - start


def by_image(all_detections, usable, objects) -> dict:
  """{(scene, image): [(index in all_detections, detection)]} of the usable detections of onboarded objects."""
  indexed = collections.defaultdict(list)
  usable_ids = {id(d) for d in usable}
  for index, d in enumerate(all_detections):
    if id(d) in usable_ids and d.obj_id in objects:
      indexed[d.scene_id, d.im_id].append((index, d))
  logging.info('%d detections in %d images', sum(map(len, indexed.values())), len(indexed))
  return indexed

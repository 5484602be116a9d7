"""`BopEvaluator(config, dataset_dir, detections).run(params, output)` and `evaluate(config, workdir,
dataset_dir, detections, output)`: BOP inference and scoring (paper 4.2; docs/PROTOCOL.md).

Per object (onboarding, not timed): model, bank, references (setup.py). Then the images in groups (scenes.py,
grouping.py): the detections of consecutive images fill the padded jitted batches together
(config.test.batch_across_images; one image per group otherwise), sharded over the local devices
(config.test.devices), and PnP runs on a host thread pool (config.test.pnp_threads) while the devices compute
the next group. A group's wall time is shared among its images by detection count and goes on their CSV lines
(compilation excluded; detection time excluded, as in the paper's speed figures). With test.refiner, each pose is then refined by
render and compare inside the group's time (evaluate/refining.py). A detection without a pose is
logged and counted, never fatal; so is a detection, image or object whose input is broken
(evaluate/failures.py). The CSV is then scored with the built-in BOP19 scorer (writing.py). Beside the CSV,
OUTPUT.errors.jsonl holds each evaluated detection's rotation, translation and inlier errors against the gt
instance it matches (evaluate/error_report.py); their summary goes into the scores as 'errors'.
"""
import os
import time

import ml_collections
import numpy as np
from absl import logging

from mixri_jax.config import check_values
from mixri_jax.evaluate import methods, refining, scenes, setup, writing
from mixri_jax.evaluate.failures import Failures
from mixri_jax.evaluate.grouping import pipeline
from mixri_jax.evaluate.network import Network, load_params
from mixri_jax.evaluate.onboarding import add_descriptors
from mixri_jax.evaluate.setup import needs_network, output_split  # noqa: F401  (the API)
from mixri_jax.evaluate.writing import format_scores  # noqa: F401  (the API)
from mixri_jax.run_store import RunStore


class BopEvaluator:
  """Everything of a BOP evaluation that does not depend on the weights, done once; `run(params)` per weights.

  Built: the config checked; the detections read and every input checked (detections.check_inputs), what fails
  recorded; each object onboarded (model, bank, references, correspondences). On the first `run` with weights:
  the network's padded batch shapes compiled and, where config.test needs them, the bank descriptors encoded;
  later runs with other params of the same shapes reuse the compiled functions (nothing recompiles).

  config: an experiment config; dataset_dir: a BOP dataset; detections: 'gt' or a CNOS-format JSON; split: the
  dataset's folder. `shared`: a dict several evaluators of one process share (a sweep): the checked inputs of
  the same dataset and detections, and the networks of the same model and batch sizes, are reused from it.
  """

  def __init__(self, config: ml_collections.ConfigDict, dataset_dir: str, detections: str, split: str = 'test',
               progress: bool = True, shared: dict | None = None):
    check_values(config)
    self.config, self.dataset_dir, self.detections, self.split = config, dataset_dir, detections, split
    self.progress = progress
    self._shared = shared if shared is not None else {}
    self.all_detections, usable, self.cameras, input_failures, self.num_detections = setup.checked_inputs(
        dataset_dir, split, detections, self._shared)
    self._failures = Failures()
    self._failures.items = list(input_failures)
    self.needs_network = needs_network(config)
    self.objects, self.onboarding_s = setup.onboard_objects(usable, dataset_dir, config, self._failures, progress)
    self.by_image = setup.by_image(self.all_detections, usable, self.objects)
    self._scenes = scenes.Scenes(dataset_dir, split)
    self._descriptors_of = None  # the params the bank descriptors were encoded with
    self._diameters = None

  def diameters(self) -> dict:
    """{obj_id: diameter, metres} of the dataset's objects (scenes.diameters), read once."""
    if self._diameters is None:
      self._diameters = scenes.diameters(self.dataset_dir)
    return self._diameters

  @property
  def can_evaluate(self) -> bool:
    """Whether any detection is left to evaluate after the checks and the onboarding."""
    return bool(self.by_image)

  def network(self, params) -> Network:
    """The network of this config with `params`: compiled once per model, batch sizes and soft-argmax window in
    the shared dict, its params replaced for later weights."""
    key = ('network', self.config.model.to_json(), tuple(self.config.test.batch_sizes),
           self.config.test.softargmax_radius, self.config.test.devices)
    if key not in self._shared:
      self._shared[key] = Network(self.config, params)
    else:
      self._shared[key].set_params(params)
    return self._shared[key]

  def _onboard_weights(self, network, weights) -> float:
    """Encodes the bank descriptors and cached reference features of new weights (they depend on them), as
    part of the onboarding, not of any image's time; returns the seconds it took."""
    c = self.config.test
    if network is None or self._descriptors_of is weights:
      return 0.0
    start = time.perf_counter()
    for obj in self.objects.values():
      obj.features.clear()
      add_descriptors(obj, network, self.config)
      if c.cache_reference_features and c.method == 'network' and obj.fps is not None:
        methods.reference_features(network, obj, obj.fps, c.reference_feature_dir)
    self._descriptors_of = weights
    return time.perf_counter() - start

  def images(self, failures: Failures, drawn=frozenset()):
    """The images with something to evaluate, read in order (scenes.read_images); what cannot be read goes
    into `failures`; the depth of the images of `drawn` detections is read for their pictures."""
    return scenes.read_images(self.by_image, self._scenes, self.cameras, self.config, self.detections, drawn,
                              failures, self.progress)

  def _drawn(self, vis_dir) -> set:
    """The indices of the config.test.vis_count detections drawn into `vis_dir` (none without one)."""
    if not vis_dir or not self.all_detections:
      return set()
    picks = np.random.default_rng([self.config.seed, 2]).choice(
        len(self.all_detections), size=min(self.config.test.vis_count, len(self.all_detections)), replace=False)
    return set(picks.tolist())

  def run(self, params=None, output: str | None = None, vis_dir: str | None = None, strict: bool = False,
          network=None) -> tuple[list, dict]:
    """Estimates the pose of every detection, writes the BOP19 CSV `output` and scores it.

    params: the network's weights (method 'network' or 'retrieval', or MixRI+ references), or `network`: an
    object with the `Network` interface (tests wrap one). vis_dir: pictures of config.test.vis_count sampled
    detections. A detection, image or object that cannot be evaluated is left out of the CSV with a warning
    naming the file and the reason (evaluate/failures.py). When nothing could be evaluated a ValueError is
    raised and nothing is written (a CSV already there stays); with `strict`, when anything was left out, a
    ValueError follows once the CSV is written. The CSV and its errors file are written atomically
    (writing.write).
    Returns ([(detection, methods.Estimate)] of the evaluated detections, in the file's order, and the
    scorer's dict (AR, AR_MSSD, AR_MSPD, AR_VSD, recalls, ...) with num_detections (all, left out ones
    included), num_failed (evaluated without a pose), num_left_out and left_out (by kind: detection, camera,
    image, object), num_images, seconds_per_image, onboarding_s_per_object (model, bank from cache or
    rendered, references, bank descriptors), errors (error_report.report of the evaluated detections) and
    errors_file (their records, error_report.errors_path(output)) added).
    """
    c = self.config.test
    if output is None:
      raise ValueError('BopEvaluator.run: no output file')
    output_split(output, self.split)
    if self.needs_network and network is None:
      if params is None:
        raise ValueError(f'test.method={c.method!r} with test.reference_selection={c.reference_selection!r} '
                         "needs the network's params")
      network = self.network(params)
    failures = Failures()
    failures.items = list(self._failures.items)
    onboarding_s = self.onboarding_s + self._onboard_weights(network, params if params is not None else network)
    drawn = self._drawn(vis_dir)
    results = writing.Results(self.config, self.objects, self.diameters(), drawn, vis_dir)
    noise_rng = np.random.default_rng([self.config.seed, 1])
    refiner = refining.load_refiner(self.config, self._shared)
    pipeline(self.images(failures, drawn), self.config, network, self.objects, noise_rng, results.add, refiner)
    return results.in_file_order(), self._finish(output, results, failures, strict, onboarding_s)

  def _finish(self, output, results, failures, strict, onboarding_s) -> dict:
    """Reports what failed, writes the CSV and its errors file and scores them (see `run`)."""
    if results.failed:
      logging.warning('%d of %d evaluated detections got no pose', results.failed, results.evaluated)
    if results.without_mask:
      logging.warning('test.mask_choice: %d of %d evaluated detections had no mask and kept the PnP pose',
                      results.without_mask, results.evaluated)
    if results.refine_kept:
      logging.warning('test.refiner: %d of %d poses kept their unrefined pose (the first: %s)',
                      len(results.refine_kept), results.evaluated, results.refine_kept[0])
    if failures.items:
      logging.warning('%s', failures.summary())
    if not results.evaluated:
      raise ValueError(f'{output}: nothing could be evaluated ({self.num_detections} detections; '
                       f'{failures.summary()})')
    errors_file = writing.write(output, results)
    if strict and failures.items:
      raise ValueError(f'{output}: --strict: {failures.summary()}')
    counts = {'num_detections': self.num_detections, 'num_left_out': failures.num_detections,
              'left_out': failures.by_kind(), 'num_images': len(self.by_image),
              'onboarding_s_per_object': onboarding_s / max(len(self.objects), 1), 'errors_file': errors_file}
    return writing.score(self.dataset_dir, output, results, counts, progress=self.progress)


def evaluate(config: ml_collections.ConfigDict, workdir: str, dataset_dir: str, detections: str, output: str,
             split: str = 'test', vis_dir: str | None = None, network: Network | None = None,
             progress: bool = True, strict: bool = False, checkpoint: int | None = None, params=None) -> dict:
  """One evaluation: a BopEvaluator over the inputs, run once with the params of a checkpoint of `workdir`
  (checkpoint `checkpoint` where given, else the newest readable one; network.load_params), with `params`
  already loaded (a params file: eval.py --params), or with an already loaded `network`. Writes the BOP19 CSV
  `output` (METHOD_DATASET-SPLIT.csv) and returns BopEvaluator.run's scores with checkpoint_step added (None:
  given params or network, or none needed; -1: random initialisation)."""
  check_values(config)
  output_split(output, split)
  step = None
  if needs_network(config) and network is None and params is None:
    params, step = load_params(workdir, config, checkpoint)
  evaluator = BopEvaluator(config, dataset_dir, detections, split, progress)
  _, scores = evaluator.run(params, output, vis_dir=vis_dir, strict=strict, network=network)
  scores['checkpoint_step'] = step
  return scores


def training_evaluation(config: ml_collections.ConfigDict, workdir: str):
  """The trainer's BOP evaluation (config.bop_evals), or None where config.bop_evals.dataset_dir is ''.

  Returns on_validation(params, step) -> {'bop_AR': ..., 'bop_AR_MSSD': ..., 'bop_AR_MSPD': ..., ['bop_AR_VSD'],
  'bop_num_failed', 'bop_seconds_per_image'} for train.loop.train_and_validate: one BopEvaluator, built (inputs
  checked, objects onboarded) before training starts and compiled on the first call, writes
  WORKDIR/evals/STEP/mixri_DATASET-SPLIT.csv at each call. WORKDIR is a local folder here.
  """
  e = config.bop_evals
  if not e.dataset_dir:
    return None
  evaluator = BopEvaluator(config, e.dataset_dir, e.detections, e.split, progress=False)
  dataset = os.path.basename(os.path.normpath(e.dataset_dir)).replace('_', '')

  def on_validation(params, step: int) -> dict:
    output = str(RunStore(workdir).evals(step) / f'mixri_{dataset}-{e.split}.csv')
    _, scores = evaluator.run(params, output)
    record = {f'bop_{key}': scores[key] for key in ('AR', 'AR_VSD', 'AR_MSSD', 'AR_MSPD') if scores[key] is not None}
    record.update({'bop_num_failed': scores['num_failed'], 'bop_seconds_per_image': scores['seconds_per_image']})
    return record
  return on_validation

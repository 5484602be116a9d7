"""The preparation (prepare.py) as an Apache Beam pipeline: the same steps and bytes, on every core or a cluster.

  objects --Reshuffle--> Banks: render each object's bank + views (BankCache.ensure)  -> its key
  source shards --Reshuffle--> Shards (after every bank, a side input): source tar -> scenes -> samples with
      correspondences from the banks -> one ArrayRecord shard (prepare.write_shard)    -> its sample count
  all shards --> Index: index.json once every shard is there

It runs on DirectRunner (every core of this machine: `--direct_running_mode=multi_processing
--direct_num_workers=0`), and on Dataflow, Flink or Spark by pipeline options alone (docs/TRAINING.md has the
Dataflow command). Each element does what the in-process preparation does for it, with the same seeds, so the
files are byte for byte the in-process ones; a shard made from the current banks is left alone, so a pipeline
run again resumes.

A failed element is retried (`retries` more times) when the failure was an OSError (a flaky disk or network);
bad input (a FormatError naming the file, a broken mesh) is not. An element that still fails goes to the
failures output, and the run ends with one error naming every failed element, after the others finished and
without index.json, so that no training trusts the split. Progress: Beam counters in the namespace 'mixri'
(banks, shards_written, shards_current, samples, failures, retries, and the reader's repairs and skips:
masks_flipped, without_mesh), which the runner's UI shows live and `run` prints at the end.

Needs the optional extra `pip install -e '.[beam]'` (apache-beam); prepare.py needs nothing of it.
"""
import collections
import dataclasses
import os
import re
import time

import apache_beam as beam
from apache_beam.metrics.metric import Metrics, MetricsFilter
from apache_beam.options.pipeline_options import PipelineOptions

from mixri_jax.datasets.formats import shards
from mixri_jax.datasets.preparation import prepare
from mixri_jax.files import FormatError
from mixri_jax.user_errors import UserError

NAMESPACE = 'mixri'
COUNTERS = ('banks', 'shards_written', 'shards_current', 'samples', 'failures', 'retries', 'masks_flipped',
            'without_mesh')


@dataclasses.dataclass(frozen=True)
class Job:
  """What every worker needs to open the source and the output: picklable, so that the runner ships it."""
  source_root: str
  out: str
  config: object  # the experiment's ml_collections.ConfigDict
  split: str = 'train'
  models_dir: str | None = None
  shard_format: str = shards.RECORDS
  compression: str = shards.COMPRESSION


def _counter(name):
  return Metrics.counter(NAMESPACE, name)


class _Step(beam.DoFn):
  """One element of a stage, retried on OSError; opens the source and banks once per worker (setup)."""

  def __init__(self, job, retries, backoff_s):
    self._job, self._retries, self._backoff_s = job, retries, backoff_s
    self._retried, self._failures = _counter('retries'), _counter('failures')

  def setup(self):
    self._config = self._job.config
    self._source = prepare.open_source(self._job.source_root, self._job.models_dir)
    self._banks = prepare.bank_cache(self._job.out, self._source, self._config.image_size)

  def prepare(self, *side_inputs):
    """Called with the side inputs before each element."""

  def step(self, element):
    raise NotImplementedError

  def name(self, element):
    raise NotImplementedError

  def process(self, element, *side_inputs):
    self.prepare(*side_inputs)
    for attempt in range(self._retries + 1):
      try:
        yield beam.pvalue.TaggedOutput('done', self.step(element))
        return
      except FormatError as error:  # bad input: the same on every try
        failure = str(error).splitlines()[0]
        break
      except OSError as error:
        failure = f'{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ""}'
        if attempt < self._retries:
          self._retried.inc()
          time.sleep(self._backoff_s * 2 ** attempt)
      except Exception as error:  # pylint: disable=broad-exception-caught
        failure = f'{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ""}'
        break
    self._failures.inc()
    yield beam.pvalue.TaggedOutput('failed', f'{self.name(element)}: {failure}')


class _Bank(_Step):
  """obj_id -> (obj_id, bank key): the object's bank and views rendered into OUT/banks/ unless current."""

  def __init__(self, *args):
    super().__init__(*args)
    self._banks_counter = _counter('banks')

  def name(self, element):
    return f'object {element}'

  def step(self, obj_id):
    key = self._banks.ensure(obj_id, views=True)
    self._banks_counter.inc()
    return obj_id, key


class _Shard(_Step):
  """j -> (j, sample count): source shard j prepared into OUT/{split}/ (prepare.write_shard), after the banks."""

  def __init__(self, *args):
    super().__init__(*args)
    self._written, self._current, self._samples = (_counter(name) for name in
                                                   ('shards_written', 'shards_current', 'samples'))
    self._repairs = {name: _counter(name) for name in ('masks_flipped', 'without_mesh')}

  def name(self, element):
    return f'source shard {self._source.shards[element]}'

  def prepare(self, bank_keys):
    self._banks.trust(bank_keys)  # the Banks stage computed them from the meshes: no mesh is loaded again

  def step(self, j):
    job, tally = self._job, collections.Counter()
    count = prepare.write_shard(self._source, self._banks, j, os.path.join(job.out, job.split), self._config,
                                job.split, job.shard_format, job.compression, tally)
    for name, counter in self._repairs.items():
      counter.inc(tally[name])
    if count is None:
      self._current.inc()
    else:
      self._written.inc()
      self._samples.inc(count)
    return j, count


class ElementsFailed(UserError):
  """Elements of the pipeline failed after their retries; the message names each, and the split stays without
  index.json."""


_FAILED = 'element(s) failed, so the split has no index.json: '


def _write_index(unused_counts, job, failures, num_shards):
  """index.json once every shard exists and nothing failed; else one error naming every failed element."""
  if failures:
    raise ElementsFailed(f'{os.path.join(job.out, job.split)}: {len(failures)} {_FAILED}' + '; '.join(sorted(failures)))
  if not shards.write_index(os.path.join(job.out, job.split), num_shards):
    raise RuntimeError(f'{os.path.join(job.out, job.split)}: shards missing after every element finished')
  yield True


def build(pipeline, job, object_ids, num_shards, retries=2, backoff_s=1.0):
  """Adds the preparation of `job` to `pipeline`: the Banks, Shards and Index stages (module docstring)."""
  banks = (pipeline | 'Objects' >> beam.Create(sorted(object_ids)) | 'SpreadObjects' >> beam.Reshuffle()
           | 'Banks' >> beam.ParDo(_Bank(job, retries, backoff_s)).with_outputs('done', 'failed'))
  made = (pipeline | 'SourceShards' >> beam.Create(range(num_shards)) | 'SpreadShards' >> beam.Reshuffle()
          | 'Shards' >> beam.ParDo(_Shard(job, retries, backoff_s), beam.pvalue.AsList(banks.done))
          .with_outputs('done', 'failed'))
  failures = ((banks.failed, made.failed) | 'Failures' >> beam.Flatten())
  return (made.done | 'Counts' >> beam.combiners.ToList()
          | 'Index' >> beam.FlatMap(_write_index, job, beam.pvalue.AsList(failures), num_shards))


def run(source_root, out, config, split='train', models_dir=None, pipeline_args=(), retries=2,
        shard_format=shards.RECORDS, compression=shards.COMPRESSION):
  """Prepares a whole split with Beam (pipeline options from `pipeline_args`, DirectRunner by default): the
  files of prepare.prepare_split. Returns {name: value} of the counters (COUNTERS) in the 'mixri' namespace.

  Raises FormatError, before the pipeline starts, where OUT/{split} was prepared with another config or
  source; RuntimeError naming every failed element where some failed."""
  source, _, _ = prepare.start_split(source_root, out, config, split, models_dir)  # meta.json, or refuse
  job = Job(source_root, out, config, split, models_dir, shard_format, compression)
  pipeline = beam.Pipeline(options=PipelineOptions(list(pipeline_args)))
  build(pipeline, job, source.objects, len(source.shards), retries)
  try:
    result = pipeline.run()
    result.wait_until_finish()
  except Exception as error:  # pylint: disable=broad-exception-caught
    # Runners wrap what a step raised in their own errors and tracebacks: keep our line alone.
    line = next((line for line in str(error).splitlines() if _FAILED in line), None)
    if line is None:
      raise
    line = re.sub(r" \[while running '[^']*'\]$", '', line)
    raise ElementsFailed(line[line.index(os.path.join(out, split)):] if os.path.join(out, split) in line
                         else line) from None
  counters = result.metrics().query(MetricsFilter().with_namespace(NAMESPACE))['counters']
  found = {name: 0 for name in COUNTERS}
  for counter in counters:
    found[counter.key.metric.name] += counter.committed
  return found

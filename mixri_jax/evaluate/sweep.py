"""Several evaluations in one process: the one harness (`evaluate_settings` over `Setting`s) that sweeps, the
demo's table of methods and the accuracy scripts run, sharing what the settings share: the checked detections
and cameras, the banks, and the compiled network of each model and batch-size set (BopEvaluator's `shared`).

Sweeps: a list of config overrides (`eval.py ... --sweep 'test.num_refs=4,8,12,24'`) or of checkpoints
(`--sweep 'step=800,1600,2400'`: the learning curve), each checkpoint's params read once per model section.
Each setting writes its own CSV (and its .errors.jsonl), in a folder named after it beside the output; a
summary table lists them all, with the overall error summary (evaluate/error_report.py) of each.
"""
import csv
import dataclasses
import io
import itertools
import os
import time
from typing import Any, Iterator

import ml_collections
from absl import logging

from mixri_jax.config import check_values
from mixri_jax.evaluate import error_report, tables
from mixri_jax.evaluate.network import load_params
from mixri_jax.evaluate.run import BopEvaluator, needs_network, output_split
from mixri_jax.files import atomic_write

# The overall error summary of a setting, beside its AR (num_detections is the scores' own, left out ones included).
ERROR_FIELDS = tuple(f for f in error_report.SUMMARY_FIELDS if f != 'num_detections')
SUMMARY_FIELDS = ('setting', 'AR', 'AR_VSD', 'AR_MSSD', 'AR_MSPD', 'num_detections', 'num_failed',
                  'num_left_out', 'seconds_per_image', 'onboarding_s_per_object') + ERROR_FIELDS + ('seconds', 'csv')


def _field(config: ml_collections.ConfigDict, key: str):
  node = config
  *parents, leaf = key.split('.')
  try:
    for name in parents:
      node = node[name]
    return node, leaf, node[leaf]
  except (KeyError, AttributeError, TypeError):
    raise ValueError(f'--sweep: {key!r} is not a config field') from None


def _parse_value(text: str, current, key: str):
  """`text` as a value of the type of the field's current value."""
  if isinstance(current, bool):
    if text not in ('True', 'False', 'true', 'false'):
      raise ValueError(f'--sweep: {key}={text!r} is not a bool')
    return text in ('True', 'true')
  for kind in (int, float, str):
    if isinstance(current, kind):
      try:
        return kind(text)
      except ValueError:
        raise ValueError(f'--sweep: {key}={text!r} is not of type {kind.__name__}') from None
  raise ValueError(f'--sweep: {key} is a {type(current).__name__}; only int, float, str and bool fields sweep')


def parse_sweeps(config: ml_collections.ConfigDict, specs) -> list[dict]:
  """['FIELD=V1,V2,...', ...] -> one {field: value} per setting, the product of all specs in order.

  A field that is not in `config`, or a value that is not of the field's type, is a ValueError naming it.
  """
  axes = []
  for spec in specs:
    key, sep, values = spec.partition('=')
    key = key.strip()
    if not sep or not values.strip():
      raise ValueError(f'--sweep: {spec!r} is not FIELD=VALUE1,VALUE2,...')
    current = 0 if key == STEP else _field(config, key)[2]
    axes.append([(key, _parse_value(v.strip(), current, key)) for v in values.split(',')])
  return [dict(setting) for setting in itertools.product(*axes)]


STEP = 'step'  # the sweep key that picks the checkpoint rather than a config field


def setting_name(overrides: dict) -> str:
  """'test.num_refs=4,test.tau_occ=1.0': the setting's folder name and its row in the summary."""
  return ','.join(f'{key}={value}' for key, value in overrides.items())


def apply(config: ml_collections.ConfigDict, overrides: dict) -> ml_collections.ConfigDict:
  """A copy of `config` with `overrides` set (still locked: a field must exist)."""
  config = config.copy_and_resolve_references()
  config.lock()
  for key, value in overrides.items():
    if key != STEP:
      node, leaf, _ = _field(config, key)
      node[leaf] = value
  return config


def setting_output(output: str, overrides: dict) -> str:
  """OUTPUT_DIR/<setting>/METHOD_DATASET-SPLIT.csv: each setting's CSV keeps the BOP name."""
  return os.path.join(os.path.dirname(output), setting_name(overrides), os.path.basename(output))


def summary_path(output: str) -> str:
  """The summary table beside the output: OUTPUT_DIR/METHOD_DATASET-SPLIT.sweep.csv."""
  return os.path.splitext(output)[0] + '.sweep.csv'


@dataclasses.dataclass(frozen=True)
class Setting:
  """One evaluation of several: its name (a summary's row), config, CSV `output` (METHOD_DATASET-SPLIT.csv),
  the network's `params` (used where the config's method needs a network) or an already built `network`, the
  folder of its pictures (None: none) and the checkpoint step the params are of (for the summary)."""
  name: str
  config: Any
  output: str
  params: Any = None
  network: Any = None
  vis_dir: str | None = None
  step: int | None = None


@dataclasses.dataclass(frozen=True)
class Evaluated:
  """A setting's evaluation: its BopEvaluator, [(detection, Estimate)] and scores (BopEvaluator.run), and its
  wall time; or, for a setting that could not be evaluated, the first line of its error."""
  setting: Setting
  evaluator: Any = None
  estimates: list | None = None
  scores: dict | None = None
  seconds: float = 0.0
  error: str | None = None


def evaluate_settings(settings: list[Setting], dataset_dir: str, detections: str, split: str = 'test',
                      strict: bool = False, progress: bool = True, shared: dict | None = None,
                      keep_going: bool = True) -> Iterator[Evaluated]:
  """Evaluates `settings` in order, one BopEvaluator each over the same inputs, all sharing `shared` (the
  evaluators' shared dict: checked inputs, banks, compiled networks); yields each one's Evaluated as it ends.
  A setting that fails as a whole (a ValueError: nothing could be evaluated, or `strict`) is, with
  `keep_going`, logged and yielded with its error, and the next one runs; without, the error is raised."""
  shared = {} if shared is None else shared
  for setting in settings:
    start = time.perf_counter()
    try:
      evaluator = BopEvaluator(setting.config, dataset_dir, detections, split, progress, shared=shared)
      estimates, scores = evaluator.run(setting.params if needs_network(setting.config) else None, setting.output,
                                        vis_dir=setting.vis_dir, strict=strict, network=setting.network)
    except ValueError as e:
      if not keep_going:
        raise
      logging.warning('%s: %s', setting.name, e)
      yield Evaluated(setting, seconds=time.perf_counter() - start, error=str(e).splitlines()[0])
      continue
    yield Evaluated(setting, evaluator, estimates, scores, time.perf_counter() - start)


def summary_row(done: Evaluated) -> dict:
  """A sweep summary's row of one evaluation: {setting, SUMMARY_FIELDS..., checkpoint_step} or its error."""
  row = {'setting': done.setting.name, 'csv': done.setting.output, 'seconds': done.seconds}
  if done.error is not None:
    return {**row, 'error': done.error}
  row.update({field: done.scores.get(field) for field in SUMMARY_FIELDS if field in done.scores})
  row.update({field: done.scores['errors']['overall'][field] for field in ERROR_FIELDS})
  return {**row, 'checkpoint_step': done.setting.step}


def sweep(config: ml_collections.ConfigDict, workdir: str, dataset_dir: str, detections: str, output: str,
          settings: list[dict], split: str = 'test', strict: bool = False, checkpoint: int | None = None,
          progress: bool = True, shared: dict | None = None) -> list[dict]:
  """Evaluates every setting of `settings` (parse_sweeps) in this process; returns one summary row per setting
  ({setting, AR, ..., csv}, SUMMARY_FIELDS) and writes them to summary_path(output).

  Every setting's config is checked, and every checkpoint the settings name is read, before any evaluation;
  the summary is rewritten (atomically) after each setting, so a sweep cut short keeps the rows it finished.
  A setting that fails as a whole (nothing could be evaluated, or --strict) is reported in its row (AR empty)
  and logged; the others still run. A ValueError follows at the end when no setting could be evaluated.
  `shared`: the evaluators' shared dict (BopEvaluator).
  """
  output_split(output, split)
  configs = [apply(config, overrides) for overrides in settings]
  for overrides, setting_config in zip(settings, configs):
    try:
      check_values(setting_config)
    except ValueError as e:
      raise ValueError(f'--sweep {setting_name(overrides)}: {e}') from None
  # Every checkpoint the settings name is read before anything is evaluated: a missing or unreadable step
  # fails now, not after the settings before it.
  params_of = {}
  for overrides, setting_config in zip(settings, configs):
    if needs_network(setting_config):
      key = (setting_config.model.to_json(), overrides.get(STEP, checkpoint))
      if key not in params_of:
        try:
          params_of[key] = load_params(workdir, setting_config, key[1])
        except (FileNotFoundError, ValueError) as e:
          kind = FileNotFoundError if isinstance(e, FileNotFoundError) else ValueError
          raise kind(f'--sweep {setting_name(overrides)}: {e}') from None
  jobs = []
  for overrides, setting_config in zip(settings, configs):
    params, step = params_of.get((setting_config.model.to_json(), overrides.get(STEP, checkpoint)), (None, None))
    jobs.append(Setting(setting_name(overrides), setting_config, setting_output(output, overrides), params,
                        step=step))  # (None, None) where the setting needs no network
  rows = []
  for done in evaluate_settings(jobs, dataset_dir, detections, split, strict, progress, shared):
    rows.append(summary_row(done))
    logging.info('--sweep %s: AR %s (%.1f s)', done.setting.name, rows[-1].get('AR'), done.seconds)
    write_summary(summary_path(output), rows)  # after every setting: a sweep cut short keeps what it finished
  if not any('AR' in row for row in rows):
    raise ValueError(f'{summary_path(output)}: no setting could be evaluated (the first: {rows[0].get("error")})')
  return rows


def write_summary(path: str, rows: list[dict]) -> None:
  """The summary table (SUMMARY_FIELDS, checkpoint_step, error) of `rows`, written atomically."""
  text = io.StringIO()
  writer = csv.DictWriter(text, fieldnames=SUMMARY_FIELDS + ('checkpoint_step', 'error'))
  writer.writeheader()
  for row in rows:
    writer.writerow(row)
  atomic_write(path, lambda f: f.write(text.getvalue().encode()))


# The summary's columns: (header, row field, decimals).
SUMMARY_COLUMNS = (('AR', 'AR', 4), ('VSD', 'AR_VSD', 4), ('MSSD', 'AR_MSSD', 4), ('MSPD', 'AR_MSPD', 4),
                   ('s/image', 'seconds_per_image', 3), ('seconds', 'seconds', 1), ('rot deg', 'rot_deg_median', 2),
                   ('<=15deg', 'rot_within_15deg', 3), ('xy mm', 'xy_mm_median', 1), ('z mm', 'z_mm_median', 1),
                   ('xy %', 'xy_pct_median', 1), ('z %', 'z_pct_median', 1), ('inliers', 'inliers_median', 0))


def format_summary(rows: list[dict]) -> str:
  """The summary as an aligned table, one line per setting (a setting that failed: its error)."""
  return tables.format_table([(r['setting'], r if 'AR' in r else {'failed': r.get('error')}) for r in rows],
                             SUMMARY_COLUMNS, 'setting')

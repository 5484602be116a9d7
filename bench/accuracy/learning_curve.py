"""Plots a training run's learning curve (metrics.jsonl): training and validation loss, and the validation
location error and occlusion accuracy, against steps; and AR: the trainer's own BOP evaluations (config.bop_evals,
`bop_AR` in metrics.jsonl) and any --ar file: bench/accuracy/curve_ar.sh's JSON lines, or the summary of a checkpoint
sweep (`eval.py ... --sweep step=800,1600,...` writes OUTPUT_DIR/METHOD_DATASET-SPLIT.sweep.csv).

  python bench/accuracy/learning_curve.py --workdir runs/cpu --out results/cpu_curve.png \
    [--ar results/cpu/curve_ar.jsonl]
"""
import csv
import json
import os

import matplotlib
from absl import app, flags

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402

from mixri_jax.files import read_json_lines  # noqa: E402
from mixri_jax.run_store import RunStore  # noqa: E402

_WORKDIR = flags.DEFINE_string('workdir', None, 'Training directory with metrics.jsonl.', required=True)
_OUT = flags.DEFINE_string('out', None, 'The png to write.', required=True)
_AR = flags.DEFINE_multi_string('ar', [], 'JSON lines {step, AR, ...} (bench/accuracy/curve_ar.sh) or a step sweep\'s '
                                '.sweep.csv; several allowed.')
_AR_LABELS = flags.DEFINE_list('ar_labels', [], 'Legend of each --ar (default: its file name).')


def read_ar(path):
  """[(step, AR)] of a curve file: JSON lines with step and AR (a shell pipeline writes them as it goes, so a
  line a kill cut short is dropped with a warning), or a sweep summary CSV (checkpoint_step, AR)."""
  if path.endswith('.csv'):
    with open(path) as f:
      return [(int(row['checkpoint_step']), float(row['AR'])) for row in csv.DictReader(f) if row.get('AR')]
  return [(int(r['step']), float(r['AR'])) for r in read_json_lines(path, torn_tail=True) if r.get('AR') is not None]


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  records = RunStore(_WORKDIR.value).read_metrics()
  train = [r for r in records if 'loss' in r]
  val = [r for r in records if 'val_loss' in r]
  labels = _AR_LABELS.value or [os.path.basename(path) for path in _AR.value]
  ar = [(label, sorted(read_ar(path))) for label, path in zip(labels, _AR.value)]
  trained = [(r['step'], r['bop_AR']) for r in records if 'bop_AR' in r]
  if trained:
    ar.append(('evaluated while training (config.bop_evals)', trained))
  figure, axes = plt.subplots(1, 4 if ar else 3, figsize=(17 if ar else 13, 3.6))
  axes[0].plot([r['step'] for r in train], [r['loss'] for r in train], label='train L', alpha=0.6)
  axes[0].plot([r['step'] for r in val], [r['val_loss'] for r in val], 'o-', label='validation L')
  axes[0].set_title('loss')
  axes[1].plot([r['step'] for r in val], [r['val_uv_error_px'] for r in val], 'o-', label='validation')
  axes[1].set_title('location error of visible points (crop px)')
  axes[2].plot([r['step'] for r in val], [r['val_occ_accuracy'] for r in val], 'o-', label='validation')
  axes[2].set_title('occlusion accuracy')
  for label, points in ar:
    axes[3].plot([step for step, _ in points], [100 * value for _, value in points], 'o-', label=label)
  if ar:
    axes[3].set_title('AR (%)')
  for axis in axes:
    axis.set_xlabel('step')
    axis.legend()
  figure.tight_layout()
  os.makedirs(os.path.dirname(_OUT.value) or '.', exist_ok=True)
  figure.savefig(_OUT.value, dpi=90)
  print(json.dumps({'steps': train[-1]['step'], 'final_val': val[-1] if val else None,
                    'ar': {label: points for label, points in ar}}))


if __name__ == '__main__':
  app.run(main)

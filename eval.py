"""Evaluates MixRI on a BOP dataset and scores the result (paper 4.2; docs/PROTOCOL.md):

  python eval.py --config configs/NAME.py (--workdir TRAIN_DIR [--step N] | --params FILE.msgpack) \
    --dataset_dir BOP_DATASET_DIR --detections gt|FILE.json --output RESULTS.csv [--strict] [--split test] \
    [--vis DIR] [--config.test.num_refs=24 ...] [--sweep 'test.num_refs=4,8,12,24' ...]

--workdir evaluates a checkpoint of a training run; --params a params file (the shipped pretrained/NAME.msgpack,
or one exported by mixri_jax.pretrained), checked against the config's model as the demo checks it: every
array's name, shape and dtype, and, where PATH.json lies beside it, its sha256, the model config it was trained
with, and its crop size (a warning where config.image_size differs).

A detection, image or object whose input is broken is left out of the CSV with a warning naming the file and
the reason, and counted at the end; the exit status is non-zero only when nothing could be evaluated, or with
--strict. RESULTS.csv must be named METHOD_DATASET-SPLIT.csv (BOP's convention, no '_' in METHOD). The method and the
references come from config.test ('network' | 'oracle' | 'retrieval'; 'fps' | 'retrieval').
Beside RESULTS.csv, RESULTS.errors.jsonl holds one line per evaluated detection: its rotation error (degrees,
no symmetry handling), translation error across the image (xy) and in depth (z), in mm and % of the diameter,
and its RANSAC inliers and their mean reprojection error (crop pixels; evaluate/error_report.py).
Prints the AR table, the error summary per object and overall and, as its last line, one JSON object with the
scores (the error summary under 'errors'); with --sweep, the summary table (with each setting's overall error
summary) and, as its last line, a JSON list of one row per setting.
"""
import json

from absl import app, flags
from ml_collections import config_flags

from mixri_jax import compilation, user_errors
from mixri_jax.evaluate import sweep as sweep_lib
from mixri_jax.evaluate.network import load_params
from mixri_jax.evaluate.run import evaluate, format_scores, needs_network

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file (configs/NAME.py[:arg]).',
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string('workdir', None, 'Training directory whose checkpoint is evaluated.')
_PARAMS = flags.DEFINE_string('params', None, 'Params file (PATH.msgpack, PATH.json beside it) to evaluate instead '
                              'of a --workdir checkpoint, e.g. pretrained/cpu160.msgpack.')
_STEP = flags.DEFINE_integer('step', None, 'Checkpoint step to evaluate; default the newest readable one (an '
                             'unreadable newest checkpoint falls back to the one before it, with a warning).')
_DATASET_DIR = flags.DEFINE_string('dataset_dir', None, 'BOP dataset folder (models/, test/, camera.json).')
_DETECTIONS = flags.DEFINE_string('detections', 'gt', "'gt' (ground-truth visible boxes) or a CNOS-format JSON.")
_OUTPUT = flags.DEFINE_string('output', None, 'BOP19 results CSV to write, named METHOD_DATASET-SPLIT.csv.')
_SPLIT = flags.DEFINE_string('split', 'test', 'Split folder of the dataset.')
_VIS = flags.DEFINE_string('vis', None, 'Folder for pictures of config.test.vis_count sampled detections.')
_STRICT = flags.DEFINE_bool('strict', False, 'Exit non-zero when any detection, image or object could not be '
                            'evaluated (by default they are left out of the CSV with a warning).')
_SWEEP = flags.DEFINE_multi_string(
    'sweep', [], "FIELD=V1,V2,... : evaluate each value of a config field in this one process (several --sweep: "
    'every combination); each setting writes OUTPUT_DIR/FIELD=V/METHOD_DATASET-SPLIT.csv, and '
    'OUTPUT_DIR/METHOD_DATASET-SPLIT.sweep.csv summarises them.')
flags.mark_flags_as_required(['config', 'dataset_dir', 'output'])
flags.mark_flags_as_mutual_exclusive(['workdir', 'params'], required=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  compilation.use_persistent_cache()
  if _PARAMS.value is not None and (_SWEEP.value or _STEP.value is not None):
    raise app.UsageError('--sweep and --step read the checkpoints of a --workdir; they do not go with --params')
  if _SWEEP.value:
    if _VIS.value:
      raise app.UsageError('--vis draws one evaluation; it does not go with --sweep')
    # Bad input is one line naming the file (user_errors.run); an error raised inside a library keeps its traceback.
    settings = sweep_lib.parse_sweeps(_CONFIG.value, _SWEEP.value)
    rows = sweep_lib.sweep(_CONFIG.value, _WORKDIR.value, _DATASET_DIR.value, _DETECTIONS.value, _OUTPUT.value,
                           settings, split=_SPLIT.value, strict=_STRICT.value, checkpoint=_STEP.value)
    print(sweep_lib.format_summary(rows))
    print(json.dumps(rows))
    return
  # A params file is checked against the config's model (and its crop size) as the demo checks it.
  params = (load_params(_PARAMS.value, _CONFIG.value)[0]
            if _PARAMS.value is not None and needs_network(_CONFIG.value) else None)
  scores = evaluate(_CONFIG.value, _WORKDIR.value, _DATASET_DIR.value, _DETECTIONS.value, _OUTPUT.value,
                    split=_SPLIT.value, vis_dir=_VIS.value, strict=_STRICT.value, checkpoint=_STEP.value, params=params)
  print(format_scores(scores))


if __name__ == '__main__':
  user_errors.run(main, 'eval.py')

"""Every config field in one table (TABLE): its default (the paper's value), its rule, a one-line doc and its
roles. configs/paper.py is `defaults()`; the value checks (`check_values`), the fields a resumed run may change,
the recipe of prepared data, the model fields that say how (not what) the network computes and the flags of
data/make_synthetic.py are all read off the table, so a new field is one row (and its test).

A row is F(dotted name, default, rule, doc, *roles); a section row S(prefix, doc, *roles) gives every field
under it its roles too. docs/CONFIG.md is this table as a page (`python -m mixri_jax.schema > docs/CONFIG.md`).
"""
import dataclasses
import math

import ml_collections

# ------------------------------------------------------------------------------------------------ rules
# A rule is (what a value must be, the test): a bad value is one line naming the field, its value and the rule,
# before anything is built or compiled, not a traceback after minutes of compiling or a run that trains to the
# end and keeps nothing.


def _is_int(value) -> bool:
  return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
  return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def integer(low: int | None = None):
  """An integer >= low (any integer where low is None)."""
  return ('an integer' + ('' if low is None else f' >= {low}'),
          lambda v: _is_int(v) and (low is None or v >= low))


def number(low: float, high: float | None = None, low_open: bool = False, high_open: bool = False):
  """A finite number in [low, high] (open at an end on request; no upper bound where high is None)."""
  ends = f'{"(" if low_open else "["}{low:g}, {"inf)" if high is None else f"{high:g}" + (")" if high_open else "]")}'
  def ok(v):
    return (_is_number(v) and (v > low if low_open else v >= low)
            and (high is None or (v < high if high_open else v <= high)))
  return f'a number in {ends}', ok


def one_of(*choices):
  return f'one of {choices}', lambda v: v in choices and type(v) is type(choices[0])


def integers(low: int):
  """A non-empty tuple or list of integers >= low."""
  return (f'a non-empty sequence of integers >= {low}',
          lambda v: isinstance(v, (tuple, list)) and len(v) > 0 and all(_is_int(x) and x >= low for x in v))


FLAG = ('True or False', lambda v: isinstance(v, bool))
TEXT = ('a string', lambda v: isinstance(v, str))
NAME = ('a non-empty string', lambda v: isinstance(v, str) and bool(v))
COUNT, SIZE = integer(0), integer(1)  # a count may be 0 (where 0 means none or off), a size may not
AMOUNT, POSITIVE, FRACTION = number(0), number(0, low_open=True), number(0, 1)
AMOUNTS_XYZ = ('three amounts >= 0 (x, y, z)',
               lambda v: isinstance(v, (tuple, list)) and len(v) == 3 and all(_is_number(x) and x >= 0 for x in v))

# ------------------------------------------------------------------------------------------------ roles
RECIPE = 'recipe'        # prepared training data depend on it: meta.json records it, a folder of another is refused
RESUMABLE = 'resumable'  # a resumed run may change it; any other field must be what WORKDIR/config.json holds
HOW = 'how'              # model: how the network is computed, not what: params run under any value
TEST_TIME = 'test-time'  # model: a test-time choice for the same weights; a difference from training is logged
SCENE = 'scene'          # the synthetic scenes' randomisation: data/make_synthetic.py takes it as a flag


@dataclasses.dataclass(frozen=True)
class Field:
  name: str            # dotted: 'model.dim'
  default: object      # the paper's value
  rule: tuple          # (what a value must be, the test)
  doc: str
  roles: frozenset


@dataclasses.dataclass(frozen=True)
class Section:
  prefix: str          # '' for the top-level fields
  doc: str
  roles: frozenset


def F(name, default, rule, doc, *roles):  # noqa: N802 (a table row)
  return Field(name, default, rule, doc, frozenset(roles))


def S(prefix, doc, *roles):  # noqa: N802 (a table row)
  return Section(prefix, doc, frozenset(roles))


# Why a field may change on resume: how long a run goes, the params a new run starts from (a resume restores
# its own), how it logs, saves and validates, its BOP and test-time settings, where its data lie and how they
# are read, the learning rate and clipping that the NaN guard's advice changes, and how the model is computed
# (the same function of the same parameters). Anything else changed (the model, the data's content, seed, batch
# size, the loss, the rest of the optimiser) would continue a checkpoint as another experiment under the first
# one's label.
TABLE = (
    S('', 'the run: seed, crop size, batch, schedule, logging, checkpoints, validation'),
    F('seed', 0, COUNT, 'the seed of the initial params, the data, the references and the batches', RECIPE),
    F('image_size', 224, SIZE, 'query crop and reference side (H = W), pixels; a multiple of the stride', RECIPE),
    F('init_params', '', TEXT, 'a params file (mixri_jax.pretrained) a new run starts from: a fine-tune', RESUMABLE),
    F('batch_size', 32, SIZE, "global batch: 8 per device on the paper's 4 GPUs"),
    F('total_steps', 600_000, SIZE, 'the schedule\'s length; training stops there', RESUMABLE),
    F('train_minutes', 0.0, AMOUNT, '> 0: stop (and save) after this much training; rerun to continue', RESUMABLE),
    F('stop_at_step', 0, COUNT, "> 0: stop (and save) at this step, the schedule still total_steps'", RESUMABLE),
    F('deterministic_gpu', False, FLAG,
      "XLA's deterministic GPU reductions: bitwise resume on GPUs (slower)", RESUMABLE),
    F('log_every', 100, SIZE, 'steps between lines of metrics.jsonl', RESUMABLE),
    F('tensorboard', False, FLAG, 'also TensorBoard events in the workdir (needs tensorboardX)', RESUMABLE),
    F('checkpoint_every', 5000, SIZE, 'steps between checkpoints', RESUMABLE),
    F('keep_checkpoints', 3, SIZE, 'newest checkpoints kept', RESUMABLE),
    F('validate_every', 5000, SIZE, 'validation: the loss on held-out synthetic objects', RESUMABLE),
    F('validation_batches', 4, SIZE, '... over this many batches, the same ones at every validation', RESUMABLE),
    S('model', 'the network (paper 3.3-3.4; docs/model.md)'),
    F('model.dim', 256, SIZE, 'D, the feature width; a multiple of num_heads'),
    F('model.rotations', 8, one_of(0, 4, 8), 'C_n of the encoder: 8, 4 (exact, rot90) or 0 (no equivariance)'),
    F('model.stem_fields', 8, SIZE, 'regular fields (each of size n) after the 6x6 stride-2 lifting conv'),
    F('model.stage_fields', (16, 24, 32), integers(1), 'fields per residual stage'),
    F('model.stage_strides', (2, 2, 1), integers(1), "one per stage; with the stem's 2 the output stride is 8"),
    F('model.blocks_per_stage', 1, SIZE, 'residual blocks per stage of the encoder'),
    F('model.num_heads', 8, SIZE, 'attention heads of the mixer'),
    F('model.mlp_ratio', 4, SIZE, "hidden width of the mixer's MLPs, in multiples of D"),
    F('model.mixer_iters', 4, SIZE, 'n0', TEST_TIME),
    F('model.sap_iters', 2, COUNT, 'n1', TEST_TIME),
    F('model.saf_iters', 2, COUNT, 'n2', TEST_TIME),
    F('model.marq_iters', 2, COUNT, 'n3', TEST_TIME),
    F('model.use_sap', True, FLAG, 'the SAP module (ablation: False)'),
    F('model.query_position_encoding', True, FLAG,
      "the sine encoding added to the query's feature cells too (ablation)"),
    F('model.use_saf', True, FLAG, 'the SAF module (ablation: False)'),
    F('model.use_marq', True, FLAG, 'the MARQ module (ablation: False)'),
    F('model.head_channels', 16, SIZE, 'channels of the Conv3D backbone over the cost volume'),
    F('model.head_layers', 2, SIZE, 'Conv3D layers over the cost volume'),
    F('model.point_kernel', 1, SIZE, 'Conv3D kernel along the point axis: (point_kernel, 3, 3)'),
    F('model.softargmax_temperature', 20.0, POSITIVE, 'TAPIR-style spatial soft-argmax', TEST_TIME),
    F('model.softargmax_radius', 5.0, POSITIVE, 'cells around the hard argmax', TEST_TIME),
    F('model.dtype', 'float32', one_of('float32', 'bfloat16'), "compute dtype ('bfloat16' on accelerators)", HOW),
    F('model.kernels', 'auto', one_of('auto', 'xla', 'cpu'),
      "'auto' | 'xla' | 'cpu': platform kernels (docs/model.md); auto = cpu on CPU", HOW, RESUMABLE),
    F('model.attention', 'auto', one_of('auto', 'xla', 'cudnn'),
      "'auto' | 'xla' | 'cudnn' (GPU, bf16/f16, explicit only); auto = the kernels' own", HOW, RESUMABLE),
    F('model.iterations', 'unroll', one_of('unroll', 'scan'),
      "'unroll' | 'scan' the mixer's n0 x n_i iterations (docs/model.md)", HOW, RESUMABLE),
    F('model.remat', False, FLAG, 'recompute block activations in the backward pass (large batches)', HOW, RESUMABLE),
    S('refiner', "the refiner of Table 5: MegaPose's RGB refiner (mixri_jax/refine/, docs/model.md)"),
    F('refiner.blocks', (3, 4, 6, 3), integers(1), 'BasicBlocks per stage of the ResNet trunk: ResNet-34'),
    F('refiner.width', 64, SIZE, 'channels of the first stage; stage i has width * 2^i'),
    F('refiner.num_views', 4, SIZE, 'K renderings at the pose estimate (MegaPose: TCO + 3 front views)'),
    F('refiner.normals', True, FLAG, "surface normals rendered beside each view's RGB"),
    F('refiner.input_size', (240, 320), integers(1), '(H, W) of the observed crop and the renderings, pixels'),
    S('refiner_train', "training the refiner (train_refiner.py; MegaPose's recipe, train/refiner.py)"),
    F('refiner_train.dataset_dir', '', TEXT, "a MegaPose-GSO folder; '' = the embedded synthetic training scenes"),
    F('refiner_train.init_params', '', TEXT, "a refiner params file to start from ('' = fresh from seed)"),
    F('refiner_train.steps', 200000, SIZE, 'training steps of the refiner'),
    F('refiner_train.batch_size', 32, SIZE, 'crops per step'),
    F('refiner_train.learning_rate', 3e-4, POSITIVE, 'Adam, linear warm-up then cosine decay'),
    F('refiner_train.warmup_steps', 2000, COUNT, 'steps of linear warm-up'),
    F('refiner_train.grad_clip_norm', 1.0, POSITIVE, 'the global gradient norm is clipped to this'),
    F('refiner_train.rotation_std_deg', 15.0, AMOUNT, 'the initial pose: each Euler angle ~ N(0, this)'),
    F('refiner_train.translation_std_m', (0.01, 0.01, 0.05), AMOUNTS_XYZ,
      'and its translation offset ~ N(0, this) per axis'),
    F('refiner_train.iterations', 3, SIZE, 'unrolled iterations per step, grown from 1 over iterations_warmup'),
    F('refiner_train.iterations_warmup', 20000, COUNT, 'steps over which the unrolled iterations grow to iterations'),
    F('refiner_train.min_visib_fract', 0.1, FRACTION, 'instances less visible than this are not trained on'),
    F('refiner_train.checkpoint_every', 1000, SIZE, 'steps between checkpoints'),
    F('refiner_train.keep_checkpoints', 3, SIZE, 'newest checkpoints kept'),
    S('data', 'the training samples: references, correspondences and crops (paper 3.2; docs/DATA.md)'),
    F('data.dataset_dir', '', TEXT, "prepared shards; '' = the embedded synthetic default", RESUMABLE),
    F('data.num_refs', 12, SIZE, 'S, the references of each training sample', RECIPE),
    F('data.num_points', 240, SIZE, 'N, the object points sampled for each training sample', RECIPE),
    F('data.occlusion_tau', 0.004, POSITIVE, 'tau, metres: a point this far behind the depth is occluded', RECIPE),
    F('data.erode_iterations', 3, COUNT, 'erosions of the reference masks before points are sampled', RECIPE),
    F('data.crop_scale', 1.0, POSITIVE, 'the query crop is the box side times this', RECIPE),
    F('data.box_jitter', 0.05, number(0, 1, high_open=True),
      'fraction of the box side, uniform, centre and scale', RECIPE),
    F('data.mask_background', True, FLAG, 'the background of the training query crop is blacked out', RECIPE),
    F('data.min_visib_fract', 0.1, FRACTION, 'instances less visible than this make no sample', RECIPE),
    F('data.reference_selection', 'fps', one_of('fps', 'nearest'),
      "the training references: 'fps' (MixRI) | 'nearest': the views nearest the true pose (MixRI+, as "
      'retrieval finds them at test time)', RECIPE),
    F('data.augment', True, FLAG, 'GigaPose query augmentations (supp. A.8)'),
    F('data.augment_p', 0.8, FRACTION, 'chance of each augmentation'),
    F('data.augment_ranges', 'gigapose', one_of('gigapose', 'mild', 'sam6d'),
      "'gigapose' | 'mild': the factor ranges; 'sam6d': SAM-6D's stronger chain (datasets/input/augment.py)"),
    F('data.sensor_augment', False, FLAG, 'defocus, motion blur, read noise, JPEG on the query crop'),
    F('data.prefetch', 2, COUNT, 'batches the loader prepares ahead', RESUMABLE),
    F('data.max_bad_samples', 100, COUNT, 'unreadable samples skipped (and logged) before training stops', RESUMABLE),
    F('data.num_workers', 1, COUNT,
      'loader worker processes (grain; 0 = in-process); synthetic generation', RESUMABLE),
    # Embedded synthetic default (used when dataset_dir is ''):
    F('data.synthetic_objects', 200, SIZE, 'generated training objects'),
    F('data.synthetic_images', 2000, SIZE, 'rendered training scenes'),
    F('data.synthetic_val_objects', 10, SIZE, 'held-out validation objects'),
    F('data.synthetic_val_images', 50, SIZE, 'validation scenes'),
    F('data.synthetic_dir', '', TEXT, "where it is generated; '' = data/synthetic/ in the repository", RESUMABLE),
    F('data.synthetic_height', 480, SIZE, 'scene image height (MegaPose renders 640 x 480)', SCENE),
    F('data.synthetic_width', 640, SIZE, 'scene image width', SCENE),
    F('data.synthetic_objects_per_image', (3, 6), integers(1), 'objects of a scene: (fewest, most)', SCENE),
    F('data.synthetic_texture_size', 256, SIZE, 'pixels of each of the six texture tiles of an object', SCENE),
    F('data.synthetic_images_per_shard', 100, SIZE, 'scenes per tar shard', SCENE),
    # Closer to photographs (datasets/engine/scenes.py; all off here):
    F('data.synthetic_ground', 0.0, FRACTION, 'chance of a ground plane under the objects', SCENE),
    F('data.synthetic_shadows', False, FLAG,
      'shadow rays: objects shadow themselves, each other and the planes', SCENE),
    F('data.synthetic_specular', 0.0, AMOUNT, "the random light's specular intensity is uniform in [0, this]", SCENE),
    F('data.synthetic_scan_textures', False, FLAG,
      "background, ground, distractors textured with the scans' textures"),
    # Real meshes mixed into the embedded scenes ('' = generated objects only). A folder of obj/ply/glb files
    # (or one sub-folder per object); with an objects.json ([{"name", "split"}]) only its "train" objects:
    F('data.scan_dir', '', TEXT, "real meshes mixed into the scenes ('' = generated objects only)"),
    F('data.scan_units', 'm', one_of('m', 'mm'), "'m' | 'mm', the unit of the mesh files"),
    F('data.scan_fraction', 0.5, FRACTION, 'chance that a scene object is a scan rather than a generated one'),
    F('data.scan_val_objects', 6, COUNT, 'the last N scans (in name order) validate instead of training'),
    # Embedded novel-object BOP test set (embedded.ensure_bop_test_set; ids never used for training):
    F('data.synthetic_test_objects', 10, SIZE, 'novel objects of the embedded BOP test set'),
    F('data.synthetic_test_images', 50, SIZE, 'images of the embedded BOP test set'),
    F('data.synthetic_test_box_noise', 0.03, AMOUNT, 'std of detection box sides, fraction of the box (CNOS-like)'),
    F('data.synthetic_test_false_positives', 0.3, AMOUNT, 'mean spurious detections per image'),
    S('loss', 'the loss (paper 3.5)'),
    F('loss.loc_weight', 100.0, AMOUNT, 'lambda, the weight of the localisation loss'),
    F('loss.huber_delta', 0.0357, POSITIVE, '4 px at 224, on coordinates normalised to [-1, 1]'),
    F('loss.heatmap_weight', 0.0, AMOUNT, 'heatmap cross-entropy, not in the paper (docs/TRAINING.md)'),
    S('optim', 'the optimiser and its schedule (supp. A.8)'),
    F('optim.learning_rate', 1e-4, POSITIVE, 'AdamW, after warm-up', RESUMABLE),
    F('optim.b1', 0.9, number(0, 1, high_open=True), "AdamW's beta 1"),
    F('optim.b2', 0.999, number(0, 1, high_open=True), "AdamW's beta 2"),
    F('optim.weight_decay', 5e-4, AMOUNT, 'decoupled weight decay'),
    F('optim.warmup_steps', 200, COUNT, 'steps of linear warm-up from 0'),
    F('optim.schedule', 'constant', one_of('constant', 'cosine', 'linear'),
      "after warm-up: 'constant' | 'cosine' | 'linear'"),
    F('optim.grad_clip_norm', 0.0, AMOUNT, '0 disables clipping', RESUMABLE),
    S('bop_evals', 'AR on a small BOP set at every validation, into metrics.jsonl', RESUMABLE),
    F('bop_evals.dataset_dir', '', TEXT, "a BOP dataset folder; '' = no BOP evaluation during training"),
    F('bop_evals.detections', 'gt', NAME, "'gt' or a CNOS-format JSON of that dataset"),
    F('bop_evals.split', 'test', NAME, "the dataset's split folder"),
    S('distributed', 'several hosts (docs/USAGE.md)', RESUMABLE),
    F('distributed.coordinator_address', '', TEXT,
      "'host:port'; '' = read the environment or run single-process"),
    F('distributed.num_processes', 1, SIZE, 'processes of the job (with coordinator_address)'),
    F('distributed.process_id', 0, COUNT, "this process's index, < num_processes"),
    F('distributed.auto_detect', True, FLAG,
      'nothing set: jax.distributed.initialize() detects pods, SLURM, k8s'),
    S('test', 'test time: evaluation on BOP and predict (paper 4.2; docs/PROTOCOL.md)', RESUMABLE),
    F('test.num_refs', 12, SIZE, 'S at test time: 12 or 24 (the paper); 1 + retrieval_neighbours with retrieval'),
    F('test.num_points', 0, COUNT, 'N at test time; 0 = data.num_points, the training N'),
    F('test.softargmax_radius', 0.0, AMOUNT,
      'soft-argmax window at test time, cells; 0 = model.softargmax_radius'),
    F('test.tau_occ', 0.8, FRACTION, 'use points with sigmoid(occ_logit) <= tau_occ'),
    F('test.ransac_reproj_px', 8.0, POSITIVE, 'in crop pixels'),
    F('test.ransac_iters', 200, SIZE, "RANSAC's iterations"),
    F('test.min_points', 6, integer(4), 'fewer usable points than this: no pose'),
    F('test.score', 'det_x_inliers', one_of('det_x_inliers', 'det'), "'det_x_inliers' | 'det'"),
    F('test.batch_sizes', (1, 4, 16), integers(1),
      'detections are padded to one of these: nothing recompiles'),
    F('test.batch_across_images', True, FLAG,
      'detections of consecutive images share batches (False: per image)'),
    F('test.devices', 0, COUNT, 'local devices the batches are split over; 0 = all'),
    F('test.depth_check', 0.0, AMOUNT,
      "0 = off (the paper). > 0: a PnP pose whose distance is off the box's by more than a factor 1 + this "
      'is moved along its ray to it (a deviation)'),
    F('test.pose_fallback', 'none', one_of('none', 'retrieval'),
      "'none' (the paper) | 'retrieval': a PnP pose with an inlier ratio below fallback_min_inlier_ratio, "
      'or a translation off the box-implied one by more than fallback_translation_tolerance x its distance, '
      'or none, is replaced by the retrieval pose among the same references (a deviation)'),
    F('test.fallback_min_inlier_ratio', 0.3, FRACTION, 'pose_fallback: the inlier ratio below which it falls back'),
    F('test.fallback_translation_tolerance', 0.3, POSITIVE,
      'pose_fallback: the relative translation error at which it falls back'),
    F('test.box_translation', False, FLAG,
      'False (the paper) | True: a PnP pose keeps its rotation and takes the translation the detection box '
      'implies (evaluate/silhouettes.py)'),
    F('test.mask_choice', False, FLAG,
      "False (the paper) | True: the pose is the hypothesis (PnP's, or a view of test.retrieval_among at "
      "test.inplane_steps angles) whose silhouette best matches the detection's mask"),
    F('test.silhouette_refine', 0, COUNT,
      '0 (the paper) | n: with mask_choice, n rounds adjusting the chosen pose so that its silhouette '
      'matches the mask (evaluate/silhouettes.py)'),
    F('test.refiner', '', TEXT,
      "'' (Table 1: no refinement) | a refiner params file (config.refiner's network: ours, or MegaPose's "
      "converted) or a finished refiner run's folder (its refiner.msgpack): each pose then refined by render "
      'and compare (Table 5; mixri_jax/refine/)'),
    F('test.refiner_iterations', 5, COUNT, 'render-and-compare iterations of test.refiner (MegaPose: 5)'),
    F('test.pnp_refine', 'none', one_of('none', 'lm'),
      "'none' (the paper) | 'lm': Levenberg-Marquardt on RANSAC's inliers after the SQPnP refit (a "
      'deviation)'),
    F('test.pnp_threads', 0, COUNT,
      'host threads solving PnP while the devices compute; 0 = one per core'),
    F('test.cache_reference_features', False, FLAG,
      "True: encode each object's references once and keep them (memory for time); False: every detection "
      'encodes them again, as the paper'),
    F('test.reference_feature_dir', '', TEXT,
      "with the cache: also keep the features on disk here ('' = memory only)"),
    F('test.reference_selection', 'fps', one_of('fps', 'retrieval'),
      "the test references: 'fps' (MixRI) | 'retrieval': the retrieved view and its retrieval_neighbours "
      '(MixRI+)'),
    F('test.fps_per_query', False, FLAG,
      "fps: True draws the S views per detection (the paper's 'for each inference'); False: one fixed set "
      'per object'),
    F('test.method', 'network', one_of('network', 'oracle', 'retrieval'),
      "'network' | 'oracle' (ground-truth u0, O0) | 'retrieval' (baseline)"),
    F('test.bank_cache', '', TEXT, "'' = <dataset_dir>/mixri_banks"),
    F('test.retrieval_neighbours', 3, COUNT,
      'MixRI+: bank views closest (out of plane) to the retrieved one'),
    F('test.retrieval_among', 'references', one_of('references', 'bank'),
      "retrieval baseline: the S references ('references') or all bank views"),
    F('test.inplane_steps', 36, SIZE, 'retrieval baseline: in-plane angles tried (every 10 degrees)'),
    F('test.oracle_noise_px', 0.0, AMOUNT,
      'oracle: Gaussian noise (std, crop pixels) added to the true u0'),
    F('test.oracle_match_iou', 0.5, FRACTION,
      'oracle/vis: a detection takes the gt instance its box overlaps most'),
    F('test.random_init', False, FLAG,
      'no checkpoint needed: a randomly initialised network (tests, bench)'),
    F('test.vis_count', 8, COUNT, 'detections drawn with --vis'),
)


def _stride(c) -> int:
  stride = 2  # the stem's
  for s in c['model.stage_strides']:
    stride *= s
  return stride


# Rules between fields: (the fields, what must hold, the test), checked by check_values after each field's own
# rule; one is skipped where a config lacks a field it names.
CROSS_RULES = (
    (('image_size', 'model.stage_strides'), "image_size must be a multiple of the network's output stride",
     lambda c: c['image_size'] % _stride(c) == 0),
    (('model.stage_fields', 'model.stage_strides'), 'one stride per stage',
     lambda c: len(c['model.stage_fields']) == len(c['model.stage_strides'])),
    (('model.dim', 'model.num_heads'), 'model.dim must be a multiple of model.num_heads',
     lambda c: c['model.dim'] % c['model.num_heads'] == 0),
    (('refiner.input_size',), 'two sizes (H, W)', lambda c: len(c['refiner.input_size']) == 2),
    (('data.synthetic_objects_per_image',), 'two counts (fewest, most), fewest <= most',
     lambda c: len(c['data.synthetic_objects_per_image']) == 2
     and c['data.synthetic_objects_per_image'][0] <= c['data.synthetic_objects_per_image'][1]),
    (('distributed.process_id', 'distributed.num_processes'), 'process_id must be < num_processes',
     lambda c: c['distributed.process_id'] < c['distributed.num_processes']),
    (('test.reference_selection', 'test.num_refs', 'test.retrieval_neighbours'),
     "test.reference_selection='retrieval' gives 1 + test.retrieval_neighbours references: test.num_refs must "
     'be that many',
     lambda c: (c['test.reference_selection'] != 'retrieval'
                or c['test.num_refs'] == 1 + c['test.retrieval_neighbours'])),
    (('test.method', 'test.retrieval_among', 'test.reference_selection'),
     "test.method='retrieval' among the references needs test.reference_selection='fps'; retrieval with "
     "retrieved references is test.retrieval_among='bank'",
     lambda c: not (c['test.method'] == 'retrieval' and c['test.retrieval_among'] == 'references')
     or c['test.reference_selection'] == 'fps'),
    (('test.fps_per_query', 'test.reference_selection'),
     "test.fps_per_query draws FPS references per detection: it needs test.reference_selection='fps'",
     lambda c: not c['test.fps_per_query'] or c['test.reference_selection'] == 'fps'),
    (('test.silhouette_refine', 'test.mask_choice'),
     'test.silhouette_refine adjusts the pose test.mask_choice keeps; set test.mask_choice=True',
     lambda c: not c['test.silhouette_refine'] or c['test.mask_choice']),
)


def _section_of(name: str) -> str:
  return name.rpartition('.')[0]


SECTIONS = {row.prefix: row for row in TABLE if isinstance(row, Section)}
FIELDS = {row.name: dataclasses.replace(row, roles=row.roles | SECTIONS[_section_of(row.name)].roles)
          for row in TABLE if isinstance(row, Field)}
RULES = {name: field.rule for name, field in FIELDS.items()}


def with_role(role: str, section: str | None = None) -> tuple:
  """The dotted names of the fields with `role` (of `section` alone, without its prefix, where given)."""
  return tuple(name if section is None else name[len(section) + 1:] for name, field in FIELDS.items()
               if role in field.roles and (section is None or _section_of(name) == section))


RECIPE_FIELDS = with_role(RECIPE)
MODEL_HOW_COMPUTED = with_role(HOW, 'model')
MODEL_TEST_TIME = with_role(TEST_TIME, 'model')
SCENE_FIELDS = with_role(SCENE)


def may_change_on_resume(name: str) -> bool:
  """Whether a resumed run may change the field `name`: its role, or, for a field this table no longer has
  (a run recorded it before it was removed), its section's."""
  if name in FIELDS:
    return RESUMABLE in FIELDS[name].roles
  return RESUMABLE in SECTIONS.get(_section_of(name), SECTIONS['']).roles


def defaults() -> ml_collections.ConfigDict:
  """The paper's config: every field of the table at its default (configs/paper.py)."""
  config = ml_collections.ConfigDict()
  for name, field in FIELDS.items():
    *parents, leaf = name.split('.')
    node = config
    for parent in parents:
      if parent not in node:
        node[parent] = ml_collections.ConfigDict()
      node = node[parent]
    node[leaf] = field.default
  return config


def markdown() -> str:
  """The table as a page (docs/CONFIG.md): one table per section, a row per field."""
  lines = ['# Config fields', '',
           'Every field of every config (configs/*.py start from the paper\'s, `configs/paper.py`), with its '
           'default, its rule and what it does; generated from `mixri_jax/schema.py` by '
           '`python -m mixri_jax.schema > docs/CONFIG.md`. Set one with `--config.NAME=VALUE`. *recipe*: the '
           'prepared training data depend on it; *resumable*: a resumed run may change it; *how*: how the model '
           'computes, not what (trained params run under any value); *test-time*: a test-time choice for '
           'trained params; *scene*: also a flag of data/make_synthetic.py.']
  for prefix, section in SECTIONS.items():
    lines += ['', f'## {prefix or "(top level)"}', '', f'{section.doc[0].upper()}{section.doc[1:]}.', '',
              '| field | default | rule | roles | what it does |', '|---|---|---|---|---|']
    for name, field in FIELDS.items():
      if _section_of(name) == prefix:
        roles = ', '.join(sorted(field.roles))
        lines.append(f'| `{name}` | `{field.default!r}` | {field.rule[0]} | {roles} | '
                     f'{field.doc.replace("|", "/")} |')
  lines += ['', '## Rules between fields', '']
  lines += [f'- {", ".join(f"`{name}`" for name in names)}: {what}' for names, what, _ in CROSS_RULES]
  return '\n'.join(lines) + '\n'


if __name__ == '__main__':
  print(markdown(), end='')

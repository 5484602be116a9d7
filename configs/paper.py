"""The paper's configuration (MixRI, ICCV 2025; docs/PROTOCOL.md): every other config starts from this one.

Usage: python train.py --config configs/paper.py --workdir runs/paper [--config.model.dim=128 ...]
"""
import ml_collections


def get_config(arg=None):
  del arg
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.image_size = 224          # query crop and reference side (H = W)
  c.num_refs = 12             # S at training time
  c.num_points = 240          # N sampled object points

  # --- Network (paper 3.3-3.4; docs/model.md) ---
  c.model = ml_collections.ConfigDict()
  c.model.dim = 256                       # D
  c.model.rotations = 8                   # C_n of the encoder: 8, 4 (exact, rot90) or 0 (no equivariance)
  c.model.stem_fields = 8                 # regular fields (each of size n) after the 6x6 stride-2 lifting conv
  c.model.stage_fields = (16, 24, 32)     # fields per residual stage
  c.model.stage_strides = (2, 2, 1)       # per stage; with the stem's 2 the output stride is 8
  c.model.blocks_per_stage = 1
  c.model.num_heads = 8
  c.model.mlp_ratio = 4
  c.model.mixer_iters = 4                 # n0
  c.model.sap_iters = 2                   # n1
  c.model.saf_iters = 2                   # n2
  c.model.marq_iters = 2                  # n3
  c.model.use_sap = True
  c.model.query_position_encoding = True  # the sine encoding added to the query's feature cells too (ablation)
  c.model.use_saf = True
  c.model.use_marq = True
  c.model.head_channels = 16              # channels of the Conv3D backbone over the cost volume
  c.model.head_layers = 2
  c.model.point_kernel = 1                # Conv3D kernel along the point axis: (point_kernel, 3, 3)
  c.model.softargmax_temperature = 20.0   # TAPIR-style spatial soft-argmax
  c.model.softargmax_radius = 5.0         # cells around the hard argmax
  c.model.dtype = 'float32'               # compute dtype ('bfloat16' on accelerators)
  c.model.kernels = 'auto'                # 'auto' | 'xla' | 'cpu': platform kernels (docs/model.md); auto = cpu on CPU
  c.model.attention = 'auto'              # 'auto' | 'xla' | 'cudnn' (GPU, bf16/f16, explicit only); auto = the kernels' own
  c.model.iterations = 'unroll'           # 'unroll' | 'scan' the mixer's n0 x n_i iterations (docs/model.md)
  c.model.remat = False                   # recompute block activations in the backward pass (large batches)

  # --- The refiner of Table 5: MegaPose's RGB refiner (mixri_jax/refine/, docs/model.md "Refiner") ---
  c.refiner = ml_collections.ConfigDict()
  c.refiner.blocks = (3, 4, 6, 3)         # BasicBlocks per stage of the ResNet trunk: ResNet-34
  c.refiner.width = 64                    # channels of the first stage; stage i has width * 2^i
  c.refiner.num_views = 4                 # K renderings at the pose estimate (MegaPose: TCO + 3 front views)
  c.refiner.normals = True                # surface normals rendered beside each view's RGB
  c.refiner.input_size = (240, 320)       # (H, W) of the observed crop and the renderings, pixels

  # Training the refiner (python train_refiner.py; MegaPose's recipe, mixri_jax/train/refiner.py):
  c.refiner_train = ml_collections.ConfigDict()
  c.refiner_train.dataset_dir = ''        # a MegaPose-GSO folder; '' = the embedded synthetic training scenes
  c.refiner_train.init_params = ''        # a refiner params file to start from ('' = fresh from c.seed)
  c.refiner_train.steps = 200000
  c.refiner_train.batch_size = 32
  c.refiner_train.learning_rate = 3e-4    # Adam, linear warm-up then cosine decay
  c.refiner_train.warmup_steps = 2000
  c.refiner_train.grad_clip_norm = 1.0
  c.refiner_train.rotation_std_deg = 15.0          # the initial pose: each Euler angle ~ N(0, this)
  c.refiner_train.translation_std_m = (0.01, 0.01, 0.05)  # and its translation offset ~ N(0, this) per axis
  c.refiner_train.iterations = 3          # unrolled iterations per step, grown from 1 over iterations_warmup
  c.refiner_train.iterations_warmup = 20000
  c.refiner_train.min_visib_fract = 0.1
  c.refiner_train.checkpoint_every = 1000
  c.refiner_train.keep_checkpoints = 3

  # --- Correspondences and crops (paper 3.2; docs/PROTOCOL.md) ---
  c.data = ml_collections.ConfigDict()
  c.data.dataset_dir = ''                 # prepared shards; '' = the embedded synthetic default
  c.data.occlusion_tau = 0.004            # tau, metres
  c.data.erode_iterations = 3
  c.data.crop_scale = 1.0
  c.data.box_jitter = 0.05                # fraction of the box side, uniform, centre and scale
  c.data.mask_background = True
  c.data.min_visib_fract = 0.1
  c.data.references = 'fps'               # training references: 'fps' (MixRI) | 'nearest' (MixRI+, as retrieved)
  c.data.augment = True                   # GigaPose query augmentations (supp. A.8)
  c.data.augment_p = 0.8
  c.data.augment_ranges = 'gigapose'      # 'gigapose' | 'mild': the factor ranges; 'sam6d': SAM-6D's stronger chain
                                          # (datasets/input/augment.py)
  c.data.sensor_augment = False           # defocus, motion blur, read noise, JPEG on the query crop
  c.data.prefetch = 2
  c.data.max_bad_samples = 100
  c.data.num_workers = 1                  # loader worker processes (grain; 0 = in-process); synthetic generation
  # Embedded synthetic default (used when dataset_dir is ''):
  c.data.synthetic_objects = 200
  c.data.synthetic_images = 2000
  c.data.synthetic_val_objects = 10
  c.data.synthetic_val_images = 50
  c.data.synthetic_dir = ''               # where it is generated; '' = data/synthetic/ in the repository
  c.data.synthetic_height = 480           # scene images (MegaPose renders 640 x 480)
  c.data.synthetic_width = 640
  c.data.synthetic_objects_per_image = (3, 6)
  c.data.synthetic_texture_size = 256     # pixels of each of the six texture tiles of an object
  c.data.synthetic_images_per_shard = 100
  # Closer to photographs (datasets/engine/scenes.py; all off here):
  c.data.synthetic_ground = 0.0           # chance of a ground plane under the objects
  c.data.synthetic_shadows = False        # shadow rays: objects shadow themselves, each other and the planes
  c.data.synthetic_specular = 0.0         # the random light's specular intensity is uniform in [0, this]
  c.data.synthetic_scan_textures = False  # background, ground, distractors textured with the scans' textures
  # Real meshes mixed into the embedded scenes ('' = generated objects only). A folder of obj/ply/glb files
  # (or one sub-folder per object); with an objects.json ([{"name", "split"}]) only its "train" objects:
  c.data.scan_dir = ''
  c.data.scan_units = 'm'                 # 'm' | 'mm', the unit of the mesh files
  c.data.scan_fraction = 0.5              # chance that a scene object is a scan rather than a generated one
  c.data.scan_val_objects = 6             # the last N scans (in name order) validate instead of training
  # Embedded novel-object BOP test set (embedded.ensure_bop_test_set; ids never used for training):
  c.data.synthetic_test_objects = 10
  c.data.synthetic_test_images = 50
  c.data.synthetic_test_box_noise = 0.03  # std of detection box sides, fraction of the box (CNOS-like)
  c.data.synthetic_test_false_positives = 0.3  # mean spurious detections per image

  # --- Loss (paper 3.5) ---
  c.loss = ml_collections.ConfigDict()
  c.loss.loc_weight = 100.0               # lambda
  c.loss.huber_delta = 0.0357             # 4 px at 224, on coordinates normalised to [-1, 1]
  c.loss.heatmap_weight = 0.0             # heatmap cross-entropy, not in the paper (docs/TRAINING.md)

  # --- Optimiser and schedule (supp. A.8) ---
  c.optim = ml_collections.ConfigDict()
  c.optim.learning_rate = 1e-4
  c.optim.b1 = 0.9
  c.optim.b2 = 0.999
  c.optim.weight_decay = 5e-4
  c.optim.warmup_steps = 200
  c.optim.schedule = 'constant'           # after warm-up: 'constant' | 'cosine' | 'linear'
  c.optim.grad_clip_norm = 0.0            # 0 disables clipping

  c.init_params = ''                      # a params file (mixri_jax.pretrained) a new run starts from: a fine-tune
  c.batch_size = 32                       # global batch: 8 per device on the paper's 4 GPUs
  c.total_steps = 600_000
  c.train_minutes = 0.0                   # > 0: stop (and save) after this much training; rerun to continue
  c.stop_at_step = 0                      # > 0: stop (and save) at this step, the schedule still total_steps'
  c.deterministic_gpu = False             # XLA's deterministic GPU reductions: bitwise resume on GPUs (slower)
  c.log_every = 100
  c.tensorboard = False                   # also TensorBoard events in the workdir (needs tensorboardX)
  c.checkpoint_every = 5000
  c.keep_checkpoints = 3
  c.validate_every = 5000                 # validation: the loss on held-out synthetic objects
  c.validation_batches = 4                # ... over this many batches, the same ones at every validation
  c.bop_evals = ml_collections.ConfigDict()  # AR on a small BOP set at every validation, into metrics.jsonl
  c.bop_evals.dataset_dir = ''            # a BOP dataset folder; '' = no BOP evaluation during training
  c.bop_evals.detections = 'gt'           # 'gt' or a CNOS-format JSON of that dataset
  c.bop_evals.split = 'test'

  # --- Distributed set-up (README: several hosts) ---
  c.distributed = ml_collections.ConfigDict()
  c.distributed.coordinator_address = ''  # 'host:port'; '' = read the environment or run single-process
  c.distributed.num_processes = 1
  c.distributed.process_id = 0
  c.distributed.auto_detect = True        # nothing set: jax.distributed.initialize() detects pods, SLURM, k8s

  # --- Test time: evaluation on BOP (paper 4.2; docs/PROTOCOL.md) ---
  c.test = ml_collections.ConfigDict()
  c.test.num_refs = 12                    # S at test time: 12 or 24
  c.test.num_points = 0                   # N at test time; 0 = num_points, the training N
  c.test.softargmax_radius = 0.0          # soft-argmax window at test time, cells; 0 = model.softargmax_radius
  c.test.tau_occ = 0.8                    # use points with sigmoid(occ_logit) <= tau_occ
  c.test.ransac_reproj_px = 8.0           # in crop pixels
  c.test.ransac_iters = 200
  c.test.min_points = 6
  c.test.score = 'det_x_inliers'          # 'det_x_inliers' | 'det'
  c.test.batch_sizes = (1, 4, 16)         # detections are padded to one of these: nothing recompiles
  c.test.batch_across_images = True       # detections of consecutive images share batches (False: per image)
  c.test.devices = 0                      # local devices the batches are split over; 0 = all
  c.test.depth_check = 0.0                # 0 = off (the paper). > 0: a PnP pose whose distance is off the box's by
                                          # more than a factor 1 + this is moved along its ray to it (a deviation)
  c.test.pose_fallback = 'none'           # 'none' (the paper) | 'retrieval': a PnP pose with an inlier ratio below
                                          # fallback_min_inlier_ratio, or a translation off the box-implied one by
                                          # more than fallback_translation_tolerance x its distance, or none, is
                                          # replaced by the retrieval pose among the same references (a deviation)
  c.test.fallback_min_inlier_ratio = 0.3
  c.test.fallback_translation_tolerance = 0.3
  c.test.box_translation = False          # False (the paper) | True: a PnP pose keeps its rotation and takes the
                                          # translation the detection box implies (evaluate/silhouettes.py)
  c.test.mask_choice = False              # False (the paper) | True: the pose is the hypothesis (PnP's, or a view of
                                          # test.retrieval_among at test.inplane_steps angles) whose silhouette best
                                          # matches the detection's mask
  c.test.silhouette_refine = 0            # 0 (the paper) | n: with mask_choice, n rounds adjusting the chosen pose
                                          # so that its silhouette matches the mask (evaluate/silhouettes.py)
  c.test.refiner = ''                     # '' (Table 1: no refinement) | a refiner params file (config.refiner's
                                          # network: ours, or MegaPose's converted): each pose then refined by
                                          # render and compare (Table 5; mixri_jax/refine/)
  c.test.refiner_iterations = 5           # render-and-compare iterations of test.refiner (MegaPose: 5)
  c.test.pnp_refine = 'none'              # 'none' (the paper) | 'lm': Levenberg-Marquardt on RANSAC's inliers
                                          # after the SQPnP refit (a deviation)
  c.test.pnp_threads = 0                  # host threads solving PnP while the devices compute; 0 = one per core
  c.test.cache_reference_features = False # True: encode each object's references once and keep them (memory
                                          # for time); False: every detection encodes them again, as the paper
  c.test.reference_feature_dir = ''       # with the cache: also keep the features on disk here ('' = memory only)
  c.test.references = 'fps'               # 'fps' (MixRI) | 'retrieval' (MixRI+, 4 refs)
  c.test.fps_per_query = False            # fps: True draws the S views per detection (the paper's "for each
                                          # inference"); False: one fixed set per object
  c.test.method = 'network'             # 'network' | 'oracle' (ground-truth u0, O0) | 'retrieval' (baseline)
  c.test.bank_cache = ''                  # '' = <dataset_dir>/mixri_banks
  c.test.retrieval_neighbours = 3         # MixRI+: bank views closest (out of plane) to the retrieved one
  c.test.retrieval_among = 'references'   # retrieval baseline: the S references ('references') or all bank views
  c.test.inplane_steps = 36               # retrieval baseline: in-plane angles tried (every 10 degrees)
  c.test.oracle_noise_px = 0.0            # oracle: Gaussian noise (std, crop pixels) added to the true u0
  c.test.oracle_match_iou = 0.5           # oracle/vis: a detection takes the gt instance its box overlaps most
  c.test.random_init = False              # no checkpoint needed: a randomly initialised network (tests, bench)
  c.test.vis_count = 8                    # detections drawn with --vis
  return c

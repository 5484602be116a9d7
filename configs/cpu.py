"""A recipe that learns on a 2-core CPU in about an hour: the paper's code path at a smaller scale."""
from configs import paper


def get_config(arg=None):
  c = paper.get_config(arg)
  c.image_size = 112
  c.data.num_refs = 8
  c.data.num_points = 120
  c.model.dim = 64
  c.model.rotations = 4
  c.model.stem_fields = 4
  c.model.stage_fields = (8, 8, 12)
  c.model.num_heads = 4
  c.model.mixer_iters = 2
  c.model.sap_iters = 1
  c.model.saf_iters = 1
  c.model.marq_iters = 1
  c.model.head_channels = 8
  c.model.softargmax_radius = 2.0        # a 3 x 3 window: 5 cells span most of the 14 x 14 map (docs/RESULTS.md)
  c.data.synthetic_objects = 60
  c.data.synthetic_images = 600
  c.data.synthetic_height = 240
  c.data.synthetic_width = 320
  c.data.synthetic_texture_size = 128
  c.data.synthetic_images_per_shard = 50
  c.data.num_workers = 2
  c.refiner.blocks = (1, 1, 1, 1)         # the refiner trained here (configs/refiner_cpu.py): a ResNet-10 of
  c.refiner.width = 16                    # width 16 on one view (the pose; its normals beside its colour) at
  c.refiner.num_views = 1                 # 96 x 128: renders and steps a 2-core CPU affords
  c.refiner.input_size = (96, 128)
  c.data.augment = False                 # the test images come from the same renderer; see docs/TRAINING.md
  c.loss.heatmap_weight = 1.0             # dense supervision of the heatmap, which a short schedule needs
  c.optim.learning_rate = 5e-4
  c.optim.warmup_steps = 200
  c.optim.schedule = 'cosine'
  c.optim.grad_clip_norm = 1.0
  c.batch_size = 4                        # more, smaller updates learn more in the hour (docs/RESULTS.md)
  c.total_steps = 4800
  c.log_every = 25
  c.checkpoint_every = 200
  c.keep_checkpoints = 24                 # all of them: the learning curve and the Table 4 budgets use them
  c.validate_every = 200
  c.test.num_refs = 8
  c.test.num_points = 480                 # N at test time, chosen on the development sets (docs/RESULTS.md); train: 120
  c.test.ransac_reproj_px = 16.0          # chosen on a held-out BOP set of other objects (bench/accuracy/tune_cpu.sh)
  c.test.ransac_iters = 1000              # chosen on the development sets (docs/RESULTS.md); configs/paper.py: 200
  # Deviations from the paper, chosen on LM-O's photographs and kept for not losing on the scans and the
  # generated objects (docs/RESULTS.md, "Real photographs with the benchmark's boxes"): the pose whose silhouette
  # best matches the detection's mask, then 5 rounds fitting its silhouette to the mask.
  c.test.mask_choice = True
  c.test.silhouette_refine = 5
  return c

"""Runs every code path of the paper's configuration in seconds on a CPU: the tests use it."""
from configs import paper


def get_config(arg=None):
  c = paper.get_config(arg)
  c.image_size = 64
  c.data.num_refs = 4
  c.data.num_points = 32
  c.model.dim = 32
  c.model.rotations = 4
  c.model.stem_fields = 2
  c.model.stage_fields = (2, 4, 4)
  c.model.num_heads = 2
  c.model.mlp_ratio = 2
  c.model.mixer_iters = 1
  c.model.sap_iters = 1
  c.model.saf_iters = 1
  c.model.marq_iters = 1
  c.model.head_channels = 4
  c.model.head_layers = 1
  c.refiner.blocks = (1, 1, 1, 1)
  c.refiner.width = 8
  c.refiner.input_size = (48, 64)
  c.data.synthetic_objects = 6
  c.data.synthetic_images = 6
  c.data.synthetic_val_objects = 2
  c.data.synthetic_val_images = 2
  c.data.synthetic_height = 120
  c.data.synthetic_width = 160
  c.data.synthetic_objects_per_image = (2, 4)
  c.data.synthetic_texture_size = 32
  c.data.synthetic_images_per_shard = 3
  c.data.synthetic_test_objects = 2
  c.data.synthetic_test_images = 3
  c.data.prefetch = 1
  c.optim.warmup_steps = 2
  c.optim.learning_rate = 1e-3
  c.batch_size = 4
  c.total_steps = 6
  c.log_every = 1
  c.checkpoint_every = 3
  c.validate_every = 3
  c.validation_batches = 1
  c.test.num_refs = 4
  c.test.batch_sizes = (1, 4)
  return c

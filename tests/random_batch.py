"""Random but valid batches in the loader's layout (docs/DESIGN.md), for model and loss tests."""
import numpy as np


def random_batch(config, batch_size=2, seed=0, occluded_fraction=0.3):
  """A batch of `batch_size` samples at config's image_size, num_refs and num_points.

  The query is a copy of the first reference with its correspondences, so the batch can be fitted.
  Pixels lie inside the image; about `occluded_fraction` of the flags are 1, and some occluded query
  points sit outside the crop at (-1, -1), as the correspondence module writes them.
  """
  rng = np.random.default_rng(seed)
  size, refs, points = config.image_size, config.num_refs, config.num_points
  ref_images = rng.integers(0, 256, (batch_size, refs, size, size, 3), dtype=np.uint8)
  ref_uv = rng.uniform(0, size - 1, (batch_size, refs, points, 2)).astype(np.float32)
  ref_occ = (rng.uniform(size=(batch_size, refs, points)) < occluded_fraction).astype(np.float32)
  query_uv, query_occ = ref_uv[:, 0].copy(), ref_occ[:, 0].copy()
  outside = (query_occ > 0) & (rng.uniform(size=query_occ.shape) < 0.5)
  query_uv[outside] = -1.0
  focal = 2.0 * size
  K = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]], np.float32)
  pose = np.eye(4, dtype=np.float32)
  pose[2, 3] = 0.5
  return {
      'query': ref_images[:, 0].copy(),
      'refs': ref_images,
      'ref_uv': ref_uv,
      'ref_occ': ref_occ,
      'query_uv': query_uv,
      'query_occ': query_occ,
      'points': rng.uniform(-0.05, 0.05, (batch_size, points, 3)).astype(np.float32),
      'K_crop': np.broadcast_to(K, (batch_size, 3, 3)).copy(),
      'T_m2c': np.broadcast_to(pose, (batch_size, 4, 4)).copy(),
  }

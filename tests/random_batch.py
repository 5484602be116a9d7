"""Random but valid batches in the loader's layout (docs/DESIGN.md), for model and loss tests."""
import numpy as np


def random_batch(config, batch_size=2, seed=0, occluded_fraction=0.3):
  """A batch of `batch_size` samples at config's image_size, num_refs and num_points.

  Every image (query and references) is a crop of one random texture at its own offset, so point k, one
  texture location, appears at consistent pixels u_{i,k} in every view and the batch can be fitted. Points
  that leave a crop, and about `occluded_fraction` of the others, are flagged occluded; occluded query
  points outside the crop sit at (-1, -1), as the correspondence module writes them.
  """
  rng = np.random.default_rng(seed)
  size, refs, points = config.image_size, config.data.num_refs, config.data.num_points
  margin = size // 4
  textures = rng.integers(0, 256, (batch_size, size + margin, size + margin, 3), dtype=np.uint8)
  offsets = rng.integers(0, margin + 1, (batch_size, refs + 1, 2))                    # (x, y) per view
  texture_points = rng.uniform(0, size + margin - 1, (batch_size, 1, points, 2))
  uv = (texture_points - offsets[:, :, None, :]).astype(np.float32)                   # [B, S+1, N, 2]
  inside = np.all((uv >= 0) & (uv <= size - 1), axis=-1)
  occ = (~inside | (rng.uniform(size=inside.shape) < occluded_fraction)).astype(np.float32)
  views = np.stack([np.stack([textures[b, y:y + size, x:x + size] for x, y in offsets[b]])
                    for b in range(batch_size)])                                       # [B, S+1, H, W, 3]
  query_uv = np.where(inside[:, 0, :, None], uv[:, 0], -1.0).astype(np.float32)
  focal = 2.0 * size
  K = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]], np.float32)
  pose = np.eye(4, dtype=np.float32)
  pose[2, 3] = 0.5
  return {
      'query': views[:, 0],
      'refs': views[:, 1:],
      'ref_uv': uv[:, 1:],
      'ref_occ': occ[:, 1:],
      'query_uv': query_uv,
      'query_occ': occ[:, 0],
      'points': rng.uniform(-0.05, 0.05, (batch_size, points, 3)).astype(np.float32),
      'K_crop': np.broadcast_to(K, (batch_size, 3, 3)).copy(),
      'T_m2c': np.broadcast_to(pose, (batch_size, 4, 4)).copy(),
  }

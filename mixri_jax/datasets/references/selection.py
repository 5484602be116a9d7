"""Which S views of a bank are an object's references (supp. A.2; docs/PROTOCOL.md): MixRI's farthest point
sampling on the out-of-plane distance, MixRI+'s retrieved view and its nearest neighbours, and for training the
references MixRI+ would pick (`nearest_views`). Each takes the views' poses T_m2c [V, 4, 4] (a RefBank's, or a
bank's views file's) and returns bank indices.
"""
import numpy as np

from mixri_jax.geometry.icosphere import farthest_point_sampling
from mixri_jax.geometry.rotations import out_of_plane_distance


def neighbour_views(T_m2c: np.ndarray, anchor: int, neighbours: int) -> np.ndarray:
  """MixRI+'s references: view `anchor` and the `neighbours` views closest to it in out-of-plane distance.

  T_m2c: [V, 4, 4] poses of the candidate views. Returns [1 + neighbours] int64 indices, the anchor first.
  """
  R = np.asarray(T_m2c, np.float64)[:, :3, :3]
  distance = out_of_plane_distance(R[anchor][None], R)
  distance[anchor] = -1.0  # the anchor itself comes first even where another view ties at distance 0
  return np.argsort(distance, kind='stable')[:1 + neighbours].astype(np.int64)


def nearest_views(T_m2c: np.ndarray, R_query: np.ndarray, num_views: int, rng: np.random.Generator,
                  candidates: int = 3) -> np.ndarray:
  """References chosen as MixRI+ chooses them at test time, for training: an anchor drawn among the
  `candidates` views closest out of plane to the query's rotation R_query [3, 3] (retrieval finds a close view,
  not always the closest), then its num_views - 1 nearest neighbours (`neighbour_views`). Returns [S] int64."""
  R = np.asarray(T_m2c, np.float64)[:, :3, :3]
  distance = out_of_plane_distance(np.asarray(R_query, np.float64)[None], R)
  anchor = int(np.argsort(distance, kind='stable')[int(rng.integers(candidates))])
  return neighbour_views(T_m2c, anchor, num_views - 1)


def select_views(T_m2c: np.ndarray, num_views: int, rng: np.random.Generator) -> np.ndarray:
  """S views by farthest point sampling on the out-of-plane distance, from a random first view.

  T_m2c: [V, 4, 4] poses of the candidate views; rng: seeded per inference. Returns indices [S] int64. A
  ValueError where the bank has fewer than `num_views` views (before the V x V distances are computed).
  """
  if num_views > len(T_m2c):
    raise ValueError(f'num_refs={num_views}: the bank has only {len(T_m2c)} views')
  R = np.asarray(T_m2c, dtype=np.float64)[:, :3, :3]
  distances = out_of_plane_distance(R[:, None], R[None, :])
  return farthest_point_sampling(distances, num_views, rng)

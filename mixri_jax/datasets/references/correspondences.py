"""The S references of one object with their correspondences (p_k, u_{i,k}, O_{i,k}; paper 3.2): computed at
test time once per object (MixRI) or once per retrieved view (MixRI+), from the views of its bank.
"""
import dataclasses

import numpy as np

from mixri_jax import correspond
from mixri_jax.datasets.references.bank import RefBank


@dataclasses.dataclass(frozen=True)
class References:
  """The S references of one object and their correspondences.

  views: [S] int64 bank indices; rgb: [S, R, R, 3] uint8 (I_1..I_S); uv: [S, N, 2] float32 reference pixels;
  occ: [S, N] float32 (1 = occluded); points: [N, 3] float32 p_k, object frame, metres.
  """
  views: np.ndarray
  rgb: np.ndarray
  uv: np.ndarray
  occ: np.ndarray
  points: np.ndarray


def correspond_views(bank: RefBank, views: np.ndarray, num_points: int, rng: np.random.Generator,
                     tau: float, erode_iterations: int) -> References:
  """The references `views` ([S] bank indices) with N = num_points correspondences sampled on them (paper 3.2).

  tau: occlusion threshold in metres; erode_iterations: of the mask erosion before sampling.
  """
  chosen = bank.take(views)
  points, uv, occ = correspond.reference_correspondences(chosen.depth, chosen.mask, chosen.K, chosen.T_m2c,
                                                         num_points, rng, tau, erode_iterations)
  return References(views=np.asarray(views, np.int64), rgb=chosen.rgb, uv=uv, occ=occ, points=points)

"""Reference images (supp. A.2; docs/PROTOCOL.md): a bank of 162 rendered views per object, stored in one file.

Each view looks at the centre of the object's bounding sphere from a vertex of the icosphere, with no in-plane
roll, at `distance_factor` sphere radii, and with the focal length that makes the sphere's silhouette touch
the image's edges: no crop is needed, and a point of the object always projects inside the image.

For deployment the S views can be rendered without a bank:
  directions = icosphere(2)[0]
  chosen = references.select_views(view_cameras(mesh, directions)[1], S, rng)
  refs = render_views(mesh, directions[chosen])
"""
import dataclasses
import os
import zipfile

import numpy as np

from mixri_jax.files import atomic_write
from mixri_jax.geometry.icosphere import icosphere
from mixri_jax.geometry.rotations import look_at
from mixri_jax.mesh import Mesh
from mixri_jax.render import Light, render_scene

_FIELDS = ('rgb', 'depth', 'mask', 'K', 'T_m2c')
_DEPTH_LEVELS = 65535  # uint16; 0 stays background


@dataclasses.dataclass(frozen=True)
class RefBank:
  """V reference views of one object, R x R pixels.

  rgb: [V, R, R, 3] uint8 (0 outside the mask); depth: [V, R, R] float32 z in metres (0 background);
  mask: [V, R, R] bool; K: [V, 3, 3] float32; T_m2c: [V, 4, 4] float32.
  """
  rgb: np.ndarray
  depth: np.ndarray
  mask: np.ndarray
  K: np.ndarray
  T_m2c: np.ndarray

  def __len__(self) -> int:
    return len(self.rgb)

  def take(self, indices) -> 'RefBank':
    """The views at `indices` ([S] int), in that order."""
    return RefBank(*(getattr(self, name)[np.asarray(indices)] for name in _FIELDS))

  def save(self, path: str) -> None:
    """Writes the bank to `path` (.npz) atomically (files.atomic_write).

    Depth is stored as uint16 in steps of (largest depth / 65535) -- micrometres for a table-top object, far
    below tau = 4 mm -- and the mask as packed bits. Deflate level 1: the zeros of the background are most of
    what compresses, and higher levels buy little size for much more time (docs/BENCHMARKS.md, rendering).
    """
    depth_step = max(float(self.depth.max()), 1e-6) / _DEPTH_LEVELS
    arrays = {
        'rgb': self.rgb,
        'depth': np.round(self.depth / depth_step).astype(np.uint16),
        'depth_step': np.float64(depth_step),
        'mask': np.packbits(self.mask.reshape(-1)),
        'mask_shape': np.array(self.mask.shape, dtype=np.int64),
        'K': self.K.astype(np.float32),
        'T_m2c': self.T_m2c.astype(np.float32),
    }
    def write(file):
      with zipfile.ZipFile(file, 'w', zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, array in arrays.items():
          with archive.open(name + '.npy', 'w', force_zip64=True) as member:
            np.lib.format.write_array(member, np.asarray(array), allow_pickle=False)
    atomic_write(path, write)

  @classmethod
  def load(cls, path: str) -> 'RefBank':
    """Reads a bank written by `save`; a missing or damaged file is a one-line error naming it."""
    if not os.path.isfile(path):
      raise FileNotFoundError(f'{path}: no such reference bank')
    try:
      with np.load(path, allow_pickle=False) as data:
        mask = np.unpackbits(data['mask'], count=int(np.prod(data['mask_shape']))).reshape(data['mask_shape'])
        return cls(rgb=data['rgb'], depth=(data['depth'] * data['depth_step']).astype(np.float32),
                   mask=mask.astype(bool), K=data['K'], T_m2c=data['T_m2c'])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
      raise ValueError(f'{path}: unreadable reference bank ({type(error).__name__}: {error})') from error


def view_cameras(mesh: Mesh, directions: np.ndarray, size: int = 224, distance_factor: float = 5.0):
  """Cameras of reference views: on unit `directions` [V, 3] (object frame, from the centre to the camera) at
  distance_factor bounding radii from the bounding sphere's centre, looking at it.

  The focal length puts the sphere's silhouette (half-angle asin(1 / distance_factor)) on the image edges,
  size / 2 pixels from the principal point ((size - 1) / 2, (size - 1) / 2). The default 5 gives a focal of
  about 550 px at 224, close to the cameras of the BOP datasets. Returns K [V, 3, 3], T_m2c [V, 4, 4] float64.
  """
  if distance_factor <= 1:
    raise ValueError(f'view_cameras: distance_factor={distance_factor} puts the camera inside the bounding sphere')
  centre, radius = mesh.centre, mesh.radius
  focal = size / 2 * np.sqrt(distance_factor ** 2 - 1)
  K = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]])
  T_m2c = np.stack([look_at(centre + distance_factor * radius * d, centre) for d in np.asarray(directions)])
  return np.broadcast_to(K, (len(T_m2c), 3, 3)).copy(), T_m2c


def render_views(mesh: Mesh, directions: np.ndarray, size: int = 224, distance_factor: float = 5.0,
                 light: Light | None = None) -> RefBank:
  """Renders the reference views from unit `directions` [V, 3] (see `view_cameras`). Returns a `RefBank`."""
  K, T_m2c = view_cameras(mesh, directions, size, distance_factor)
  views = [render_scene([mesh], T[None], k, size, size, light=light) for k, T in zip(K, T_m2c)]
  return RefBank(rgb=np.stack([v.rgb for v in views]), depth=np.stack([v.depth for v in views]),
                 mask=np.stack([v.instance == 0 for v in views]), K=K.astype(np.float32),
                 T_m2c=T_m2c.astype(np.float32))


def render_bank(mesh: Mesh, size: int = 224, subdivisions: int = 2, distance_factor: float = 5.0,
                light: Light | None = None) -> RefBank:
  """The reference bank: one view per icosphere vertex (162 for subdivisions=2, in icosphere order)."""
  return render_views(mesh, icosphere(subdivisions)[0], size, distance_factor, light)

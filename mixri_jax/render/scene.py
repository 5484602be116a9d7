"""Rendering one object or a scene of several: rgb, exact z-depth and instance masks by ray casting (SPEC 11).

One camera ray per pixel centre (the pixel convention of geometry/camera.py), scaled to z = 1 so that the ray
parameter of a hit is its depth. Each object is intersected in its own frame (its BVH is built once per mesh
and reused for every pose) and only over the pixels its bounding box can cover; a z-buffer over the objects
gives the mutual occlusions.
"""
import dataclasses
import functools

import numpy as np

from mixri_jax.geometry.camera import pixel_centres, pixel_rays, project
from mixri_jax.geometry.rotations import transform_points
from mixri_jax.mesh import Mesh
from mixri_jax.render.raycast import BACKENDS
from mixri_jax.render.shading import Light, albedo, lambert


@dataclasses.dataclass(frozen=True)
class Render:
  """rgb [H, W, 3] uint8; depth [H, W] float32 metres (z, 0 = background); instance [H, W] int32 (index into
  the rendered meshes, -1 = background)."""
  rgb: np.ndarray
  depth: np.ndarray
  instance: np.ndarray


@functools.lru_cache(maxsize=16)
def _camera_rays(K_bytes: bytes, height: int, width: int) -> np.ndarray:
  """Camera-frame rays of every pixel centre, z = 1: [H, W, 3] float32 (cached: banks reuse one camera)."""
  K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
  rays = pixel_rays(pixel_centres(height, width), K).astype(np.float32)
  rays.setflags(write=False)
  return rays


def _face_normals(mesh: Mesh) -> np.ndarray:
  """Unit normals [F, 3] float32 of the faces, object frame (zero for degenerate faces)."""
  corners = mesh.vertices[mesh.faces]
  normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
  length = np.linalg.norm(normals, axis=1, keepdims=True)
  return (normals / np.where(length > 0, length, 1)).astype(np.float32)


def _pixel_window(mesh: Mesh, T_m2c: np.ndarray, K: np.ndarray, height: int, width: int):
  """Rows and columns (slices) that can see the object: the projected bounding box, or the whole image when
  a box corner is not in front of the camera (the projection of a box is only bounded when it is)."""
  low, high = mesh.vertices.min(axis=0).astype(np.float64), mesh.vertices.max(axis=0).astype(np.float64)
  corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
  corners = transform_points(T_m2c, corners)
  if np.any(corners[:, 2] <= 1e-9):
    return slice(0, height), slice(0, width)
  uv = project(corners, K)
  # Pixels whose centre lies inside [min, max]; one pixel of margin guards the rounding.
  c0, r0 = np.floor(uv.min(axis=0)).astype(int) - 1
  c1, r1 = np.ceil(uv.max(axis=0)).astype(int) + 2
  return slice(max(r0, 0), max(min(r1, height), 0)), slice(max(c0, 0), max(min(c1, width), 0))


def render_scene(meshes, poses, K, height: int, width: int, light: Light | None = None,
                 backend: str = 'embree', background: np.ndarray | None = None) -> Render:
  """Renders meshes under their poses with one pinhole camera.

  meshes: sequence of M `Mesh` (the same object may appear twice); poses: [M, 4, 4] T_m2c (metres);
  K: [3, 3] pixels; light: `Light` (default: headlight, half ambient); backend: 'embree' (float32, fast) or
  'reference' (brute force in float64, slow: for tests); background: [H, W, 3] uint8 behind the objects
  (default black).
  Returns `Render`. Faces are shaded flat (face normals turned towards the camera, so open meshes render from
  both sides).
  """
  cast = BACKENDS[backend]
  light = light or Light()
  K = np.asarray(K, dtype=np.float64)
  poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
  if len(poses) != len(meshes):
    raise ValueError(f'render_scene: {len(meshes)} meshes but {len(poses)} poses')
  rays = _camera_rays(K.tobytes(), height, width)
  depth = np.full((height, width), np.inf, dtype=np.float64 if backend == 'reference' else np.float32)
  instance = np.full((height, width), -1, dtype=np.int32)
  face = np.full((height, width), -1, dtype=np.int64)
  barycentric = np.zeros((height, width, 2), dtype=depth.dtype)
  for index, (mesh, T_m2c) in enumerate(zip(meshes, poses)):
    rows, cols = _pixel_window(mesh, T_m2c, K, height, width)
    window = rays[rows, cols].reshape(-1, 3)
    if len(window) == 0:
      continue
    R, t = T_m2c[:3, :3], T_m2c[:3, 3]
    # Rays in the object frame: origin R^T (0 - t), direction R^T d (row vectors: d @ R); t stays the depth.
    origins = np.broadcast_to(-(R.T @ t), window.shape)
    hit_t, hit_face, hit_barycentric = cast(mesh, origins, window @ R.astype(window.dtype))
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    hit_t = hit_t.reshape(shape)
    closer = hit_t < depth[rows, cols]
    depth[rows, cols] = np.where(closer, hit_t, depth[rows, cols])
    instance[rows, cols] = np.where(closer, index, instance[rows, cols])
    face[rows, cols] = np.where(closer, hit_face.reshape(shape), face[rows, cols])
    barycentric[rows, cols] = np.where(closer[..., None], hit_barycentric.reshape(shape + (2,)),
                                       barycentric[rows, cols])
  rgb = np.zeros((height, width, 3), dtype=np.uint8) if background is None else background.astype(np.uint8).copy()
  for index, (mesh, T_m2c) in enumerate(zip(meshes, poses)):
    visible = instance == index
    if not visible.any():
      continue
    faces = face[visible]
    normals = _face_normals(mesh)[faces] @ T_m2c[:3, :3].T.astype(np.float32)
    # Turn each normal towards the camera: n . ray must be negative.
    normals *= -np.sign(np.sum(normals * rays[visible], axis=-1, keepdims=True) + 1e-12)
    rgb[visible] = lambert(albedo(mesh, faces, barycentric[visible]), normals, light)
  depth = np.where(instance >= 0, depth, 0).astype(np.float32)
  return Render(rgb=rgb, depth=depth, instance=instance)

"""Surface colour at ray hits (UV texture, vertex or face colours) and Lambert + ambient lighting (SPEC 11)."""
import dataclasses

import numpy as np

from mixri_jax.geometry.camera import bilinear_sample
from mixri_jax.mesh import Mesh


@dataclasses.dataclass(frozen=True)
class Light:
  """A directional light plus ambient light; colour = albedo * (ambient + diffuse * max(0, n . direction)).

  direction: [3] unit vector in the CAMERA frame, from the surface towards the light; the default (0, 0, -1)
  points back at the camera (a headlight), so every visible face is lit. ambient, diffuse: intensities
  (1.0 = the albedo unchanged); ambient=1, diffuse=0 renders the raw texture.
  """
  direction: tuple = (0.0, 0.0, -1.0)
  ambient: float = 0.5
  diffuse: float = 0.5

  @classmethod
  def random(cls, rng: np.random.Generator, ambient=(0.2, 0.6), diffuse=(0.4, 0.9), max_angle_deg=80.0) -> 'Light':
    """A light for training data: direction within `max_angle_deg` of the headlight, intensities uniform."""
    angle = np.deg2rad(rng.uniform(0.0, max_angle_deg))
    azimuth = rng.uniform(0.0, 2 * np.pi)
    direction = (np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), -np.cos(angle))
    return cls(direction=tuple(float(v) for v in direction), ambient=float(rng.uniform(*ambient)),
               diffuse=float(rng.uniform(*diffuse)))


def albedo(mesh: Mesh, face: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
  """Surface colour of `mesh` at hits: face [N] indices, barycentric [N, 2] (b1, b2). Returns [N, 3] float32 0-255.

  Textures are sampled bilinearly with the project's pixel convention; texture coordinates wrap (repeat).
  """
  corners = mesh.faces[face]
  weights = np.concatenate([1 - barycentric.sum(axis=-1, keepdims=True), barycentric], axis=-1)
  weights = weights.astype(np.float32)[:, :, None]
  if mesh.face_colors is not None:
    return mesh.face_colors[face].astype(np.float32)
  if mesh.vertex_colors is not None:
    return np.sum(mesh.vertex_colors[corners].astype(np.float32) * weights, axis=1)
  uv = np.sum(mesh.uv[corners] * weights, axis=1) % 1.0
  height, width = mesh.texture.shape[:2]
  # Texel (r, c) covers uv [c, c + 1] / W x [1 - (r + 1) / H, 1 - r / H] (v grows upwards).
  pixels = np.stack([uv[:, 0] * width - 0.5, (1 - uv[:, 1]) * height - 0.5], axis=-1)
  return bilinear_sample(mesh.texture, pixels)


def lambert(albedo_rgb: np.ndarray, normals: np.ndarray, light: Light) -> np.ndarray:
  """Lambert + ambient: albedo [N, 3] (0-255), unit normals [N, 3] in the camera frame facing the camera.

  Returns rgb [N, 3] uint8.
  """
  cosine = np.maximum(normals @ np.asarray(light.direction, dtype=np.float32), 0.0)
  intensity = light.ambient + light.diffuse * cosine
  return np.clip(albedo_rgb * intensity[:, None] + 0.5, 0, 255).astype(np.uint8)

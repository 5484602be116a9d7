"""Surface colour at ray hits (UV texture, vertex or face colours) and Lambert + ambient lighting (SPEC 11)."""
import dataclasses
import weakref

import cv2
import numpy as np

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


@dataclasses.dataclass(frozen=True)
class FaceAttributes:
  """What shading reads per face, gathered once per mesh: normals [F, 3] float32 (unit, object frame; zero for
  degenerate faces) and the colour source at the three corners, uv [F, 3, 2] float32 or colours [F, 3, 3]."""
  normals: np.ndarray
  uv: np.ndarray | None
  colors: np.ndarray | None


_face_attributes = weakref.WeakKeyDictionary()


def face_attributes(mesh: Mesh) -> FaceAttributes:
  """The `FaceAttributes` of `mesh`, computed on first use and cached for the mesh object's lifetime."""
  attributes = _face_attributes.get(mesh)
  if attributes is None:
    corners = mesh.vertices[mesh.faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = (normals / np.where(length > 0, length, 1)).astype(np.float32)
    if mesh.face_colors is not None:
      colors = np.repeat(mesh.face_colors[:, None].astype(np.float32), 3, axis=1)
    elif mesh.vertex_colors is not None:
      colors = mesh.vertex_colors[mesh.faces].astype(np.float32)
    else:
      colors = None
    uv = None if mesh.uv is None else mesh.uv[mesh.faces].astype(np.float32)
    attributes = _face_attributes[mesh] = FaceAttributes(normals=normals, uv=uv, colors=colors)
  return attributes


def _interpolate(corner_values: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
  """corner_values [N, 3, C] at barycentric [N, 2] = (b1, b2) -> [N, C]."""
  b1, b2 = barycentric[:, 0:1].astype(np.float32), barycentric[:, 1:2].astype(np.float32)
  return corner_values[:, 0] + b1 * (corner_values[:, 1] - corner_values[:, 0]) + \
      b2 * (corner_values[:, 2] - corner_values[:, 0])


def albedo(mesh: Mesh, face: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
  """Surface colour of `mesh` at hits: face [N] indices, barycentric [N, 2] (b1, b2). Returns [N, 3] float32 0-255.

  Textures are sampled bilinearly with the project's pixel convention (cv2.remap: texel centres on integers,
  weights in steps of 1/32 texel) and texture coordinates wrap (repeat).
  """
  attributes = face_attributes(mesh)
  if attributes.colors is not None:
    return _interpolate(np.take(attributes.colors, face, axis=0), barycentric)
  uv = _interpolate(np.take(attributes.uv, face, axis=0), barycentric) % 1.0
  height, width = mesh.texture.shape[:2]
  # Texel (r, c) covers uv [c, c + 1] / W x [1 - (r + 1) / H, 1 - r / H] (v grows upwards).
  x = (uv[:, 0:1] * width - 0.5).astype(np.float32)
  y = ((1 - uv[:, 1:2]) * height - 0.5).astype(np.float32)
  sampled = cv2.remap(mesh.texture, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
  return sampled.reshape(-1, 3).astype(np.float32)


def lambert(albedo_rgb: np.ndarray, normals: np.ndarray, light: Light) -> np.ndarray:
  """Lambert + ambient: albedo [N, 3] (0-255), unit normals [N, 3] in the camera frame facing the camera.

  Returns rgb [N, 3] uint8.
  """
  direction = np.asarray(light.direction, dtype=np.float32)
  cosine = np.maximum(normals @ (direction / np.linalg.norm(direction)), 0.0)
  intensity = light.ambient + light.diffuse * cosine
  return np.clip(albedo_rgb * intensity[:, None] + 0.5, 0, 255).astype(np.uint8)

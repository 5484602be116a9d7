"""Surface colour at ray hits (UV texture, vertex or face colours) and ambient + Lambert + Blinn-Phong specular
lighting (docs/PROTOCOL.md)."""
import dataclasses
import weakref

import cv2
import numpy as np

from mixri_jax.mesh import Mesh


@dataclasses.dataclass(frozen=True)
class Light:
  """A directional light plus ambient light; colour = albedo * (ambient + diffuse * max(0, n . l)) + 255 *
  specular * max(0, n . h) ** shininess, with h the half-vector of l and the view direction (Blinn-Phong; the
  highlight is white and only where n . l > 0). A point in shadow gets the ambient term alone.

  direction: [3] unit vector l in the CAMERA frame, from the surface towards the light; the default (0, 0, -1)
  points back at the camera (a headlight), so every visible face is lit. ambient, diffuse, specular:
  intensities (1.0 = the albedo unchanged); ambient=1, diffuse=0 renders the raw texture.
  """
  direction: tuple = (0.0, 0.0, -1.0)
  ambient: float = 0.5
  diffuse: float = 0.5
  specular: float = 0.0
  shininess: float = 32.0

  @classmethod
  def random(cls, rng: np.random.Generator, ambient=(0.2, 0.6), diffuse=(0.4, 0.9), max_angle_deg=80.0,
             specular=(0.0, 0.0), shininess=(8.0, 64.0)) -> 'Light':
    """A light for training data: direction within `max_angle_deg` of the headlight, intensities uniform.
    The specular term is drawn only when its range is not (0, 0), so lights without it stay the same stream."""
    angle = np.deg2rad(rng.uniform(0.0, max_angle_deg))
    azimuth = rng.uniform(0.0, 2 * np.pi)
    direction = (np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), -np.cos(angle))
    light = dict(direction=tuple(float(v) for v in direction), ambient=float(rng.uniform(*ambient)),
                 diffuse=float(rng.uniform(*diffuse)))
    if max(specular) > 0:
      light.update(specular=float(rng.uniform(*specular)),
                   shininess=float(np.exp(rng.uniform(*np.log(shininess)))))
    return cls(**light)


@dataclasses.dataclass(frozen=True)
class FaceAttributes:
  """What shading reads per face, gathered once per mesh. normals: [F, 3] float32, unit, object frame (zero
  for degenerate faces). The colour source (uv [.., 2] for a texture, else rgb [.., 3], float32) at corner 0
  and its changes towards corners 1 and 2, so that the value at barycentric (b1, b2) is
  corner0 + b1 edge1 + b2 edge2: corner0, edge1, edge2: [F, C] each."""
  normals: np.ndarray
  corner0: np.ndarray
  edge1: np.ndarray
  edge2: np.ndarray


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
      values = np.repeat(mesh.face_colors[:, None], 3, axis=1)
    elif mesh.vertex_colors is not None:
      values = mesh.vertex_colors[mesh.faces]
    else:
      values = mesh.uv[mesh.faces]
    values = values.astype(np.float32)
    attributes = _face_attributes[mesh] = FaceAttributes(
        normals=normals, corner0=np.ascontiguousarray(values[:, 0]), edge1=values[:, 1] - values[:, 0],
        edge2=values[:, 2] - values[:, 0])
  return attributes


_REMAP_ROW = 1024


def albedo(mesh: Mesh, face: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
  """Surface colour of `mesh` at hits: face [N] indices, barycentric coordinates b1, b2 [N] (weights of
  corners 1 and 2). Returns [N, 3] float32, 0-255.

  Textures are sampled bilinearly with the project's pixel convention (cv2.remap: texel centres on integers,
  weights in steps of 1/32 texel) and texture coordinates wrap (repeat).
  """
  attributes = face_attributes(mesh)
  # np.take: its row gathers beat fancy indexing (docs/BENCHMARKS.md, rendering).
  values = np.take(attributes.corner0, face, axis=0) + \
      b1[:, None].astype(np.float32) * np.take(attributes.edge1, face, axis=0) + \
      b2[:, None].astype(np.float32) * np.take(attributes.edge2, face, axis=0)
  if mesh.texture is None:
    return values
  uv = values % 1.0
  height, width = mesh.texture.shape[:2]
  # Texel (r, c) covers uv [c, c + 1] / W x [1 - (r + 1) / H, 1 - r / H] (v grows upwards).
  # cv2.remap refuses maps of 32767 rows or more: lay the N lookups out as rows of _REMAP_ROW.
  count = len(uv)
  rows = -(-count // _REMAP_ROW)
  x = np.zeros(rows * _REMAP_ROW, np.float32)
  y = np.zeros(rows * _REMAP_ROW, np.float32)
  x[:count] = uv[:, 0] * width - 0.5
  y[:count] = (1 - uv[:, 1]) * height - 0.5
  sampled = cv2.remap(mesh.texture, x.reshape(rows, _REMAP_ROW), y.reshape(rows, _REMAP_ROW), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_WRAP)
  return sampled.reshape(-1, 3)[:count].astype(np.float32)


def shade(albedo_rgb: np.ndarray, normals: np.ndarray, light: Light, view: np.ndarray | None = None,
          lit: np.ndarray | None = None) -> np.ndarray:
  """Ambient + Lambert (+ specular) shading: albedo [N, 3] (0-255), unit normals [N, 3] in the camera frame
  facing the camera; view: [N, 3] directions from the surface towards the camera (needed for the specular term);
  lit: [N] bool, False where the light is blocked (shadow: ambient only; default all lit).

  Returns rgb [N, 3] uint8.
  """
  direction = np.asarray(light.direction, dtype=np.float32)
  direction = direction / np.linalg.norm(direction)
  cosine = np.maximum(normals @ direction, 0.0)
  if lit is not None:
    cosine = np.where(lit, cosine, 0.0)
  colour = albedo_rgb * (light.ambient + light.diffuse * cosine)[:, None]
  if light.specular > 0 and view is not None:
    half = view / np.linalg.norm(view, axis=1, keepdims=True) + direction
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    highlight = np.maximum(np.einsum('ij,ij->i', normals, half), 0.0) ** light.shininess
    colour = colour + (255.0 * light.specular * np.where(cosine > 0, highlight, 0.0))[:, None]
  return np.clip(colour + 0.5, 0, 255).astype(np.uint8)

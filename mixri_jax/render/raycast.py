"""Ray-mesh intersection: embreex (float32, fast, the default) and a brute-force float64 one (the reference).

Both answer the same question for rays given in a mesh's own frame: the ray parameter t of the first hit (the
point is origin + t * direction, so with camera rays scaled to z = 1 it is the z-depth), the face index and the
barycentric coordinates (b1, b2) of the hit, i.e. point = (1 - b1 - b2) v0 + b1 v1 + b2 v2. Misses get face -1.
"""
import weakref

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from mixri_jax.mesh import Mesh

# One embree scene per mesh object, built on first use and dropped with the mesh: rendering the views of a bank
# or many scenes of one object set builds each BVH once.
_embree_scenes = weakref.WeakKeyDictionary()


def _embree_scene(mesh: Mesh) -> rtcore_scene.EmbreeScene:
  scene = _embree_scenes.get(mesh)
  if scene is None:
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
                 indices=np.ascontiguousarray(mesh.faces, dtype=np.int32))
    _embree_scenes[mesh] = scene
  return scene


def cast_embree(mesh: Mesh, origins: np.ndarray, directions: np.ndarray):
  """First hits of rays [N, 3] (mesh frame, metres; directions need not be unit) with embree, in float32.

  Returns t [N] float32 (inf where missed), face [N] int32 (-1 where missed), barycentric [N, 2] float32.
  """
  hits = _embree_scene(mesh).run(np.ascontiguousarray(origins, dtype=np.float32),
                                 np.ascontiguousarray(directions, dtype=np.float32), output=1)
  face = hits['primID']
  t = np.where(face >= 0, hits['tfar'], np.float32(np.inf)).astype(np.float32)
  return t, face, np.stack([hits['u'], hits['v']], axis=-1)


def cast_reference(mesh: Mesh, origins: np.ndarray, directions: np.ndarray, chunk: int = 2_000_000):
  """The same as `cast_embree` by brute force in float64 (Moller-Trumbore against every face): slow, exact,
  sharing no code with embree, so it is the reference the tests compare embree with.

  chunk: ray-face pairs per step (memory). Returns t [N] float64, face [N] int64, barycentric [N, 2] float64.
  """
  corners = mesh.vertices.astype(np.float64)[mesh.faces]
  v0, edge1, edge2 = corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
  origins = np.asarray(origins, dtype=np.float64)
  directions = np.asarray(directions, dtype=np.float64)
  count = len(origins)
  t = np.full(count, np.inf)
  face = np.full(count, -1, dtype=np.int64)
  barycentric = np.zeros((count, 2))
  step = max(1, chunk // len(v0))
  for start in range(0, count, step):
    o, d = origins[start:start + step, None], directions[start:start + step, None]
    p = np.cross(d, edge2)
    determinant = np.sum(p * edge1, axis=-1)
    parallel = np.abs(determinant) < 1e-15
    inverse = 1.0 / np.where(parallel, 1.0, determinant)
    s = o - v0
    b1 = np.sum(s * p, axis=-1) * inverse
    q = np.cross(s, edge1)
    b2 = np.sum(d * q, axis=-1) * inverse
    ray_t = np.sum(edge2 * q, axis=-1) * inverse
    hit = ~parallel & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (ray_t > 0)
    ray_t = np.where(hit, ray_t, np.inf)
    first = np.argmin(ray_t, axis=1)
    rows = np.arange(len(first))
    window = slice(start, start + len(first))
    t[window] = ray_t[rows, first]
    face[window] = np.where(np.isfinite(t[window]), first, -1)
    barycentric[window] = np.stack([b1[rows, first], b2[rows, first]], axis=-1)
  return t, face, barycentric


BACKENDS = {'embree': cast_embree, 'reference': cast_reference}

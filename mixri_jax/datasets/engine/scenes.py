"""MegaPose-like synthetic scenes: several objects at random poses in view, random intrinsics, a textured
background plane, untracked distractors that occlude, random light; rendered by `mixri_jax.render`.
Optionally closer to photographs: a ground plane under the objects, cast shadows, specular highlights, and
background, ground and distractors textured with real texture maps.

`render_random_scene(rng, meshes, key, config)` returns a `records.Scene` with amodal and visible masks, ready for
`megapose_gso.write_shard`. Sizes are relative to a 640 x 480 camera and scale with the image width, so a small
image shows the same scene at a lower resolution.
"""
import dataclasses

import cv2
import numpy as np

from mixri_jax.datasets.engine import objects, textures
from mixri_jax.datasets.formats.records import Instance, Scene
from mixri_jax.geometry.camera import pixel_centres, pixel_rays
from mixri_jax.geometry.rotations import axis_angle_to_matrix, make_pose, random_rotation
from mixri_jax.render import Light, in_shadow, render_scene

REFERENCE_WIDTH = 640  # the width the focal range below is given for


@dataclasses.dataclass(frozen=True)
class SceneConfig:
  """Scene randomisation. focal: fy range in pixels at 640 px width; depth: object-centre z range (metres);
  objects / distractors: (min, max) counts per image; background_depth: z of the background plane (metres);
  light: a fixed render.Light, or None for a random one per image.
  Closer to photographs (all off by default): ground: probability of a ground plane under the objects, seen
  from 15-60 degrees above; shadows: shadow rays, so objects shadow themselves, each other and the planes;
  specular: (min, max) specular intensity of the random light; texture_pool: real texture maps ([H, W, 3] uint8)
  that texture the background, the ground and the distractors instead of procedural textures;
  object_weights: {obj_id: weight}, the relative chance of each object to be in a scene (default uniform)."""
  height: int = 480
  width: int = 640
  objects: tuple = (3, 6)
  distractors: tuple = (0, 3)
  focal: tuple = (480.0, 780.0)
  depth: tuple = (0.45, 1.4)
  background_depth: tuple = (2.2, 3.5)  # far enough that a 30-degree tilt stays behind the objects
  texture_size: int = 128  # texel tiles of distractors and of the background
  light: Light | None = None
  ground: float = 0.0
  shadows: bool = False
  specular: tuple = (0.0, 0.0)
  texture_pool: tuple = ()
  object_weights: dict | None = None


def random_intrinsics(rng, config):
  """K [3, 3] float64: focal from config.focal (scaled to the width), aspect within 2%, principal point
  within 3% of the image centre."""
  scale = config.width / REFERENCE_WIDTH
  fy = rng.uniform(*config.focal) * scale
  fx = fy * rng.uniform(0.98, 1.02)
  cx = (config.width - 1) / 2 + rng.uniform(-0.03, 0.03) * config.width
  cy = (config.height - 1) / 2 + rng.uniform(-0.03, 0.03) * config.height
  return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _point_in_view(rng, K, config, depth, margin=0.1):
  """A camera-frame point at z = depth whose projection lies inside the image, `margin` of a side in."""
  u = rng.uniform(margin, 1 - margin) * config.width
  v = rng.uniform(margin, 1 - margin) * config.height
  return depth * np.linalg.inv(K) @ np.array([u, v, 1.0])


def _place(rng, K, config, radius, placed, depth_range, tries=20):
  """A centre in view whose bounding sphere does not intersect earlier ones (best effort: after `tries`
  draws the last one is kept, as objects may touch in MegaPose scenes too)."""
  for _ in range(tries):
    centre = _point_in_view(rng, K, config, rng.uniform(*depth_range))
    if all(np.linalg.norm(centre - c) > radius + r for c, r in placed):
      break
  placed.append((centre, radius))
  return centre


def _texture(rng, size, config):
  """A square texture tile [size, size, 3] uint8: a random crop (a quarter to all of a side) of a texture of
  config.texture_pool, or a procedural one when the pool is empty."""
  if not config.texture_pool:
    return textures.random_texture(rng, size)
  texture = config.texture_pool[int(rng.integers(len(config.texture_pool)))]
  best, best_empty = None, 2.0
  for _ in range(8):  # scan atlases have unused (black) space: keep the crop that has least of it
    side = int(min(texture.shape[:2]) * rng.uniform(0.25, 1.0))
    r0 = int(rng.integers(texture.shape[0] - side + 1))
    c0 = int(rng.integers(texture.shape[1] - side + 1))
    crop = texture[r0:r0 + side, c0:c0 + side]
    empty = float((crop.astype(np.int32).sum(axis=-1) < 24).mean())
    if empty < best_empty:
      best, best_empty = crop, empty
    if empty < 0.02:
      break
  return cv2.resize(np.ascontiguousarray(best), (size, size), interpolation=cv2.INTER_AREA)


def _textured_plane(rng, rays, R, origin, config):
  """A plane through `origin` with frame R (columns: in-plane axes, normal), seen along camera rays [H, W, 3]
  (z = 1): (albedo [H, W, 3] float32, depth [H, W] float32 metres, inf where a ray does not meet it in front
  of the camera). Drawn in closed form, not ray cast: each ray meets the plane at depth (n . p0) / (n . d),
  and the texture is looked up at the hit's plane coordinates."""
  normal = R[:, 2]
  with np.errstate(divide='ignore', invalid='ignore'):
    depth = (normal @ origin) / (rays @ normal)
  depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf)
  offset = rays * np.where(np.isfinite(depth), depth, 0)[..., None] - origin
  tile = _texture(rng, 2 * config.texture_size, config)
  # Mirrored copies make any texture repeat without seams.
  tile = np.concatenate([tile, tile[::-1]], axis=0)
  tile = np.concatenate([tile, tile[:, ::-1]], axis=1)
  pixels_per_metre = tile.shape[0] / rng.uniform(0.3, 1.5)
  map_x = (offset @ R[:, 0] * pixels_per_metre).astype(np.float32)
  map_y = (offset @ R[:, 1] * pixels_per_metre).astype(np.float32)
  albedo = cv2.remap(tile, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).astype(np.float32)
  return albedo, depth.astype(np.float32)


def _background(rng, rays, config):
  """A textured wall behind the objects, tilted by up to 30 degrees: (albedo, depth, camera-facing normal)."""
  distance = rng.uniform(*config.background_depth)
  azimuth = rng.uniform(0, 2 * np.pi)
  axis = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])  # in the image plane: the plane tilts, never spins
  R = axis_angle_to_matrix(axis * np.deg2rad(rng.uniform(0, 30)))
  albedo, depth = _textured_plane(rng, rays, R, np.array([0.0, 0.0, distance]), config)
  normal = R[:, 2]
  return albedo, depth, (-normal if normal[2] > 0 else normal)  # the side the camera sees


def _ground(rng, rays, placed, config):
  """A ground plane just under the placed objects ([(centre, radius)]), its up direction tilted 15-60 degrees
  towards the camera and rolled by up to 10 degrees: (albedo, depth (inf above the horizon), up normal)."""
  elevation = np.deg2rad(rng.uniform(15, 60))
  up = np.array([0.0, -np.cos(elevation), -np.sin(elevation)])  # image up and towards the camera
  up = axis_angle_to_matrix(np.array([0.0, 0.0, np.deg2rad(rng.uniform(-10, 10))])) @ up
  height = min(float(up @ c) - r for c, r in placed) - rng.uniform(0.0, 0.02)
  first = np.cross(up, [1.0, 0.0, 0.0])
  first /= np.linalg.norm(first)
  R = np.stack([first, np.cross(up, first), up], axis=1)
  albedo, depth = _textured_plane(rng, rays, R, up * height, config)
  return albedo, depth, up


def _distractor(rng, config):
  """An untracked occluder: a procedural object (from the scene's own random stream, so never a dataset
  object) with longest side 0.05-0.16 m."""
  mesh = objects.make_object(rng.integers(2 ** 63), texture_size=config.texture_size, name='distractor')
  scale = np.float32(rng.uniform(0.25, 0.8))
  mesh = dataclasses.replace(mesh, vertices=mesh.vertices * scale)
  if config.texture_pool and mesh.texture is not None:
    height, width = mesh.texture.shape[:2]
    tiles = [_texture(rng, height, config) for _ in range(-(-width // height))]
    mesh = dataclasses.replace(mesh, texture=np.ascontiguousarray(np.concatenate(tiles, axis=1)[:, :width]))
  return mesh


def _amodal_mask(mesh, pose, K, config):
  """[H, W] bool silhouette of `mesh` alone, rendered only over the window its bounding sphere projects to
  (a full-frame render per object would double the cost of a scene)."""
  centre = pose[:3, :3] @ mesh.centre + pose[:3, 3]
  radius = mesh.radius
  # A point c + d (|d| <= r) projects within f r (1 + |c_x| / c_z) / (c_z - r) of the centre's projection
  # along x (likewise y): the bound of f (d_x c_z - c_x d_z) / (z c_z).
  z = max(centre[2] - radius, 1e-3)
  half_u = K[0, 0] * radius * (1 + abs(centre[0]) / centre[2]) / z
  half_v = K[1, 1] * radius * (1 + abs(centre[1]) / centre[2]) / z
  u, v = (K @ centre)[:2] / centre[2]
  c0, r0 = max(int(np.floor(u - half_u)), 0), max(int(np.floor(v - half_v)), 0)
  c1, r1 = min(int(np.ceil(u + half_u)) + 1, config.width), min(int(np.ceil(v + half_v)) + 1, config.height)
  mask = np.zeros((config.height, config.width), bool)
  if c1 <= c0 or r1 <= r0:
    return mask
  K_window = K.copy()
  K_window[:2, 2] -= (c0, r0)
  mask[r0:r1, c0:c1] = render_scene([mesh], pose[None], K_window, r1 - r0, c1 - c0).instance == 0
  return mask


def render_random_scene(rng, meshes, key, config=SceneConfig()):
  """One random scene of objects from `meshes` ({obj_id: Mesh}, at most config.objects[1] of them, distinct).

  Returns a Scene (rgb, depth metres, K, instances with T_m2c, visible and amodal masks). Distractors and the
  background appear in rgb and depth but are not instances.
  """
  K = random_intrinsics(rng, config)
  ids = sorted(meshes)
  count = min(int(rng.integers(config.objects[0], config.objects[1] + 1)), len(ids))
  if config.object_weights:
    weights = np.array([config.object_weights[i] for i in ids], np.float64)
    count = min(count, int(np.count_nonzero(weights)))
    chosen = [ids[i] for i in rng.choice(len(ids), count, replace=False, p=weights / weights.sum())]
  else:
    chosen = [ids[i] for i in rng.choice(len(ids), count, replace=False)]
  placed, scene_meshes, poses = [], [], []
  for obj_id in chosen:
    mesh = meshes[obj_id]
    centre = _place(rng, K, config, mesh.radius, placed, config.depth)
    R = random_rotation(rng)
    poses.append(make_pose(R, centre - R @ mesh.centre))
    scene_meshes.append(mesh)
  for _ in range(int(rng.integers(config.distractors[0], config.distractors[1] + 1))):
    mesh = _distractor(rng, config)
    # Distractors may stand in front of the objects (down to 0.35 m), which is what makes occlusions.
    centre = _place(rng, K, config, mesh.radius, placed, (0.35, config.depth[1]))
    R = random_rotation(rng)
    poses.append(make_pose(R, centre - R @ mesh.centre))
    scene_meshes.append(mesh)
  light = config.light or Light.random(rng, specular=config.specular)
  poses = np.stack(poses)
  rays = pixel_rays(pixel_centres(config.height, config.width), K)
  albedo, background_depth, facing = _background(rng, rays, config)
  normals = np.broadcast_to(facing, albedo.shape)
  if config.ground > 0 and rng.uniform() < config.ground:
    ground_albedo, ground_depth, up = _ground(rng, rays, placed, config)
    on_ground = ground_depth < background_depth
    albedo = np.where(on_ground[..., None], ground_albedo, albedo)
    background_depth = np.where(on_ground, ground_depth, background_depth)
    normals = np.where(on_ground[..., None], up, normals)
  render = render_scene(scene_meshes, poses, K, config.height, config.width, light, shadows=config.shadows)
  rgb = _shade_background(albedo, background_depth, normals, rays, render, scene_meshes, poses, light, config)
  instances = []
  for index, (obj_id, pose) in enumerate(zip(chosen, poses)):
    mask = _amodal_mask(scene_meshes[index], pose, K, config)
    mask_visib = render.instance == index
    instances.append(Instance(obj_id=int(obj_id), T_m2c=pose, mask_visib=mask_visib, mask=mask,
                              visib_fract=float(mask_visib.sum() / max(mask.sum(), 1))))
  depth = np.where(render.instance >= 0, render.depth, background_depth)
  return Scene(key=key, rgb=rgb, depth=depth, K=K, instances=instances)


def _shade_background(albedo, depth, normals, rays, render, meshes, poses, light, config):
  """The rendered objects over the shaded planes ([H, W, 3] uint8): ambient + diffuse light on the planes
  (no highlight: they are matte), ambient alone where config.shadows and a mesh hides the light."""
  intensity = (light.ambient + light.diffuse * np.maximum(normals @ np.asarray(light.direction), 0)).astype(np.float32)
  free = render.instance < 0
  if config.shadows:
    pixels = np.flatnonzero(free)
    points = rays.reshape(-1, 3)[pixels] * depth.reshape(-1)[pixels, None]
    dark = in_shadow(meshes, poses, points, normals.reshape(-1, 3)[pixels], light)
    intensity.reshape(-1)[pixels[dark]] = np.float32(light.ambient)
  background = np.clip(albedo * intensity[..., None] + 0.5, 0, 255).astype(np.uint8)
  return np.where(free[..., None], background, render.rgb)

"""BOP datasets: reading every file the evaluation needs, and writing the ones a synthetic test set needs.

Layout (the BOP toolkit's dataset format; docs/PROTOCOL.md), under a dataset folder DIR:
  DIR/camera.json                      width, height, fx, fy, cx, cy, depth_scale
  DIR/models/obj_{obj_id:06d}.ply      meshes in mm, with DIR/models/models_info.json
  DIR/models_eval/...                  the same for scoring (uniformly resampled meshes in real datasets)
  DIR/test_targets_bop19.json          [{scene_id, im_id, obj_id, inst_count}]
  DIR/{split}/{scene_id:06d}/          scene_gt.json, scene_gt_info.json, scene_camera.json,
                                       rgb/{im_id:06d}.png|jpg, depth/{im_id:06d}.png,
                                       mask_visib/{im_id:06d}_{gt_id:06d}.png
Units: the files hold millimetres; everything read here is in metres (poses, vertices, diameters, symmetry
offsets, depth) and everything written here is given in metres. Depth pngs are uint16; depth_m =
png * depth_scale / 1000. A missing or malformed file raises one line that names it.

Boxes ([x, y, w, h], `bbox_obj` and `bbox_visib` of scene_gt_info) hold the pixels x .. x + w - 1, y .. y + h - 1
(geometry.camera.mask_box makes them, [-1, -1, -1, -1] for an empty mask; crop_map reads them).

Writing a BOP test set (data/make_synthetic.py --kind bop writes through these):
  for each object: write_model(model_path(DIR, obj_id), mesh) (a mixri_jax.mesh.Mesh in metres), and the
    same with eval_models=True (the scorer reads models_eval/);
  write_models_info(models_info_path(DIR[, True]), {obj_id: model_info(vertices_m, symmetries_...)});
  write_camera(DIR/camera.json, K, width, height, depth_scale);
  per scene (scene_dir(DIR, 'test', scene_id)): write_scene_gt, write_scene_camera, write_scene_gt_info with
    gt_info(mask_all, mask_visib, depth > 0) per instance; per image write_rgb(rgb_path(scene, im, '.png')),
    write_depth(depth_path(scene, im), depth_m, depth_scale), write_mask(mask_visib_path(scene, im, gt_id));
  write_targets(DIR/test_targets_bop19.json, targets_from_gt_info(...) of every scene).
"""
import math
import os
import warnings
from typing import NamedTuple

import cv2
import numpy as np
import scipy.spatial
import trimesh

from mixri_jax.files import FormatError, load_json, write_json
from mixri_jax.geometry.camera import mask_box
from mixri_jax.geometry.rotations import make_pose
from mixri_jax.mesh import Mesh

MM = 1e-3  # metres per millimetre
_LENGTH_KEYS = ('diameter', 'min_x', 'min_y', 'min_z', 'size_x', 'size_y', 'size_z')


class GtInstance(NamedTuple):
  """One annotated object instance of scene_gt.json: obj_id and T_m2c [4, 4] float64, metres."""
  obj_id: int
  T_m2c: np.ndarray


class Camera(NamedTuple):
  """One entry of scene_camera.json: K [3, 3] float64 pixels; depth_scale = mm per depth-png unit."""
  K: np.ndarray
  depth_scale: float


class Target(NamedTuple):
  """One entry of test_targets_bop19.json: inst_count instances of obj_id to find in image im_id."""
  scene_id: int
  im_id: int
  obj_id: int
  inst_count: int


# ----------------------------------------------------------------------------------------------- paths

def model_path(dataset_dir, obj_id: int, eval_models: bool = False) -> str:
  """DIR/models[_eval]/obj_{obj_id:06d}.ply."""
  return os.path.join(dataset_dir, 'models_eval' if eval_models else 'models', f'obj_{obj_id:06d}.ply')


def models_info_path(dataset_dir, eval_models: bool = False) -> str:
  return os.path.join(dataset_dir, 'models_eval' if eval_models else 'models', 'models_info.json')


def scene_dir(dataset_dir, split: str, scene_id: int) -> str:
  return os.path.join(dataset_dir, split, f'{scene_id:06d}')


def rgb_path(scene_path, im_id: int, extension: str | None = None) -> str:
  """rgb/{im_id:06d}.png or .jpg, whichever exists (BOP datasets use either); `extension` ('.png', '.jpg')
  names the file to write instead. Raises FileNotFoundError naming both when neither exists."""
  stem = os.path.join(scene_path, 'rgb', f'{im_id:06d}')
  if extension is not None:
    return stem + extension
  for candidate in (stem + '.png', stem + '.jpg'):
    if os.path.exists(candidate):
      return candidate
  raise FileNotFoundError(f'{stem}.png (or .jpg): no such image')


def depth_path(scene_path, im_id: int) -> str:
  return os.path.join(scene_path, 'depth', f'{im_id:06d}.png')


def mask_visib_path(scene_path, im_id: int, gt_id: int) -> str:
  return os.path.join(scene_path, 'mask_visib', f'{im_id:06d}_{gt_id:06d}.png')


def scene_ids(dataset_dir, split: str) -> list:
  """The scene ids present under DIR/split, sorted."""
  split_dir = os.path.join(dataset_dir, split)
  if not os.path.isdir(split_dir):
    raise FileNotFoundError(f'{split_dir}: no such split folder')
  return sorted(int(name) for name in os.listdir(split_dir) if name.isdigit())


# ----------------------------------------------------------------------------------------------- reading

def _int_keys(content: dict, path) -> dict:
  try:
    return {int(k): v for k, v in content.items()}
  except (ValueError, AttributeError):
    raise ValueError(f'{path}: expected an object keyed by integer ids') from None


def _scale_info(info: dict, factor: float) -> dict:
  """A models_info entry with every length multiplied by `factor`: diameter, min_*, size_*, the translation
  of each symmetries_discrete 4x4 (16 row-major values) and the offset of each symmetries_continuous."""
  info = dict(info)
  for key in _LENGTH_KEYS:
    if key in info:
      info[key] = info[key] * factor
  if 'symmetries_discrete' in info:
    info['symmetries_discrete'] = [[v * factor if i in (3, 7, 11) else v for i, v in enumerate(sym)]
                                   for sym in info['symmetries_discrete']]
  if 'symmetries_continuous' in info:
    info['symmetries_continuous'] = [{'axis': list(sym['axis']), 'offset': [v * factor for v in sym['offset']]}
                                     for sym in info['symmetries_continuous']]
  return info


def _is_number(value) -> bool:
  return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _numbers(value, count: int) -> bool:
  """Whether `value` is a list of `count` finite numbers."""
  return isinstance(value, list) and len(value) == count and all(_is_number(v) for v in value)


class DatasetWarning(UserWarning):
  """A value of a dataset file that BOP's own tools accept but that corrupts a score, let through by lenient."""


# Tolerance on a discrete symmetry's rotation (every entry of R^T R - I, and det R - 1): as bop.score's for
# estimated rotations, well above the rounding of the 16 values that models_info files store.
SYMMETRY_TOLERANCE = 0.05


def check_model_info(info, where: str) -> list:
  """The faults of one models_info.json entry (`where`: 'FILE: object ID'), in mm as the file holds it.

  Raises FormatError for what no scorer can read (a missing or non-numeric diameter or length, a discrete
  symmetry without 16 numbers, a continuous one without a 3-vector axis and offset: bop_toolkit fails on
  these too). Returns the one-line descriptions of values that bop_toolkit reads but that corrupt a score: a
  zero or negative diameter (every error is divided by it), a zero axis (NaN rotations), a discrete
  symmetry that is not a rigid motion.
  """
  if not isinstance(info, dict):
    raise FormatError(f'{where}: expected an object with a diameter, not {type(info).__name__}')
  if 'diameter' not in info:
    raise FormatError(f'{where}: no diameter')
  for key in _LENGTH_KEYS:
    if key in info and not _is_number(info[key]):
      raise FormatError(f'{where}: {key} {info[key]!r} is not a finite number')
  faults = []
  if info['diameter'] <= 0:
    faults.append(f'{where}: diameter {info["diameter"]!r} is not positive (every error is a fraction of it)')
  discrete = info.get('symmetries_discrete', [])
  if not isinstance(discrete, list):
    raise FormatError(f'{where}: symmetries_discrete must be a list of 4x4 matrices (16 values each)')
  for i, values in enumerate(discrete):
    if not _numbers(values, 16):
      count = len(values) if isinstance(values, list) else type(values).__name__
      raise FormatError(f'{where}: symmetries_discrete[{i}] must be 16 finite numbers (a row-major 4x4), not '
                        f'{count}')
    T = np.reshape(np.asarray(values, np.float64), (4, 4))
    R = T[:3, :3]
    error = max(float(np.abs(R.T @ R - np.eye(3)).max()), abs(float(np.linalg.det(R)) - 1))
    if error > SYMMETRY_TOLERANCE or not np.array_equal(T[3], [0, 0, 0, 1]):
      faults.append(f'{where}: symmetries_discrete[{i}] is not a rigid motion (a rotation to '
                    f'{SYMMETRY_TOLERANCE:g} and a last row 0 0 0 1)')
  continuous = info.get('symmetries_continuous', [])
  if not isinstance(continuous, list):
    raise FormatError(f'{where}: symmetries_continuous must be a list of {{axis, offset}}')
  for i, sym in enumerate(continuous):
    for key in ('axis', 'offset'):
      if not isinstance(sym, dict) or key not in sym:
        raise FormatError(f'{where}: symmetries_continuous[{i}] has no {key}')
      if not _numbers(sym[key], 3):
        raise FormatError(f'{where}: symmetries_continuous[{i}].{key} must be 3 finite numbers, not {sym[key]!r}')
    if not any(sym['axis']):
      faults.append(f'{where}: symmetries_continuous[{i}].axis is zero (its rotations would be NaN)')
  return faults


def read_models_info(path, lenient: bool = False) -> dict:
  """models_info.json -> {obj_id: info} with its lengths in metres (see _scale_info); other keys pass through.

  Every entry is checked (check_model_info): what cannot be read is a FormatError naming the file, the object
  and the field; a value that bop_toolkit reads but that corrupts a score is one too, unless `lenient`, which
  keeps it, as bop_toolkit does, with a DatasetWarning.
  """
  infos = _int_keys(load_json(path), path)
  for obj_id, info in infos.items():
    for fault in check_model_info(info, f'{path}: object {obj_id}'):
      if not lenient:
        raise FormatError(f'{fault}; --lenient scores it as bop_toolkit does')
      warnings.warn(f'{fault}; scored as bop_toolkit does (--lenient)', DatasetWarning, stacklevel=2)
  return {obj_id: _scale_info(info, MM) for obj_id, info in infos.items()}


def read_model(path):
  """A BOP model ply -> (vertices [V, 3] float64 metres, faces [F, 3] int64), the geometry the errors use.

  Every vertex of the file is kept in file order (no merging): the BOP errors are maxima over exactly these.
  For rendering, mixri_jax.mesh.load_mesh(path, scale=MM) gives the `Mesh` with its colours or texture.
  """
  if not os.path.exists(path):
    raise FileNotFoundError(f'{path}: no such model file')
  try:
    mesh = trimesh.load(path, process=False, force='mesh')
  except Exception as e:  # trimesh raises many types for a broken file
    raise ValueError(f'{path}: cannot read the mesh ({e})') from None
  return np.asarray(mesh.vertices, np.float64) * MM, np.asarray(mesh.faces, np.int64)


def read_camera(path):
  """camera.json of a dataset -> (K [3, 3] float64, width, height, depth_scale).

  A missing key, a width or height that is not a positive integer, a non-finite or zero focal length, a
  non-finite principal point or a depth_scale that is not positive is a FormatError naming the file and field.
  """
  c = load_json(path)
  if not isinstance(c, dict):
    raise FormatError(f'{path}: expected an object with width, height, fx, fy, cx, cy')
  for key in ('width', 'height', 'fx', 'fy', 'cx', 'cy'):
    if key not in c:
      raise FormatError(f"{path}: missing key '{key}'")
  for key in ('width', 'height'):
    if not (_is_number(c[key]) and c[key] == int(c[key]) and c[key] >= 1):
      raise FormatError(f'{path}: {key} {c[key]!r} is not a positive integer (pixels)')
  for key in ('fx', 'fy', 'cx', 'cy'):
    if not _is_number(c[key]) or (key in ('fx', 'fy') and c[key] == 0):
      raise FormatError(f'{path}: {key} {c[key]!r} is not a finite{" non-zero" if key[0] == "f" else ""} number')
  depth_scale = c.get('depth_scale', 1.0)
  if not (_is_number(depth_scale) and depth_scale > 0):
    raise FormatError(f'{path}: depth_scale {depth_scale!r} is not a positive number (mm per depth unit)')
  K = np.array([[c['fx'], 0.0, c['cx']], [0.0, c['fy'], c['cy']], [0.0, 0.0, 1.0]], np.float64)
  return K, int(c['width']), int(c['height']), float(depth_scale)


def read_scene_gt(path) -> dict:
  """scene_gt.json -> {im_id: [GtInstance]} with T_m2c in metres, in the file's order (= gt_id)."""
  scene = {}
  for im_id, gts in _int_keys(load_json(path), path).items():
    try:
      scene[im_id] = [GtInstance(int(gt['obj_id']), make_pose(
          np.reshape(np.asarray(gt['cam_R_m2c'], np.float64), (3, 3)),
          np.asarray(gt['cam_t_m2c'], np.float64).reshape(3) * MM)) for gt in gts]
    except (KeyError, ValueError, TypeError) as e:
      raise FormatError(f'{path}: bad entry for image {im_id} ({e})') from None
    for gt_id, gt in enumerate(scene[im_id]):
      if not np.isfinite(gt.T_m2c).all():
        raise FormatError(f'{path}: image {im_id} instance {gt_id}: cam_R_m2c or cam_t_m2c is not finite')
  return scene


def read_scene_gt_info(path, scene_gt: dict | None = None) -> dict:
  """scene_gt_info.json -> {im_id: [info dict]} (visib_fract, px_count_*, bbox_obj, bbox_visib), by gt_id.

  Each info must have a visib_fract in [0, 1] (the scorer and the ground-truth detections read it). With
  `scene_gt` (read_scene_gt of the same scene), every image of it must have one info per instance: a file
  shorter than scene_gt.json would leave instances without a visibility, silently unscored; a FormatError
  names the file and the image.
  """
  infos = _int_keys(load_json(path), path)
  for im_id, entries in infos.items():
    if not isinstance(entries, list):
      raise FormatError(f'{path}: image {im_id}: expected a list of instance infos')
    for gt_id, info in enumerate(entries):
      visib = info.get('visib_fract') if isinstance(info, dict) else None
      if not (_is_number(visib) and 0 <= visib <= 1):
        raise FormatError(f'{path}: image {im_id} instance {gt_id}: visib_fract {visib!r} is not a number in '
                          '[0, 1]')
  for im_id, gts in (scene_gt or {}).items():
    if len(infos.get(im_id, ())) != len(gts):
      raise FormatError(f'{path}: image {im_id} has {len(infos.get(im_id, ()))} instance infos, its '
                        f'scene_gt.json {len(gts)} instances')
  return infos


def read_scene_camera(path, invalid: dict | None = None) -> dict:
  """scene_camera.json -> {im_id: Camera}; a camera whose K is not finite or has a zero focal length is an error
  naming the image, or, with `invalid` a dict, is left out and recorded there as {im_id: reason}."""
  cameras = {}
  for im_id, c in _int_keys(load_json(path), path).items():
    try:
      camera = Camera(np.reshape(np.asarray(c['cam_K'], np.float64), (3, 3)), float(c.get('depth_scale', 1.0)))
    except (KeyError, ValueError, TypeError) as e:
      reason = f'{path}: bad entry for image {im_id} ({e})'
    else:
      K = camera.K
      # A zero or NaN focal length makes every projection of the image NaN or singular: scores would silently drop.
      if not (np.isfinite(K).all() and K[0, 0] != 0 and K[1, 1] != 0):
        reason = (f'{path}: image {im_id} has an invalid camera (cam_K {K.reshape(9).tolist()}: focal '
                  'lengths must be finite and non-zero)')
      elif not (math.isfinite(camera.depth_scale) and camera.depth_scale > 0):
        reason = (f'{path}: image {im_id} has an invalid camera (depth_scale {camera.depth_scale!r} is not a '
                  'positive number)')
      else:
        cameras[im_id] = camera
        continue
    if invalid is None:
      raise ValueError(reason)
    invalid[im_id] = reason
  return cameras


def read_targets(path) -> list:
  """test_targets_bop19.json -> [Target], in the file's order.

  Every id must be a non-negative JSON integer and inst_count a positive one: bop_toolkit would truncate
  2.5 instances to 2 and read -1 as "all but the last estimate". Anything else is a FormatError naming the file
  and the entry.
  """
  content = load_json(path)
  if not isinstance(content, list):
    raise FormatError(f'{path}: expected a list of targets')
  targets = []
  for index, t in enumerate(content):
    if not isinstance(t, dict):
      raise FormatError(f'{path}: target {index} is not an object')
    for key in Target._fields:
      value = t.get(key)
      if not (isinstance(value, int) and not isinstance(value, bool) and value >= (key == 'inst_count')):
        what = 'a positive' if key == 'inst_count' else 'a non-negative'
        raise FormatError(f'{path}: target {index}: {key} {value!r} is not {what} integer')
    targets.append(Target(*(t[key] for key in Target._fields)))
  return targets


def _read_image(path, flags):
  if not os.path.exists(path):
    raise FileNotFoundError(f'{path}: no such image')
  image = cv2.imread(path, flags)
  if image is None:
    raise ValueError(f'{path}: cannot decode the image')
  return image


def _check_size(path, image, size):
  """FormatError unless `image` is `size` = (width, height) pixels (None: any)."""
  if size is not None and tuple(image.shape[1::-1]) != tuple(size):
    raise FormatError(f'{path}: the image is {image.shape[1]} x {image.shape[0]} pixels, the camera\'s '
                      f'{size[0]} x {size[1]}')


def read_rgb(path, size: tuple | None = None) -> np.ndarray:
  """A colour image -> [H, W, 3] uint8 RGB (grey images are repeated over the channels).

  size: (width, height) of the dataset's camera.json; an image of another size is a FormatError naming it."""
  image = _read_image(path, cv2.IMREAD_COLOR)
  _check_size(path, image, size)
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path, depth_scale: float, size: tuple | None = None) -> np.ndarray:
  """A uint16 depth png -> [H, W] float32 metres (0 = no measurement); depth_scale in mm per unit.

  size: (width, height) of the dataset's camera.json; a depth image of another size (the renders it is
  compared with are made at the camera's) is a FormatError naming it."""
  raw = _read_image(path, cv2.IMREAD_UNCHANGED)
  if raw.ndim != 2:
    raise ValueError(f'{path}: a depth image must have one channel, not shape {raw.shape}')
  _check_size(path, raw, size)
  return (raw.astype(np.float64) * (depth_scale * MM)).astype(np.float32)


def read_mask(path) -> np.ndarray:
  """A mask png -> [H, W] bool (non-zero = inside)."""
  return _read_image(path, cv2.IMREAD_GRAYSCALE) > 0


# ----------------------------------------------------------------------------------------------- writing

def write_model(path, mesh: Mesh):
  """Writes a `Mesh` (metres) as a BOP model: binary little-endian ply in mm, as bop_toolkit's load_ply reads it.

  Colours: vertex colours as red/green/blue; a UV texture as texture_u/texture_v per vertex with
  `comment TextureFile STEM.png` and the png beside the ply; face colours are turned into vertex colours on
  unshared vertices (the ply format of BOP has no face colours).
  """
  vertices, faces, colours, uv = mesh.vertices, mesh.faces, mesh.vertex_colors, mesh.uv
  if mesh.face_colors is not None:
    vertices, faces = vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)
    colours = np.repeat(mesh.face_colors, 3, axis=0)
  fields = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
  header = ['ply', 'format binary_little_endian 1.0']
  if uv is not None:
    texture_name = os.path.splitext(os.path.basename(path))[0] + '.png'
    header.append(f'comment TextureFile {texture_name}')
    fields += [('texture_u', '<f4'), ('texture_v', '<f4')]
  elif colours is not None:
    fields += [('red', 'u1'), ('green', 'u1'), ('blue', 'u1')]
  header.append(f'element vertex {len(vertices)}')
  header += [f'property {"float" if dtype == "<f4" else "uchar"} {name}' for name, dtype in fields]
  header += [f'element face {len(faces)}', 'property list uchar int vertex_indices', 'end_header']
  vertex_data = np.zeros(len(vertices), dtype=fields)
  for axis, name in enumerate('xyz'):
    vertex_data[name] = np.asarray(vertices, np.float64)[:, axis] / MM
  if uv is not None:
    vertex_data['texture_u'], vertex_data['texture_v'] = uv[:, 0], uv[:, 1]
  elif colours is not None:
    for channel, name in enumerate(('red', 'green', 'blue')):
      vertex_data[name] = colours[:, channel]
  face_data = np.zeros(len(faces), dtype=[('count', 'u1'), ('indices', '<i4', (3,))])
  face_data['count'], face_data['indices'] = 3, faces
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'wb') as f:
    f.write(('\n'.join(header) + '\n').encode('ascii'))
    f.write(vertex_data.tobytes())
    f.write(face_data.tobytes())
  if uv is not None:
    write_rgb(os.path.join(os.path.dirname(path), texture_name), mesh.texture)


def model_info(vertices, symmetries_discrete=(), symmetries_continuous=()) -> dict:
  """The models_info.json entry of a mesh, in metres (write_models_info converts to mm).

  vertices: [V, 3] metres. symmetries_discrete: 4x4 arrays (metres); symmetries_continuous: {axis, offset}.
  The diameter is the largest distance between two vertices; both ends lie on the convex hull.
  """
  vertices = np.asarray(vertices, np.float64)
  hull = vertices[scipy.spatial.ConvexHull(vertices).vertices]
  lo, hi = vertices.min(0), vertices.max(0)
  info = {'diameter': float(scipy.spatial.distance.pdist(hull).max())}
  info.update({f'min_{a}': float(v) for a, v in zip('xyz', lo)})
  info.update({f'size_{a}': float(v) for a, v in zip('xyz', hi - lo)})
  if len(symmetries_discrete):
    info['symmetries_discrete'] = [np.asarray(s, np.float64).reshape(16).tolist() for s in symmetries_discrete]
  if len(symmetries_continuous):
    info['symmetries_continuous'] = [{'axis': [float(v) for v in s['axis']],
                                      'offset': [float(v) for v in s['offset']]} for s in symmetries_continuous]
  return info


def write_models_info(path, infos: dict):
  """{obj_id: model_info(...)} in metres -> models_info.json in mm (the inverse of read_models_info)."""
  write_json(path, {int(obj_id): _scale_info(info, 1 / MM) for obj_id, info in infos.items()})


def write_camera(path, K, width: int, height: int, depth_scale: float = 1.0):
  """camera.json of a dataset: K [3, 3] pixels, image size, depth_scale (mm per depth-png unit)."""
  K = np.asarray(K, np.float64)
  write_json(path, {'cx': K[0, 2], 'cy': K[1, 2], 'depth_scale': depth_scale, 'fx': K[0, 0], 'fy': K[1, 1],
                    'height': int(height), 'width': int(width)})


def write_scene_gt(path, scene_gt: dict):
  """{im_id: [GtInstance]} (T_m2c in metres) -> scene_gt.json (R row-major, t in mm)."""
  write_json(path, {int(im_id): [{
      'cam_R_m2c': np.asarray(gt.T_m2c, np.float64)[:3, :3].reshape(9).tolist(),
      'cam_t_m2c': (np.asarray(gt.T_m2c, np.float64)[:3, 3] / MM).tolist(),
      'obj_id': int(gt.obj_id)} for gt in gts] for im_id, gts in scene_gt.items()})


def write_scene_camera(path, cameras: dict):
  """{im_id: Camera} -> scene_camera.json."""
  write_json(path, {int(im_id): {'cam_K': np.asarray(c.K, np.float64).reshape(9).tolist(),
                                 'depth_scale': float(c.depth_scale)} for im_id, c in cameras.items()})


def gt_info(mask_all: np.ndarray, mask_visib: np.ndarray, depth_valid: np.ndarray) -> dict:
  """One scene_gt_info.json entry from masks [H, W] bool.

  mask_all: the object's silhouette rendered alone; mask_visib: its visible part in the scene;
  depth_valid: where the depth image has a measurement. visib_fract = visible / all pixels (0 if none).
  """
  px_all = int(mask_all.sum())
  px_visib = int(mask_visib.sum())
  return {'bbox_obj': mask_box(mask_all), 'bbox_visib': mask_box(mask_visib), 'px_count_all': px_all,
          'px_count_valid': int((mask_all & depth_valid).sum()), 'px_count_visib': px_visib,
          'visib_fract': px_visib / px_all if px_all else 0.0}


def write_scene_gt_info(path, scene_gt_info: dict):
  """{im_id: [gt_info(...)]} -> scene_gt_info.json."""
  write_json(path, {int(im_id): infos for im_id, infos in scene_gt_info.items()})


def targets_from_gt_info(scene_id: int, scene_gt: dict, scene_gt_info: dict, min_visib_fract: float = 0.1):
  """The BOP19 targets of one scene: per image and object, the number of instances with visib_fract >= min."""
  targets = []
  for im_id in sorted(scene_gt):
    counts = {}
    for gt, info in zip(scene_gt[im_id], scene_gt_info[im_id]):
      if info['visib_fract'] >= min_visib_fract:
        counts[gt.obj_id] = counts.get(gt.obj_id, 0) + 1
    targets += [Target(scene_id, im_id, obj_id, n) for obj_id, n in sorted(counts.items())]
  return targets


def write_targets(path, targets):
  """[Target] -> test_targets_bop19.json."""
  write_json(path, [t._asdict() for t in targets])


def _write_image(path, image):
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  if not cv2.imwrite(path, image):
    raise ValueError(f'{path}: cannot write the image')


def write_rgb(path, rgb: np.ndarray):
  """[H, W, 3] uint8 RGB -> png or jpg (by the extension)."""
  _write_image(path, cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))


def write_depth(path, depth: np.ndarray, depth_scale: float = 1.0):
  """[H, W] metres (0 = none) -> uint16 png of round(depth / depth_scale) mm units; raises if it overflows."""
  units = np.round(np.asarray(depth, np.float64) / (depth_scale * MM))
  if units.min(initial=0) < 0 or units.max(initial=0) > np.iinfo(np.uint16).max:
    raise ValueError(f'{path}: depth outside the uint16 range at depth_scale {depth_scale}')
  _write_image(path, units.astype(np.uint16))


def write_mask(path, mask: np.ndarray):
  """[H, W] bool -> png with 255 inside."""
  _write_image(path, np.asarray(mask, bool).astype(np.uint8) * 255)

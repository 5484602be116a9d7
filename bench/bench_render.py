"""Rendering, reference banks and correspondences: the costs of docs/PROTOCOL.md's banks, correspondences and renderer on one CPU core.

  python bench/bench_render.py --config configs/paper.py [--scenes 20] [--all_cores]

Objects are procedural stand-ins for scanned meshes: a bumpy ellipsoid of 20,480 faces with a 512 x 512
texture of smooth colour blobs and fine grain (photographic textures compress about as well). Image side, S,
N, tau and the erosion come from the config. The process is pinned to one core unless --all_cores (embree
builds its BVH with threads otherwise). Each figure is wall-clock time; the `cpu_` twins are the process's CPU
time, which is what to compare on a machine shared with other jobs (`load_average` says how busy it was).
The last line printed is one JSON object.
"""
import json
import os
import statistics
import sys
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from mixri_jax.correspond import reference_correspondences  # noqa: E402
from mixri_jax.geometry.icosphere import icosphere  # noqa: E402
from mixri_jax.geometry.rotations import make_pose, random_rotation  # noqa: E402
from mixri_jax.datasets.references import render_bank, render_views, select_views, view_cameras  # noqa: E402
from mixri_jax.render import Light, render_scene  # noqa: E402
from timing import bumpy_object  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Experiment config file.', lock_config=True)
_SCENES = flags.DEFINE_integer('scenes', 20, 'Timed 640x480 scenes of 5 objects.')
_CORRESPOND = flags.DEFINE_integer('correspondence_repeats', 50, 'Timed calls of reference_correspondences.')
_ALL_CORES = flags.DEFINE_bool('all_cores', False, 'Do not pin the process to one core.')
flags.mark_flags_as_required(['config'])

# A LM-O-like camera for the scenes.
SCENE_K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def random_scene(rng: np.random.Generator, meshes):
  """Poses of the meshes spread over a 640x480 view at 0.5-0.9 m, overlapping at random."""
  depth = rng.uniform(0.5, 0.9, size=len(meshes))
  pixels = rng.uniform([120, 100], [520, 380], size=(len(meshes), 2))
  centres = np.concatenate([(pixels - SCENE_K[:2, 2]) / SCENE_K[[0, 1], [0, 1]] * depth[:, None], depth[:, None]],
                           axis=1)
  return np.stack([make_pose(random_rotation(rng), centre) for centre in centres])


def timed(function, *args, **kwargs):
  """Runs function(*args, **kwargs); returns (result, wall seconds, CPU seconds of this process)."""
  wall, cpu = time.perf_counter(), time.process_time()
  result = function(*args, **kwargs)
  return result, time.perf_counter() - wall, time.process_time() - cpu


def file_size_mb(bank) -> float:
  with tempfile.TemporaryDirectory() as folder:
    path = os.path.join(folder, 'bank.npz')
    bank.save(path)
    return os.path.getsize(path) / 2 ** 20


def main(argv):
  del argv
  config = _CONFIG.value
  if not _ALL_CORES.value:
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
  size, num_refs, num_points = config.image_size, config.test.num_refs, config.data.num_points
  tau, erode = config.data.occlusion_tau, config.data.erode_iterations
  rng = np.random.default_rng(0)

  load_average = os.getloadavg()[0]

  # Reference bank: 162 views, including the BVH build of a mesh seen for the first time.
  mesh = bumpy_object(0)
  bank, bank_s, bank_cpu_s = timed(render_bank, mesh, size=size)
  bank_mb, save_s, _ = timed(file_size_mb, bank)
  chosen = select_views(bank.T_m2c, num_refs, np.random.default_rng(1))
  refs_mb = file_size_mb(bank.take(chosen))

  # One view at a time, BVH cached: the cost of a view within a bank or a training sample.
  K, T_m2c = view_cameras(mesh, icosphere(2)[0], size)
  view = [timed(render_scene, [mesh], T[None], k, size, size)[1:] for k, T in zip(K, T_m2c)]

  # Scenes of 5 objects with mutual occlusion (BVHs built once, as when generating many images of one set).
  scene_meshes = [bumpy_object(seed) for seed in range(1, 6)]
  render_scene(scene_meshes, random_scene(rng, scene_meshes), SCENE_K, 480, 640)
  scene = [timed(render_scene, scene_meshes, random_scene(rng, scene_meshes), SCENE_K, 480, 640,
                 light=Light.random(rng))[1:] for _ in range(_SCENES.value)]

  # Correspondences of S references (N points each projected into all S).
  refs = bank.take(chosen)
  _, correspond_s, correspond_cpu_s = timed(lambda: [
      reference_correspondences(refs.depth, refs.mask, refs.K, refs.T_m2c, num_points,
                                np.random.default_rng(repeat), tau, erode) for repeat in range(_CORRESPOND.value)])
  correspond_s /= _CORRESPOND.value
  correspond_cpu_s /= _CORRESPOND.value

  # Deployment on a new object: FPS on the view sphere, render the S views (BVH build included), correspond.
  def deploy(new_object):
    directions = icosphere(2)[0]
    picked = select_views(view_cameras(new_object, directions, size)[1], num_refs, np.random.default_rng(2))
    new_refs = render_views(new_object, directions[picked], size=size)
    return reference_correspondences(new_refs.depth, new_refs.mask, new_refs.K, new_refs.T_m2c, num_points,
                                     np.random.default_rng(0), tau, erode)

  _, new_object_s, new_object_cpu_s = timed(deploy, bumpy_object(6))

  def median_ms(pairs, which):
    return round(1e3 * statistics.median(pair[which] for pair in pairs), 2)

  result = {
      'config': config_flags.get_config_filename(flags.FLAGS['config']),
      'cores': len(os.sched_getaffinity(0)), 'load_average': round(load_average, 2),
      'faces_per_object': int(len(mesh.faces)), 'image_size': size, 'num_refs': num_refs, 'num_points': num_points,
      'ms_per_view': median_ms(view, 0), 'cpu_ms_per_view': median_ms(view, 1),
      'ms_per_scene_640x480_5_objects': median_ms(scene, 0), 'cpu_ms_per_scene_640x480_5_objects': median_ms(scene, 1),
      'bank_162_views_s': round(bank_s, 3), 'cpu_bank_162_views_s': round(bank_cpu_s, 3),
      'bank_save_s': round(save_s, 3), 'bank_mb_per_object': round(bank_mb, 2),
      f'refs_{num_refs}_stored_mb': round(refs_mb, 3),
      'correspondence_calls_per_s': round(1 / correspond_s, 1),
      'correspondences_per_s': round(num_points * num_refs / correspond_s),
      'cpu_correspondences_per_s': round(num_points * num_refs / correspond_cpu_s),
      f'new_object_{num_refs}_refs_render_correspond_s': round(new_object_s, 3),
      f'cpu_new_object_{num_refs}_refs_render_correspond_s': round(new_object_cpu_s, 3),
  }
  print(json.dumps(result))


if __name__ == '__main__':
  app.run(main)

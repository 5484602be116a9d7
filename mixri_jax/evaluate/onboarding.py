"""Onboarding a novel object at test time: its CAD model, its 162-view bank (cached on disk), and what each
method needs from it, computed once per object.

- MixRI ('fps'): S views by FPS from a seeded random start, and their correspondences (docs/PROTOCOL.md).
- MixRI+ ('retrieval') and the retrieval baseline: a global descriptor of every bank view, computed on the
  view's own query crop (the square around its mask box), so that views and queries are framed alike.
"""
import dataclasses

import ml_collections
import numpy as np

from mixri_jax import mesh as mesh_lib
from mixri_jax.datasets import references
from mixri_jax.datasets.formats import bop
from mixri_jax.evaluate import descriptors
from mixri_jax.geometry.camera import mask_box
from mixri_jax.geometry.crops import QueryCrop, crop_query


@dataclasses.dataclass
class OnboardedObject:
  """One object ready for inference.

  mesh: the CAD model (metres); bank: its RefBank (V = 162 views); fps: the MixRI references or None;
  descriptors: [V, D] unit global descriptors of the bank views or None; retrieved: MixRI+ references by
  retrieved view, filled on first use; view_crops: [V, R, R, 3] the bank views cropped as queries (retrieval);
  features: {reference views: [S, R/8, R/8, D] encoded references} (test.cache_reference_features), valid for
  the weights they were encoded with; distance_scales: {reference views: [S] |t| / f of each reference's
  query-rule crop} (test.depth_check, `box_distance`); silhouettes: {(views, angles, size): the views' crop masks
  rotated in-plane} (test.mask_choice, evaluate/silhouettes.py).
  """
  obj_id: int
  mesh: mesh_lib.Mesh
  bank: references.RefBank
  fps: references.References | None = None
  descriptors: np.ndarray | None = None
  retrieved: dict = dataclasses.field(default_factory=dict)
  view_crops: np.ndarray | None = None
  features: dict = dataclasses.field(default_factory=dict)
  distance_scales: dict = dataclasses.field(default_factory=dict)
  silhouettes: dict = dataclasses.field(default_factory=dict)


def box_distance(obj: OnboardedObject, refs: references.References, crop, config: ml_collections.ConfigDict) -> float:
  """The distance (metres) at which the object would fill the query crop as it fills its references' crops:
  the median over the references of |t_ref| f_query / f_ref, every crop made by the query-crop rule (the
  retrieval baseline's distance, evaluate/baseline.py, over all S references rather than the nearest one).
  crop: the detection's QueryCrop."""
  key = tuple(refs.views.tolist())
  if key not in obj.distance_scales:
    obj.distance_scales[key] = np.array([
        np.linalg.norm(np.asarray(obj.bank.T_m2c[v], np.float64)[:3, 3]) / reference_crop(obj.bank, v, config).K_crop[0, 0]
        for v in refs.views])
  return float(np.median(obj.distance_scales[key]) * crop.K_crop[0, 0])


def object_rng(seed: int, obj_id: int, anchor: int = -1) -> np.random.Generator:
  """The generator of an object's reference choices: the same views and points on every run with this seed."""
  return np.random.default_rng([seed, obj_id, anchor + 1])


def num_points(config: ml_collections.ConfigDict) -> int:
  """N at test time: test.num_points, or the training N (config.data.num_points) where that is 0."""
  return config.test.num_points or config.data.num_points


def reference_crop(bank: references.RefBank, view: int, config: ml_collections.ConfigDict) -> QueryCrop:
  """Bank view `view` cropped as a query would be, around its mask box (docs/PROTOCOL.md, "Query crop")."""
  box = mask_box(bank.mask[view])
  return crop_query(bank.rgb[view], np.asarray(bank.K[view], np.float64), box, bank.mask[view],
                    config.image_size, config.data.crop_scale, mask_background=True)


def onboard(obj_id: int, dataset_dir: str, config: ml_collections.ConfigDict, network=None) -> OnboardedObject:
  """Loads DATASET_DIR/models/obj_{id:06d}.ply, loads or renders its bank, and prepares config.test's method.

  network: an evaluate.network.Network for the descriptors of 'retrieval' references or method; without one
  they are left for `add_descriptors` (they depend on the weights).
  """
  mesh = mesh_lib.load_mesh(bop.model_path(dataset_dir, obj_id), scale=bop.MM)
  bank = references.bank_cache(config.test.bank_cache, dataset_dir, config.image_size).bank(obj_id, mesh)
  return prepare(obj_id, mesh, bank, config, network)


def prepare(obj_id: int, mesh: mesh_lib.Mesh, bank: references.RefBank, config: ml_collections.ConfigDict,
            network=None) -> OnboardedObject:
  """An object of any source ready for config.test's method: its FPS references and their correspondences
  (drawn from `object_rng(config.seed, obj_id)`), and with `network` the bank descriptors (`add_descriptors`).
  The BOP evaluation (`onboard`) and the API for one's own meshes (evaluate/estimator.py) both come here."""
  c = config.test
  obj = OnboardedObject(obj_id, mesh, bank)
  if c.reference_selection == 'fps':  # the retrieval baseline retrieves among these too (test.retrieval_among)
    rng = object_rng(config.seed, obj_id)
    views = references.select_views(bank.T_m2c, c.num_refs, rng)
    obj.fps = references.correspond_views(bank, views, num_points(config), rng, config.data.occlusion_tau,
                                          config.data.erode_iterations)
  if network is not None:
    add_descriptors(obj, network, config)
  return obj


def add_descriptors(obj: OnboardedObject, network, config: ml_collections.ConfigDict) -> None:
  """The global descriptors of every bank view with `network`'s weights, where config.test's references or
  method retrieve (MixRI+, the retrieval baseline, MixRI's test.pose_fallback); the view crops are kept for the
  next weights."""
  c = config.test
  if (c.reference_selection == 'retrieval' or c.method == 'retrieval'
      or (c.method == 'network' and c.pose_fallback != 'none')):
    if obj.view_crops is None:
      obj.view_crops = np.stack([reference_crop(obj.bank, v, config).rgb for v in range(len(obj.bank))])
    obj.descriptors = descriptors.global_descriptors(network.encode(obj.view_crops))


def per_query_references(obj: OnboardedObject, seed: int, config: ml_collections.ConfigDict):
  """test.fps_per_query: S FPS views from a start drawn for one detection (`seed`, its index in the detection
  list, so that a run is reproducible), and their correspondences; nothing is kept."""
  rng = np.random.default_rng([config.seed, obj.obj_id, 0, int(seed)])
  views = references.select_views(obj.bank.T_m2c, config.test.num_refs, rng)
  return references.correspond_views(obj.bank, views, num_points(config), rng, config.data.occlusion_tau,
                                     config.data.erode_iterations)


def retrieved_references(obj: OnboardedObject, anchor: int, config: ml_collections.ConfigDict):
  """MixRI+: the references around retrieved bank view `anchor` and their correspondences (cached)."""
  if anchor not in obj.retrieved:
    views = references.neighbour_views(obj.bank.T_m2c, anchor, config.test.retrieval_neighbours)
    obj.retrieved[anchor] = references.correspond_views(
        obj.bank, views, num_points(config), object_rng(config.seed, obj.obj_id, anchor),
        config.data.occlusion_tau, config.data.erode_iterations)
  return obj.retrieved[anchor]

"""The one reference-bank cache: an object's 162-view bank on disk, keyed by what it was rendered from.

  FOLDER/obj_{obj_id:06d}{suffix}.npz        RefBank, compressed
  FOLDER/obj_{obj_id:06d}{suffix}.views.npy  the same views uncompressed (shards.views_dtype), made on request:
                                             preparation and the training loader memory-map them
  FOLDER/obj_{obj_id:06d}{suffix}.key.json   {"key", "mesh", "image_size", "files": {".npz": digest,
                                             ".views.npy": digest}}, written last

The key hashes the mesh as the renderer reads it (Mesh.digest: vertices, faces, uv, texture, colours), the
image size and the bank's format, so a bank made from an old or broken mesh is never served for the fixed one:
when the key differs the bank is rendered again. Preparation keeps its banks in PREPARED/banks/, evaluation in
DATASET/mixri_banks/ (or config.test.bank_cache). A bank that shows the object in no view is an error naming
the mesh, and is not stored.

Every file is written atomically and the key file last, after its bank (and views), with their digests, so a
key file vouches for what sits beside it: a bank or views file whose bytes are not the recorded ones (truncated
by a full disk, copied in part, edited) is made again with a warning; each process checks an object's files
once. Processes that need the same bank at once at worst render it twice; the views are those of the stored
.npz (depth quantised by RefBank.save), whichever process rendered them.
"""
import hashlib
import os
import tempfile

from absl import logging

from mixri_jax.datasets.formats import bop, shards
from mixri_jax.datasets.references.bank import RefBank, render_bank
from mixri_jax.files import FormatError, copy_in, copy_out, exists, is_local, load_json, user_cache_dir, write_json
from mixri_jax.mesh import Mesh, load_mesh

# Part of every key: bump it when render_bank or RefBank.save change what a bank of the same mesh holds.
BANK_FORMAT = 1
SUBDIVISIONS, DISTANCE_FACTOR = 2, 5.0  # render_bank's defaults: 162 views at 5 bounding radii


def file_digest(path: str) -> str:
  """The blake2b digest of a file's bytes, read in blocks."""
  digest = hashlib.blake2b(digest_size=16)
  with open(path, 'rb') as f:
    for block in iter(lambda: f.read(1 << 22), b''):
      digest.update(block)
  return digest.hexdigest()


def bank_key(mesh: Mesh, image_size: int) -> str:
  """The cache key of the bank of `mesh` at `image_size` pixels: a hex digest."""
  recipe = f'bank {BANK_FORMAT} {mesh.digest} {image_size} {SUBDIVISIONS} {DISTANCE_FACTOR}'
  return hashlib.blake2b(recipe.encode(), digest_size=16).hexdigest()


def mirror_folder(folder: str) -> str:
  """The local mirror of the remote bank folder `folder`: TMPDIR/mixri-banks-<digest of the name>, shared by the
  processes of this machine (each file arrives by an atomic rename, so two fetching at once do no harm). It
  is not removed: on a cluster's workers the disk goes with them; elsewhere delete it when done."""
  digest = hashlib.blake2b(folder.encode(), digest_size=8).hexdigest()
  return os.path.join(tempfile.gettempdir(), f'mixri-banks-{digest}')


class BankCache:
  """Banks of the objects of one dataset in `folder`, rendered at `image_size` on first use.

  load_mesh(obj_id) -> Mesh gives the object's model (it raises, naming the file, for a missing or broken one).
  Meshes are loaded to compute keys and never kept, so a cache over thousands of textured objects stays small;
  the keys and the opened views are kept.

  A `folder` with a scheme (gs://...: the banks of a pipeline's workers) is mirrored in a local folder that every
  process of this machine shares (mirror_folder): a current bank there is fetched once per machine rather than
  rendered, and one rendered here is uploaded, its key file last.
  """

  def __init__(self, folder: str, image_size: int, load_mesh, suffix: str = ''):
    self.folder, self.image_size, self.suffix = folder, image_size, suffix
    self._load_mesh = load_mesh
    self._keys, self._views, self._verified = {}, {}, set()  # _verified: banks checked in this process
    self._local = folder if is_local(folder) else mirror_folder(folder)

  def path(self, obj_id: int, kind: str = '.npz') -> str:
    """The file of `obj_id`'s bank ('.npz'), its views ('.views.npy') or its key ('.key.json')."""
    return os.path.join(self.folder, self._name(obj_id, kind))

  def _name(self, obj_id, kind):
    return f'obj_{obj_id:06d}{self.suffix}{kind}'

  def _here(self, obj_id, kind):
    """The file on this machine: path() itself, or its copy in the local mirror of a remote folder."""
    return os.path.join(self._local, self._name(obj_id, kind))

  def _remote_key(self, obj_id):
    try:
      return load_json(self.path(obj_id, '.key.json')).get('key')
    except (FormatError, AttributeError):  # missing or damaged: vouches for nothing
      return None

  def _fetch(self, obj_id, key):
    """For a remote folder: copies a bank stored there with `key` (and its views, where there) to the mirror;
    returns the key stored there (None if none)."""
    remote = self._remote_key(obj_id)
    if remote == key and self._stored(obj_id).get('key') != key:
      for kind in ('.npz', '.views.npy', '.key.json'):  # the key last: it vouches for the others
        if exists(self.path(obj_id, kind)):
          copy_in(self.path(obj_id, kind), self._here(obj_id, kind))
    return remote

  def _upload(self, obj_id, views):
    kinds = ('.npz', '.views.npy', '.key.json') if views else ('.npz', '.key.json')
    for kind in kinds:  # the key last
      copy_out(self._here(obj_id, kind), self.path(obj_id, kind))

  def key(self, obj_id: int, mesh: Mesh | None = None) -> str:
    """The key `obj_id`'s bank must have: from `mesh`, else from the loaded model."""
    if obj_id not in self._keys:
      self._keys[obj_id] = bank_key(mesh if mesh is not None else self._load_mesh(obj_id), self.image_size)
    return self._keys[obj_id]

  def trust(self, keys) -> None:
    """Takes {obj_id: key} as computed from the same meshes elsewhere (another worker of a pipeline), so that
    they need not be loaded again to compute them."""
    self._keys.update({int(obj_id): key for obj_id, key in keys})

  def _stored(self, obj_id: int) -> dict:
    """The key file's content on this machine, {} where it is missing or damaged (a damaged key file vouches
    for nothing)."""
    path = self._here(obj_id, '.key.json')
    if not os.path.exists(path):
      return {}
    try:
      stored = load_json(path)
    except FormatError:
      return {}
    return stored if isinstance(stored, dict) else {}

  def _intact(self, obj_id: int, kind: str, stored: dict) -> bool:
    """Whether the file `kind` of `obj_id` on this machine holds the bytes its key file records; a file that
    exists but does not (truncated by a full disk, changed by hand) is logged. A key file of before the digests
    were recorded vouches for a bank that loads (np.load checks each member's CRC), and gets them."""
    path = self._here(obj_id, kind)
    if not os.path.exists(path):
      return False
    recorded = stored.get('files', {}).get(kind) if isinstance(stored.get('files'), dict) else None
    if recorded is None and kind == '.npz':
      try:
        RefBank.load(path)
      except ValueError as error:
        logging.warning('%s; rendering it again', error)
        return False
      return True
    if recorded is None:  # views of a key file without digests: made again from the bank, which was checked
      return False
    if recorded != file_digest(path):
      logging.warning('%s: its content is not what %s records (a truncated or changed file); %s', path,
                      self._here(obj_id, '.key.json'), 'rendering it again' if kind == '.npz' else 'making it again')
      return False
    return True

  def ensure(self, obj_id: int, mesh: Mesh | None = None, views: bool = False) -> str:
    """Makes the bank of `obj_id` current (and its views file, with `views`); returns its key.

    Current: the key file records this mesh's key, and the digests of the files beside it match what they
    hold (file_digest). A bank or views file that does not match is made again with a warning. For a remote
    folder the check is of the local mirror, after fetching what the remote folder holds under this key; what
    is made or changed here is uploaded."""
    if mesh is not None:
      self._keys.pop(obj_id, None)
    key = self.key(obj_id, mesh)
    remote_key = self._fetch(obj_id, key) if self._local != self.folder else None
    bank_path, views_path, key_path = (self._here(obj_id, kind) for kind in ('.npz', '.views.npy', '.key.json'))
    stored = self._stored(obj_id)
    same_key = stored.get('key') == key
    digests = dict(stored.get('files', {})) if same_key and isinstance(stored.get('files'), dict) else {}
    changed = False
    if not (same_key and (obj_id in self._verified or self._intact(obj_id, '.npz', stored))):
      if stored.get('key') not in (None, key):
        logging.warning('%s: made from another mesh or size than object %d has now; rendering it again',
                        bank_path, obj_id)
      for stale in (key_path, views_path):  # the key first: nothing vouches for the files while they change
        if os.path.exists(stale):
          os.remove(stale)
      self._views.pop(obj_id, None)
      mesh = mesh if mesh is not None else self._load_mesh(obj_id)
      logging.info('rendering the reference bank of object %d (%s) into %s', obj_id, mesh.name, bank_path)
      bank = render_bank(mesh, size=self.image_size, subdivisions=SUBDIVISIONS, distance_factor=DISTANCE_FACTOR)
      if not bank.mask.any():
        raise ValueError(f'{mesh.name or f"object {obj_id}"}: object {obj_id} shows in none of its {len(bank)} '
                         'reference views; its bank is not stored')
      bank.save(bank_path)
      digests, changed = {}, True
    if '.npz' not in digests:
      digests['.npz'], changed = file_digest(bank_path), True
    if views and not (obj_id in self._views or (not changed and self._intact(obj_id, '.views.npy', stored))):
      self._views.pop(obj_id, None)
      shards.save_array(views_path, shards.views_of_bank(RefBank.load(bank_path)))
      digests['.views.npy'], changed = file_digest(views_path), True
    if changed:
      write_json(key_path, {'key': key, 'image_size': self.image_size, 'files': digests,
                            'mesh': mesh.name if mesh is not None else stored.get('mesh', '')})
    if self._local != self.folder and (changed or remote_key != key or
                                       (views and not exists(self.path(obj_id, '.views.npy')))):
      self._upload(obj_id, views or '.views.npy' in digests)
    self._verified.add(obj_id)
    return key

  def bank(self, obj_id: int, mesh: Mesh | None = None) -> RefBank:
    """The current bank of `obj_id` (rendered and stored first where it is missing or stale)."""
    self.ensure(obj_id, mesh)
    return RefBank.load(self._here(obj_id, '.npz'))

  def views(self, obj_id: int):
    """The memory-mapped views (shards.views_dtype) of `obj_id`'s current bank."""
    if obj_id not in self._views:
      self.ensure(obj_id, views=True)
      path = self._here(obj_id, '.views.npy')
      views = shards.open_array(path)
      if views.dtype != shards.views_dtype(self.image_size):
        raise FormatError(f'{path}: views of another size than image_size {self.image_size}')
      self._views[obj_id] = views
    return self._views[obj_id]


def bank_cache(cache_dir: str, dataset_dir: str, size: int) -> BankCache:
  """The banks of a BOP dataset's objects: <cache_dir or DATASET_DIR/mixri_banks>/obj_{id:06d}_{size}px.npz,
  keyed by DATASET_DIR/models/obj_{id:06d}.ply (BankCache).

  A shared cache_dir gets one sub-folder per dataset, so equal object ids of two datasets never collide.
  """
  if cache_dir:
    folder = os.path.join(cache_dir, os.path.basename(os.path.normpath(dataset_dir)))
  else:
    folder = os.path.join(dataset_dir, 'mixri_banks')
  return BankCache(folder, size, lambda obj_id: load_mesh(bop.model_path(dataset_dir, obj_id), scale=bop.MM),
                   suffix=f'_{size}px')


def default_cache_root() -> str:
  """Where the banks of one's own meshes are kept without config.test.bank_cache: $XDG_CACHE_HOME/mixri-jax/banks
  (~/.cache/mixri-jax/banks)."""
  return user_cache_dir('banks')


def mesh_bank(mesh: Mesh, cache_root: str, size: int) -> RefBank:
  """The bank of a mesh of one's own (evaluate/estimator.py, predict):
  CACHE_ROOT/<mesh digest>/obj_000000_{size}px.npz, one folder per mesh content, so that any file or label with
  the same mesh reuses it and an edited mesh is rendered again (BankCache's key)."""
  folder = os.path.join(cache_root or default_cache_root(), mesh.digest[:32])
  return BankCache(folder, size, lambda obj_id: mesh, suffix=f'_{size}px').bank(0, mesh)

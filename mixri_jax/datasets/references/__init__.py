"""An object's reference images, made, kept and chosen in one place, for training and test alike (supp. A.2;
docs/PROTOCOL.md):

  bank.py             the 162-view bank of one mesh (RefBank: rendered, saved, loaded) and its cameras
  cache.py            the one on-disk cache of banks and their views files, keyed by the mesh they were
                      rendered from (BankCache; a BOP dataset's `bank_cache`, one's own mesh's `mesh_bank`)
  selection.py        which S views are the references: FPS (MixRI), a retrieved view and its neighbours
                      (MixRI+), and for training the views MixRI+ would pick
  correspondences.py  the S chosen views with their correspondences (References), at test time

Preparation (datasets/preparation) and evaluation (evaluate/) import it; the training loader reads the views
files it writes through their format alone (datasets/formats/shards.py), never the renderer.
"""
from mixri_jax.datasets.references.bank import RefBank, render_bank, render_views, view_cameras
from mixri_jax.datasets.references.cache import BankCache, bank_cache, default_cache_root, mesh_bank
from mixri_jax.datasets.references.correspondences import References, correspond_views
from mixri_jax.datasets.references.selection import nearest_views, neighbour_views, select_views

__all__ = ['BankCache', 'RefBank', 'References', 'bank_cache', 'correspond_views', 'default_cache_root',
           'mesh_bank', 'nearest_views', 'neighbour_views', 'render_bank', 'render_views', 'select_views',
           'view_cameras']

"""MixRI+ (paper, supplementary A.3; docs/PROTOCOL.md): 4 references per query retrieved from the 162-view bank.

The top-1 bank view by global descriptor (pooled invariant encoder features), plus the 3 views closest to it in
out-of-plane distance; the network is trained with 4 references chosen the same way around the query's true
rotation (an anchor among its 3 closest bank views, then the anchor's 3 nearest neighbours:
data.reference_selection = 'nearest'), so that it learns from references as close to the query as retrieval gives it.
`get_config('cpu')` / `get_config('tiny')` start from those scales instead of the paper's, and
`get_config('cpu_mix:FOLDER')` from configs/cpu_mix.py's recipe on the meshes of FOLDER:
  python eval.py --config configs/mixri_plus.py:cpu --workdir runs/mixri_plus_cpu ...
"""
from configs import cpu, cpu_mix, paper, tiny

_SCALES = {'': paper, 'paper': paper, 'cpu': cpu, 'cpu_mix': cpu_mix, 'tiny': tiny}


def get_config(arg=None):
  scale, _, folder = (arg or '').partition(':')
  if scale not in _SCALES:
    raise ValueError(f'configs/mixri_plus.py: unknown scale {scale!r}; one of paper, cpu, cpu_mix:FOLDER, tiny')
  c = _SCALES[scale].get_config(folder or None)
  c.data.num_refs = 4
  c.test.num_refs = 4
  c.test.reference_selection = 'retrieval'
  c.data.reference_selection = 'nearest'  # trained on references chosen as they are at test time
  c.test.retrieval_neighbours = 3
  return c

"""MixRI+ (paper, supplementary A.3; docs/PROTOCOL.md): 4 references per query retrieved from the 162-view bank.

The top-1 bank view by global descriptor (pooled invariant encoder features), plus the 3 views closest to it in
out-of-plane distance; the network is trained with 4 references chosen the same way around the query's true
rotation (an anchor among its 3 closest bank views, then the anchor's 3 nearest neighbours: data.references =
'nearest'), so that it learns from references as close to the query as retrieval gives it.
`get_config('cpu')` / `get_config('tiny')` start from those scales instead of the paper's:
  python eval.py --config configs/mixri_plus.py:cpu --workdir runs/mixri_plus_cpu ...
"""
from configs import cpu, paper, tiny

_SCALES = {None: paper, 'paper': paper, 'cpu': cpu, 'tiny': tiny}


def get_config(arg=None):
  if arg not in _SCALES:
    raise ValueError(f'configs/mixri_plus.py: unknown scale {arg!r}; one of paper, cpu, tiny')
  c = _SCALES[arg].get_config()
  c.num_refs = 4
  c.eval.num_refs = 4
  c.eval.references = 'retrieval'
  c.data.references = 'nearest'           # trained on references chosen as they are at test time
  c.eval.retrieval_neighbours = 3
  return c

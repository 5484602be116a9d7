"""Evaluation on BOP (paper 4; docs/PROTOCOL.md), in the order the data flows:

  detections.py  ground-truth visible boxes or a CNOS file, restricted to the BOP19 targets
  references.py  the cached 162-view bank, FPS views (MixRI) or retrieved views (MixRI+), correspondences
  onboarding.py  one object ready for inference: model, bank, references, bank descriptors
  batching.py    jitted calls padded to config.eval.batch_sizes (nothing recompiles)
  network.py     params from the trainer's checkpoint; forward pass and encoder as padded batches
  descriptors.py global descriptors (pooled invariant features), retrieval, in-plane angle search
  baseline.py    the retrieval baseline's pose from the matched reference and the box
  oracle.py      ground-truth u0, O0 of a detection (the oracle method, the pictures)
  methods.py     'network' | 'oracle' | 'retrieval' over the crops of one image; PnP and the CSV score
  error_report.py rotation, xy and depth errors and RANSAC inliers per detection, summarised per object
  run.py         evaluate(): the loop over images, per-image time, the BOP19 CSV, its scores and errors
  sweep.py       several config settings in one process, one summary table
"""

"""Evaluation on BOP (paper 4; docs/PROTOCOL.md), in the order the data flows (the banks, the S references and
their correspondences are mixri_jax.datasets.references'):

  detections.py  ground-truth visible boxes or a CNOS file, restricted to the BOP19 targets
  onboarding.py  one object ready for inference: model, bank, references, bank descriptors
  batching.py    jitted calls padded to config.test.batch_sizes (nothing recompiles)
  network.py     params from the trainer's checkpoint; forward pass and encoder as padded batches
  descriptors.py global descriptors (pooled invariant features), retrieval, in-plane angle search
  baseline.py    the retrieval baseline's pose from the matched reference and the box
  oracle.py      ground-truth u0, O0 of a detection (the oracle method, the pictures)
  methods.py     'network' | 'oracle' | 'retrieval' over the crops of one image; PnP and the CSV score
  error_report.py rotation, xy and depth errors and RANSAC inliers per detection, summarised per object
  setup.py       the config checked, the detections read and checked, the objects onboarded
  scenes.py      a scene's ground truth and cameras; the images read in order; the objects' diameters
  grouping.py    images in groups sharing padded batches; the method table; submit one group, solve the last
  writing.py     each group's estimates recorded; the BOP19 CSV and its errors file written, then scored
  run.py         BopEvaluator and evaluate(): one evaluation from those parts; the trainer's BOP evaluation
  sweep.py       the one harness for several evaluations in one process (sweeps, the demo, the accuracy
                 scripts); a sweep's summary table
  estimator.py   PoseEstimator: the same onboarding and pipeline on one's own meshes and images (mixri_jax.predict)
"""

"""Data, in five packages whose imports point one way: `formats` (file layouts) <- `engine` (procedural
synthetic data) and `references` (reference banks, their cache, the S references) <- `preparation` (training
samples into array shards, the embedded data); `input` (the training loader) over `formats` alone."""

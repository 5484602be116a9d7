"""Data: training layouts (MegaPose-GSO, gso_1M), BOP test sets and detections, the synthetic generator, the
prepared shards and the loader."""

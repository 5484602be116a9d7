"""Preparation into array shards (their layout: `datasets.formats.shards`): reference banks (`banks`), samples from a
source layout (`prepare`) and the embedded synthetic data made and prepared on first use (`embedded`). Imports
`datasets.formats` and `datasets.engine`."""

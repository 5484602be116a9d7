"""The one result-table formatter (mixri_jax/evaluate/tables.py): aligned columns, '-' for what is missing, a
failed row's message in place of its numbers."""
from mixri_jax.evaluate.tables import format_table


def test_columns_align_and_missing_values_are_dashes():
  rows = [('MixRI', {'AR': 0.31234, 'seconds': 1.5}), ('baseline (long name)', {'AR': None, 'seconds': 12.25}),
          ('broken', {'failed': 'no checkpoint'})]
  lines = format_table(rows, (('AR', 'AR', 3), ('s', 'seconds', 1), ('n', 'absent', 0)), 'method').splitlines()
  assert lines[0].split() == ['method', 'AR', 's', 'n']
  assert lines[1].split() == ['MixRI', '0.312', '1.5', '-']
  assert lines[2].split() == ['baseline', '(long', 'name)', '-', '12.2', '-']
  assert lines[3] == 'broken                failed: no checkpoint'
  assert len({len(line) for line in lines[:3]}) == 1  # every numeric row as wide as the header

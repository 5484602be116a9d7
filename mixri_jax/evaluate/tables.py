"""Result tables as aligned text, one formatter for all: the sweep's summary (eval.py --sweep), the demo's AR
table and the per-object error report of an evaluation."""


def number(value, digits: int) -> str:
  """`value` with `digits` decimals; '-' where it is None or absent."""
  return '-' if value is None else f'{value:.{digits}f}'


def format_table(rows: list, columns: tuple, first: str) -> str:
  """`rows` ([(label, {key: value})]) as an aligned table: the labels in a left column headed `first`, then a
  column per (header, key, digits) of `columns`, right-aligned, a number shown with `digits` decimals ('-' where
  the row lacks it or holds None; a string as it is). A row whose dict holds 'failed' shows that message instead
  of its numbers."""
  def cell(values, key, digits):
    value = values.get(key)
    return value if isinstance(value, str) else number(value, digits)
  cells = [[cell(values, key, digits) for _, key, digits in columns] for _, values in rows]
  widths = [max([len(header)] + [len(row[i]) for row in cells]) for i, (header, _, _) in enumerate(columns)]
  label_width = max([len(first)] + [len(label) for label, _ in rows])
  lines = ['  '.join([f'{first:{label_width}s}'] + [f'{h:>{w}s}' for (h, _, _), w in zip(columns, widths)])]
  for (label, values), row in zip(rows, cells):
    if 'failed' in values:
      lines.append(f'{label:{label_width}s}  failed: {values["failed"]}')
    else:
      lines.append('  '.join([f'{label:{label_width}s}'] + [f'{c:>{w}s}' for c, w in zip(row, widths)]))
  return '\n'.join(lines)

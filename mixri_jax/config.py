"""Loading experiment configs: `configs/NAME.py[:arg]` files with a `get_config(arg)` function."""
import ast
import importlib.util
import os
import sys

import ml_collections

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(path: str, overrides: dict | None = None) -> ml_collections.ConfigDict:
  """Returns the locked config of `path` ('configs/tiny.py' or 'configs/tiny.py:arg'), with overrides applied.

  Overrides are {'model.dim': 64, ...}; a key that does not exist raises (the config is locked).
  """
  path, _, arg = path.partition(':')
  if not os.path.exists(path):
    raise FileNotFoundError(f'{path}: no such config file')
  if _ROOT not in sys.path:  # configs import each other as `configs.paper`
    sys.path.insert(0, _ROOT)
  spec = importlib.util.spec_from_file_location(f'_config_{os.path.basename(path)[:-3]}', path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  config = module.get_config(arg or None)
  config.lock()
  for key, value in (overrides or {}).items():
    node = config
    *parents, leaf = key.split('.')
    for name in parents:
      node = node[name]
    node[leaf] = value
  return config


def parse_overrides(items: list[str]) -> dict:
  """['model.dim=64', 'eval.method=oracle'] -> {'model.dim': 64, 'eval.method': 'oracle'}: values are Python
  literals where they parse as one, else strings."""
  overrides = {}
  for item in items:
    key, _, value = item.partition('=')
    try:
      overrides[key] = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      overrides[key] = value
  return overrides

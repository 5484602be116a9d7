"""Imports point down (docs/DESIGN.md, "Layers"): geometry, render and the model at the bottom, then data,
training and evaluation, then the entry points. Walks every import of the package, those inside functions too."""
import ast
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The bottom layer: pure geometry, meshes, rendering, the network and the small units built on them. Each unit
# names the bottom units it may import (directly; what those import comes with them).
BOTTOM = {
    'geometry': (), 'mesh': (), 'schema': (), 'config': ('schema',), 'files': (), 'user_errors': ('config',),
    'model': (), 'batch': (),
    'checkpoint_format': ('files',), 'run_store': ('config', 'files'), 'flops': (),
    'render': ('geometry', 'mesh'),
    'correspond': ('geometry',), 'pose': ('geometry',), 'losses': ('model',),
    'vis': ('render', 'files'),
    'refine': ('checkpoint_format', 'files', 'config', 'user_errors', 'geometry', 'render'),
}
# The middle layer: data, the BOP scorer, training and evaluation. Each imports any bottom unit and only the
# middle units named here. Training and evaluation are siblings: neither imports the other.
# `datasets` is five packages (docs/DESIGN.md): file formats <- the synthetic engine and the reference banks <-
# preparation into shards, and the training input over the formats alone (it reads prepared data, never the
# renderer); `datasets` itself is their package and imports none of them.
MIDDLE = {
    'datasets': (),
    'datasets.formats': (),
    'datasets.engine': ('datasets.formats',),
    'datasets.references': ('datasets.formats',),
    'datasets.preparation': ('datasets.engine', 'datasets.references'),
    'datasets.input': ('datasets.formats',),
    'bop': ('datasets.formats',),
    'train': ('datasets.input',),
    'evaluate': ('datasets.preparation', 'bop'),
}
DATASET_PACKAGES = ('formats', 'engine', 'references', 'preparation', 'input')
# Everything else in the package (summary, demo, ...) is an entry point: it may import anything, nothing below
# may import it. Outside the package: train.py, eval.py, data/, bench/.
OUTSIDE = ('configs', 'bench', 'tests')


def _closure(graph, unit):
  seen, stack = set(), [unit]
  while stack:
    for dep in graph[stack.pop()]:
      if dep not in seen:
        seen.add(dep)
        stack.append(dep)
  return seen


def allowed(unit):
  """The units `unit` may import, or None for an entry point (anything)."""
  if unit in BOTTOM:
    return _closure(BOTTOM, unit)
  if unit in MIDDLE:
    return set(BOTTOM) | _closure(MIDDLE, unit)
  return None


def _unit(module):
  """'mixri_jax.evaluate.network' -> 'evaluate'; 'mixri_jax.pose' -> 'pose'; 'mixri_jax.datasets.formats.bop'
  -> 'datasets.formats'."""
  parts = module.split('.')
  if parts[0] == 'mixri_jax' and len(parts) > 2 and parts[1] == 'datasets' and parts[2] in DATASET_PACKAGES:
    return f'datasets.{parts[2]}'
  return parts[1] if parts[0] == 'mixri_jax' and len(parts) > 1 else parts[0]


def _is_module(name):
  """Whether the dotted `name` is a module or package of this repository (mixri_jax.datasets.references)."""
  path = os.path.join(ROOT, *name.split('.'))
  return os.path.isdir(path) or os.path.isfile(path + '.py')


def package_imports():
  """[(file, line, importing unit, imported unit)] for every import of a mixri_jax module (or of configs/, bench/,
  tests/) in the package."""
  found = []
  package = os.path.join(ROOT, 'mixri_jax')
  for folder, _, files in os.walk(package):
    for name in sorted(files):
      if not name.endswith('.py'):
        continue
      path = os.path.join(folder, name)
      importer = _unit('mixri_jax.' + os.path.relpath(path, package)[:-3].replace(os.sep, '.'))
      for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
          modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
          # `from mixri_jax import refine` imports the unit refine and `from mixri_jax.datasets import references`
          # the unit datasets.references (a module or package named); `from mixri_jax.x import y` the unit x.
          modules = [f'{node.module}.{alias.name}' if _is_module(f'{node.module}.{alias.name}') else node.module
                     for alias in node.names]
        else:
          modules = []
        for module in modules:
          if module.split('.')[0] in ('mixri_jax',) + OUTSIDE and module != 'mixri_jax':
            found.append((os.path.relpath(path, ROOT), node.lineno, importer, _unit(module)))
  return found


def upward(imports):
  """The imports of `imports` that go up or sideways to a layer they may not see."""
  bad = []
  for path, line, importer, imported in imports:
    if importer == imported:
      continue
    may = allowed(importer)
    if imported in OUTSIDE or (may is not None and imported not in may):
      bad.append(f'{path}:{line}: {importer} imports {imported}')
  return bad


def test_every_import_of_the_package_points_down():
  imports = package_imports()
  assert len(imports) > 50  # the walk sees the package
  assert upward(imports) == []


def test_the_check_catches_the_imports_that_used_to_run_upward():
  assert upward([('mixri_jax/evaluate/network.py', 13, 'evaluate', 'train'),
                 ('mixri_jax/train/loop.py', 1, 'train', 'evaluate'),
                 ('mixri_jax/datasets/prepare.py', 19, 'datasets', 'evaluate'),
                 ('mixri_jax/geometry/camera.py', 1, 'geometry', 'render'),
                 ('mixri_jax/model/mixri.py', 1, 'model', 'summary'),
                 ('mixri_jax/train/loop.py', 2, 'train', 'configs'),
                 ('mixri_jax/datasets/formats/bop.py', 3, 'datasets.formats', 'datasets.engine'),
                 ('mixri_jax/datasets/preparation/shards.py', 4, 'datasets.preparation', 'datasets.input'),
                 ('mixri_jax/bop/score.py', 5, 'bop', 'datasets.preparation')]) == [
      'mixri_jax/evaluate/network.py:13: evaluate imports train',
      'mixri_jax/train/loop.py:1: train imports evaluate',
      'mixri_jax/datasets/prepare.py:19: datasets imports evaluate',
      'mixri_jax/geometry/camera.py:1: geometry imports render',
      'mixri_jax/model/mixri.py:1: model imports summary',
      'mixri_jax/train/loop.py:2: train imports configs',
      'mixri_jax/datasets/formats/bop.py:3: datasets.formats imports datasets.engine',
      'mixri_jax/datasets/preparation/shards.py:4: datasets.preparation imports datasets.input',
      'mixri_jax/bop/score.py:5: bop imports datasets.preparation']
  assert _unit('mixri_jax.datasets.input.loader') == 'datasets.input' and _unit('mixri_jax.datasets') == 'datasets'
  assert upward([('mixri_jax/demo.py', 1, 'demo', 'train'), ('mixri_jax/evaluate/run.py', 1, 'evaluate', 'bop'),
                 ('mixri_jax/datasets/input/loader.py', 1, 'datasets.input', 'datasets.formats'),
                 ('mixri_jax/datasets/references/bank.py', 1, 'datasets.references', 'render')]) == []


def _project_names(path):
  """[(line, module, name or None)] of every `import mixri_jax...` and `from mixri_jax... import name` in `path`."""
  found = []
  for node in ast.walk(ast.parse(open(path).read(), path)):
    if isinstance(node, ast.Import):
      found += [(node.lineno, alias.name, None) for alias in node.names if alias.name.startswith('mixri_jax')]
    elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or '').startswith('mixri_jax'):
      found += [(node.lineno, node.module, alias.name) for alias in node.names]
  return found


def test_every_script_outside_the_package_imports_what_exists():
  """The entry points, data/ and bench/ name only modules and names the package has: a script is not run by the
  tests, so a module moved or a function renamed would otherwise break it unseen."""
  import importlib
  scripts = [os.path.join(ROOT, name) for name in ('train.py', 'train_refiner.py', 'eval.py')]
  for folder in ('data', 'bench', os.path.join('bench', 'accuracy')):
    scripts += sorted(os.path.join(ROOT, folder, name) for name in os.listdir(os.path.join(ROOT, folder))
                      if name.endswith('.py'))
  def unresolved(module, name):
    """Why `from module import name` (`import module` where name is None) fails, or None where it works or
    fails only for an optional extra's dependency (apache_beam, torch) this environment lacks."""
    try:
      if name is not None and not hasattr(importlib.import_module(module), name):
        importlib.import_module(f'{module}.{name}')  # a submodule not imported yet
      elif name is None:
        importlib.import_module(module)
    except ModuleNotFoundError as error:
      return str(error) if (error.name or '').startswith('mixri_jax') else None
    return None

  missing = [f'{os.path.relpath(path, ROOT)}:{line}: {why}' for path in scripts
             for line, module, name in _project_names(path) if (why := unresolved(module, name))]
  # The shell scripts' inline Python (`python -c "from mixri_jax... import ..."`) too.
  shells = [os.path.join(ROOT, folder, name) for folder in ('bench', os.path.join('bench', 'accuracy'))
            for name in sorted(os.listdir(os.path.join(ROOT, folder))) if name.endswith('.sh')]
  for path in shells:
    for number, text in enumerate(open(path), start=1):
      if (found := re.match(r'\s*from (mixri_jax[\w.]*) import ([\w, ]+)$', text)):
        missing += [f'{os.path.relpath(path, ROOT)}:{number}: {why}' for name in found.group(2).split(',')
                    if (why := unresolved(found.group(1), name.strip()))]
  assert len(scripts) > 20 and len(shells) > 5 and missing == []

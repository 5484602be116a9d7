"""What a train.py run of the tiny config costs before and beside its steps (docs/BENCHMARKS.md, "The test suite").

  python bench/bench_train_runs.py

1. A 48-step run (tests/train_runs.py's settings): as a subprocess (twice: the second loads the first's programs
   from the compilation cache), in this process with a fresh recipe (the train step traced and lowered again),
   and in this process with the recipe of the run before (nothing traced or compiled again: train/step.py's
   recipes); wall seconds each.
2. 5-step runs in subprocesses on one device, four devices, two processes and two processes of two devices each,
   twice each (the second with the first's programs in the compilation cache); CPU seconds of the processes.

Every run compiles into one fresh persistent compilation cache, with XLA's quick compilations, as the tests'
runs do. The last line printed is one JSON object.
"""
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, 'tests')]
os.environ.setdefault('JAX_PLATFORMS', 'cpu')

import jax  # noqa: E402

import train_runs as runs  # noqa: E402  (the tests' settings and runners)
from mixri_jax.train import step  # noqa: E402


def _children_cpu() -> float:
  used = resource.getrusage(resource.RUSAGE_CHILDREN)
  return used.ru_utime + used.ru_stime


def _subprocess(workdir, cache, settings=None, devices=1):
  done = subprocess.run(runs.command(workdir, settings), env=runs.env(cache, devices), cwd=ROOT,
                        capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]


def _timed(run) -> tuple[float, float]:
  """(wall seconds, CPU seconds of the subprocesses) of run(a fresh workdir)."""
  cpu, wall = _children_cpu(), time.perf_counter()
  run(tempfile.mkdtemp(prefix='bench-train-run-'))
  return round(time.perf_counter() - wall, 1), round(_children_cpu() - cpu, 1)


def main():
  cache = tempfile.mkdtemp(prefix='bench-train-cache-')
  for option, value in (('jax_compilation_cache_dir', cache), ('jax_persistent_cache_min_compile_time_secs', 0.0),
                        ('jax_persistent_cache_min_entry_size_bytes', 0)):
    jax.config.update(option, value)
  report = {'subprocess_s': [_timed(lambda w: _subprocess(w, cache))[0] for _ in range(2)]}
  step._recipe.cache_clear()  # pylint: disable=protected-access  (a fresh recipe: traced and compiled again)
  report['in_process_new_recipe_s'] = _timed(runs.train_here)[0]
  report['in_process_shared_recipe_s'] = _timed(runs.train_here)[0]
  multi = {'one_device': lambda w: _subprocess(w, cache, runs.SHORT),
           'four_devices': lambda w: _subprocess(w, cache, runs.SHORT, devices=4),
           'two_processes': lambda w: runs.train_two_processes(w, cache, runs.SHORT),
           'two_processes_of_two_devices': lambda w: runs.train_two_processes(w, cache, runs.SHORT, devices=2)}
  for name, run in multi.items():
    report[f'{name}_cpu_s'] = [_timed(run)[1] for _ in range(2)]
    print(name, report[f'{name}_cpu_s'], flush=True)
  print(json.dumps(report))


if __name__ == '__main__':
  main()

# Two commands set everything up on a fresh machine: `make demo` and `make test`. `make test-fast` leaves out the
# tests marked slow (@pytest.mark.slow), for the edit-test loop: 126 s on two cores (make test: 421 s) at the latest
# measurement (docs/BENCHMARKS.md, "The test suite"). -rs prints why a test skipped.
# Both run the test files on TEST_WORKERS processes (pytest-xdist; a file's tests stay together, sharing their
# module fixtures); TEST_WORKERS=0 runs them in this process. Three processes on two cores beat two (951 s against
# 1,119 s for make test, docs/BENCHMARKS.md): much of each test is single-threaded (tracing, starting processes).
# Both (re)build the virtual environment in .venv/ from the pinned dependencies first (requirements.lock, the
# oldest supported versions). `make test-newest` runs the tests `test-fast` runs on the newest supported
# releases (requirements-newest.lock, resolved on Python 3.12) in .venv-newest/, with python3.12 from PATH or
# pyenv: PYTHON_NEWEST=... names another. `make test-beam` runs the Apache Beam pipeline's tests (which skip
# elsewhere) in .venv-beam/, built from requirements-beam.lock: the `beam` extra on the main Python, at the
# versions Beam accepts (protobuf and python-dateutil below those of requirements.lock).
# CI runs `make test`, `make test-newest` and `make test-beam`.
PYTHON ?= python3
# JAX 0.11 and newer need Python 3.12 or newer.
PYTHON_NEWEST ?= $(shell python3.12 -c 'import sys; print(sys.executable)' 2>/dev/null || \
  ls -d "$$(pyenv root 2>/dev/null)"/versions/3.12*/bin/python3.12 2>/dev/null | tail -n 1)
VENV_NEWEST := .venv-newest
NEWEST_STAMP := $(VENV_NEWEST)/.installed-test
VENV_BEAM := .venv-beam
BEAM_STAMP := $(VENV_BEAM)/.installed-test
BEAM_TESTS := tests/test_datasets_beam.py
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
TEST_WORKERS ?= 3
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

.PHONY: venv test test-fast test-newest test-beam demo bench clean

$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c requirements.lock -e .
	touch $(STAMP)

# The tests also compile for a TPU slice ahead of time, which needs libtpu (the `aot` extra).
$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install -q -c requirements.lock -e '.[test,aot]'
	touch $(TEST_STAMP)

venv: $(STAMP)

test: $(TEST_STAMP)
	$(PY) -m pytest tests -rs $(XDIST)

test-fast: $(TEST_STAMP)
	$(PY) -m pytest tests -rs -m 'not slow' $(XDIST)

$(NEWEST_STAMP): pyproject.toml requirements-newest.lock
	@test -n "$(PYTHON_NEWEST)" || { echo 'make test-newest: no python3.12 found; set PYTHON_NEWEST'; exit 1; }
	$(PYTHON_NEWEST) -m venv $(VENV_NEWEST)
	$(VENV_NEWEST)/bin/python -m pip install -q --upgrade pip
	$(VENV_NEWEST)/bin/python -m pip install -q -c requirements-newest.lock -e '.[test,aot]'
	touch $(NEWEST_STAMP)

test-newest: $(NEWEST_STAMP)
	$(VENV_NEWEST)/bin/python -m pytest tests -rs -m 'not slow' $(XDIST)

$(BEAM_STAMP): pyproject.toml requirements-beam.lock
	$(PYTHON) -m venv $(VENV_BEAM)
	$(VENV_BEAM)/bin/python -m pip install -q --upgrade pip
	$(VENV_BEAM)/bin/python -m pip install -q -c requirements-beam.lock -e '.[test,beam]'
	touch $(BEAM_STAMP)

test-beam: $(BEAM_STAMP)
	$(VENV_BEAM)/bin/python -m pytest $(BEAM_TESTS) -rs

demo: $(STAMP)
	$(PY) -m mixri_jax.demo

clean:
	rm -rf $(VENV) $(VENV_NEWEST) $(VENV_BEAM) *.egg-info

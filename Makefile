# The two commands of the README: `make test` and `make demo`. Each one creates .venv when
# it is missing and (re)installs from requirements.lock and requirements-nodeps.txt only when
# pyproject.toml or one of them changed, so a second run starts within seconds.
PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python

.PHONY: test test-fast lint format demo bench setup clean

setup: $(STAMP)

# requirements-nodeps.txt: pinned packages whose published metadata conflicts with the lock
# (openpi-client asks for numpy<2), installed without their dependencies after it.
$(STAMP): pyproject.toml requirements.lock requirements-nodeps.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -r requirements-nodeps.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# Two pytest workers: XLA compiles single-threaded, so two workers keep both cores busy (each
# worker has its own 2 host devices). Work goes out in groups (a file, or one long test),
# longest first (tests/conftest.py); the 25 slowest calls are listed at the end of every run.
PYTEST_WORKERS ?= 2
PYTEST_ARGS := tests -q -n $(PYTEST_WORKERS) --dist loadgroup --no-loadscope-reorder --durations=25
test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

# Local iteration: everything but the tests marked slow.
test-fast: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS) -m "not slow"

# ruff: the format check, then the lint rules of pyproject.toml (pyflakes, pycodestyle, import
# order, bugbear, pyupgrade, simplify, comprehensions, performance, ruff's own rules, no blanket
# noqa / type: ignore, blind excepts named); pyright in basic mode on tau0_jax, data_pipeline,
# experiments and tests. Each must report nothing.
lint: $(STAMP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pyright

# Rewrite the sources in ruff's format and apply its safe fixes.
format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

demo: $(STAMP)
	$(PY) -m tau0_jax.demo

bench: $(STAMP)
	$(PY) experiments/bench/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache .test-cache

# Set-up and the README's commands.
#   make train      the default training run; installs the package alone (no Ray, no Gymnasium)
#   make test       everything CI runs: installs the package with its test, ray and gym extras
#   make test-fast  the fast tier of the tests (not the `slow` ones), for the development loop
# TORCH is the pip requirement used to pre-install PyTorch before the package.
# The default lets pip pick a build for this machine; on a CPU-only machine that
# has a local CPU wheel (as CI does) use e.g. `make test TORCH=torch==2.13.0`.
# Each set of requirements has its own stamp, so `make train` then `make test` adds the extras.
# JOBS is the number of pytest-xdist workers (test files with module-scoped fixtures stay in one).
PYTHON ?= python3
JOBS ?= 2
VENV ?= .venv
TORCH ?= torch
PY := $(VENV)/bin/python

.PHONY: setup setup-test train test test-fast bench clean

$(VENV)/.venv-created:
	$(PYTHON) -m venv $(VENV)
	touch $@

$(VENV)/.torch: $(VENV)/.venv-created
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH)"
	touch $@

# The package alone: what the default run needs.
$(VENV)/.installed: pyproject.toml $(VENV)/.torch
	$(PY) -m pip install -q -e .
	touch $@

# The package with the extras the whole test suite needs.
$(VENV)/.installed-test: pyproject.toml $(VENV)/.torch
	$(PY) -m pip install -q -e ".[test,ray,gym]"
	touch $@

setup: $(VENV)/.installed

setup-test: $(VENV)/.installed-test

train: setup
	$(PY) train.py

test: setup-test
	$(PY) -m pytest -n $(JOBS) --dist loadgroup

test-fast: setup-test
	$(PY) -m pytest -m "not slow" -n $(JOBS) --dist loadgroup

bench: setup
	$(PY) bench/env_throughput.py

clean:
	rm -rf $(VENV) runs plots

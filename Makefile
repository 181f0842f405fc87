# Set-up and the two README commands.
# TORCH is the pip requirement used to pre-install PyTorch before the package.
# The default lets pip pick a build for this machine; on a CPU-only machine that
# has a local CPU wheel (as CI does) use e.g. `make test TORCH=torch==2.13.0`.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch
PY := $(VENV)/bin/python

.PHONY: setup train test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[test,ray,gym]"
	touch $@

setup: $(VENV)/.installed

train: setup
	$(PY) train.py

test: setup
	$(PY) -m pytest

bench: setup
	$(PY) bench/env_throughput.py

clean:
	rm -rf $(VENV) runs plots

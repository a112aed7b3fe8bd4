# Every target does its own set-up on a fresh machine: a .venv with torch 2.13.0 (CPU wheel on
# this disk; any other torch request pulls a multi-GB CUDA build) installed first, then this
# package in editable mode with its dev extra.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
PRESET ?= quick
OUT ?= results

.PHONY: setup test demo bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -n 2 -q

bench: $(STAMP)
	$(PY) benchmarks/throughput.py --out benchmarks/results

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache

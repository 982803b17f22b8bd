# Two commands for a fresh machine:  `make serve`  and  `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed
SERVE_STAMP := $(VENV)/.installed-serve

.PHONY: serve test test-fast install install-serve bench

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

## What serving needs only: the client and the service, no torch, no trainer extras
$(SERVE_STAMP): pyproject.toml clients/python/pyproject.toml | $(VENV)/bin/python
	$(PIP) install --quiet -e clients/python -e .
	touch $(SERVE_STAMP)

## Everything: the trainer (torch; pip's configuration picks the build, see the README) and the test tools too
$(STAMP): pyproject.toml clients/python/pyproject.toml | $(VENV)/bin/python
	$(PIP) install --quiet -e clients/python -e '.[train,dev]'
	$(PY) -c "import torch; print('torch', torch.__version__, 'CUDA ' + torch.version.cuda if torch.version.cuda else 'CPU-only')"
	touch $(STAMP) $(SERVE_STAMP)

install: $(STAMP)

install-serve: $(SERVE_STAMP)

## Start the service with the shipped model on http://127.0.0.1:8000
serve: $(SERVE_STAMP)
	$(VENV)/bin/ganplan serve

## The whole suite, slow end-to-end and container tests included (what CI runs)
test: $(STAMP)
	bash scripts/run_tests.sh

## The fast suite only
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not container"

bench: $(STAMP)
	$(PY) -m benchmarks.run --quick

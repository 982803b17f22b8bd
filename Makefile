# Two commands for a fresh machine:  `make serve`  and  `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed

.PHONY: serve test test-fast install bench

$(STAMP): pyproject.toml clients/python/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -e clients/python -e '.[train,dev]'
	touch $(STAMP)

install: $(STAMP)

## Start the service with the shipped model on http://127.0.0.1:8000
serve: $(STAMP)
	$(VENV)/bin/ganplan serve

## The whole suite, slow end-to-end and container tests included (what CI runs)
test: $(STAMP)
	bash scripts/run_tests.sh

## The fast suite only
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not container"

bench: $(STAMP)
	$(PY) -m benchmarks.run --quick

#!/usr/bin/env bash
# The client's unit tests on the oldest dependency versions clients/python/pyproject.toml claims
# (numpy 1.26, pydantic 2.5, httpx 0.25, pillow 10.0, anyio 3.7), in a throw-away venv.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=$(mktemp -d)/venv
"$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install -q "numpy==1.26.4" "pydantic==2.5.3" "httpx==0.25.2" "pillow==10.0.1" "anyio==3.7.1" \
    pytest ./clients/python
WORK=$(mktemp -d)
mkdir -p "$WORK/tests" && touch "$WORK/tests/__init__.py" && cp tests/test_client_unit.py "$WORK/tests/"
cd "$WORK" && "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/test_client_unit.py

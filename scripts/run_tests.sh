#!/usr/bin/env bash
# Runs the whole test suite; pytest's exit code 5 ("no tests collected") is a failure.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
# numba's kernels compiled (or loaded from its cache) once, before the tests: the test servers' workers then load
# them from the cache, where each compiling them afresh at once (~3 min on 2 cores) would crowd its start-up timeout
"$PY" -c "from service.pipeline import Pipeline; Pipeline.load()" || { echo "error: the pipeline does not load" >&2; exit 1; }
"$PY" -m pytest -q "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "error: pytest collected no tests" >&2
  exit 1
fi
exit "$rc"

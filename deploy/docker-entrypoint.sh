#!/bin/sh
# Entrypoint of the GANPlan image. numba needs a writable cache directory (the root
# filesystem may be read-only): seed $NUMBA_CACHE_DIR from the cache compiled at build
# time, which halves each worker's start-up, then run the command (default: ganplan serve).
set -e
if [ -n "${NUMBA_CACHE_DIR:-}" ] && [ ! -e "$NUMBA_CACHE_DIR" ] && [ -d /opt/ganplan/numba-cache ]; then
    mkdir -p "$NUMBA_CACHE_DIR" && cp -R /opt/ganplan/numba-cache/. "$NUMBA_CACHE_DIR"/ || true
fi
exec "$@"

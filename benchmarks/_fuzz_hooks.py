"""schemathesis hooks for the deep pass of ``benchmarks.fuzz`` (loaded through SCHEMATHESIS_HOOKS):
every generated body goes through :func:`benchmarks._fuzz_deep.deepen`."""

from __future__ import annotations

import schemathesis

from benchmarks._fuzz_deep import deepen


@schemathesis.hook
def map_body(context, body):
    return deepen(body)

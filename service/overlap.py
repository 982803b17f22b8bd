"""Work a request can run beside the rest: on an executor when the caller has one, else in place.

``beside(pool, fn, *args)`` returns something with a future's ``result()`` either way, so the caller
reads the result where it needs it and does not care which thread computed it (``PipelineConfig.overlap``).
"""

from __future__ import annotations

from concurrent.futures import Executor, Future
from typing import Any, Callable


class _Done:
    """A result computed in place, with a future's ``result()``."""

    def __init__(self, value: Any):
        self._value = value

    def result(self) -> Any:
        return self._value


def beside(pool: Executor | None, fn: Callable[..., Any], *args: Any) -> Future | _Done:
    """``fn(*args)`` submitted to ``pool``, or run now when pool is None; ``.result()`` gives its value (and
    raises what it raised)."""
    return pool.submit(fn, *args) if pool is not None else _Done(fn(*args))


__all__ = ["beside"]

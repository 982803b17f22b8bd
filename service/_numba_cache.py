"""numba's on-disk cache checks only a kernel's own source file: a kernel that calls compiled functions of
another module keeps their old code after that module changes. ``drop_stale`` removes a module's cache index
files older than any file it depends on, so its kernels compile again on their next call."""

from __future__ import annotations

import os
from pathlib import Path


def drop_stale(cache_dir: str | os.PathLike, module: str, deps: list[str | os.PathLike]) -> int:
    """Remove ``<module>.*.nbi`` in cache_dir older than the newest of ``deps`` (source files); returns how
    many. Missing files, a missing directory and a read-only cache are left as they are (nothing to do there:
    an installed package's sources do not change under its cache)."""
    try:
        newest = max(os.stat(d).st_mtime for d in deps)
        index = list(Path(cache_dir).glob(f"{module}.*.nbi"))
    except (OSError, ValueError):
        return 0
    dropped = 0
    for p in index:
        try:
            if p.stat().st_mtime < newest:
                p.unlink()
                dropped += 1
        except OSError:
            pass
    return dropped


def drop_stale_of(dispatcher, module_file: str, deps: list[str]) -> int:
    """``drop_stale`` for the module of a cached numba ``dispatcher`` defined in ``module_file``; ``deps``:
    the modules' files (beside module_file) whose compiled functions it calls."""
    cache = getattr(dispatcher, "_cache", None)
    path = getattr(cache, "_cache_path", None)
    if path is None:
        return 0
    here = Path(module_file).resolve().parent
    return drop_stale(path, Path(module_file).stem, [here / d for d in deps])

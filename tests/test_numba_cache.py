"""service._numba_cache: a kernel module's numba index files older than a module it calls are dropped."""

from __future__ import annotations

import os
from pathlib import Path

from service import _grow, _pairs, _primitives, carve
from service._numba_cache import drop_stale


def _touch(path: Path, mtime: float) -> Path:
    path.write_text("x")
    os.utime(path, (mtime, mtime))
    return path


def test_index_files_older_than_a_dependency_are_dropped_and_the_rest_kept(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    old = _touch(cache / "_grow.grow-120.py311.nbi", 1000.0)
    new = _touch(cache / "_grow._motion-80.py311.nbi", 3000.0)
    data = _touch(cache / "_grow.grow-120.py311.1.nbc", 1000.0)  # the data files stay: numba rewrites them
    other = _touch(cache / "_prepass.prepass-600.py311.nbi", 1000.0)  # another module's: not ours to judge
    dep = _touch(tmp_path / "_prepass.py", 2000.0)
    assert drop_stale(cache, "_grow", [dep]) == 1
    assert not old.exists() and new.exists() and data.exists() and other.exists()
    assert drop_stale(cache, "_grow", [dep]) == 0


def test_a_missing_cache_or_dependency_is_nothing_to_do(tmp_path):
    assert drop_stale(tmp_path / "none", "_grow", [tmp_path / "x.py"]) == 0
    assert drop_stale(tmp_path, "_grow", []) == 0


def test_the_kernel_modules_find_their_cache_directory():
    """The guard reads numba's own cache path for a dispatcher: on the pinned numba it exists (a numba that
    moved it would make the guard a silent no-op, so this fails instead)."""
    for dispatcher in (_grow.grow, _pairs.resolve_pairs, _primitives.body_near, carve._touch):
        assert dispatcher._cache._cache_path

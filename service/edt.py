"""Exact squared Euclidean distance transform of a voxel grid, in lattice units, compiled.

``squared_distance(seen)`` gives, for every cell, the squared distance (in cells, an exact integer held
in float64) from its centre to the nearest ``seen`` cell's centre: the separable algorithm of
Felzenszwalb & Huttenlocher (2012, "Distance Transforms of Sampled Functions"), one pass along each axis,
O(cells). It replaces SciPy's ``distance_transform_edt`` where only a threshold on the distance is wanted:
the same nearest distance without the feature transform, several times faster on perception's grids.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_FAR = 1e18  # "no seen cell on this line yet": larger than any squared distance on a grid


@njit(cache=True, nogil=True)
def _envelope(f, n, d, v, z):
    """1-D squared distance transform of the sampled function f[0:n] -> d[0:n] (v, z: scratch of n and n + 1)."""
    k = 0
    v[0] = 0
    z[0] = -np.inf
    z[1] = np.inf
    first = 0
    while first < n and f[first] >= _FAR:
        first += 1
    if first == n:  # nothing on this line
        for q in range(n):
            d[q] = _FAR
        return
    v[0] = first
    for q in range(first + 1, n):
        if f[q] >= _FAR:
            continue
        s = ((f[q] + q * q) - (f[v[k]] + v[k] * v[k])) / (2.0 * q - 2.0 * v[k])
        while s <= z[k]:
            k -= 1
            s = ((f[q] + q * q) - (f[v[k]] + v[k] * v[k])) / (2.0 * q - 2.0 * v[k])
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        r = q - v[k]
        d[q] = r * r + f[v[k]]


@njit(cache=True, nogil=True)
def _squared_distance(seen, out):
    nx, ny, nz = seen.shape
    m = max(nx, ny, nz)
    f = np.empty(m)
    d = np.empty(m)
    v = np.empty(m, np.int64)
    z = np.empty(m + 1)
    # along z: the nearest seen cell on each line, two sweeps
    for i in range(nx):
        for j in range(ny):
            last = -1
            for k in range(nz):
                if seen[i, j, k]:
                    last = k
                out[i, j, k] = _FAR if last < 0 else float((k - last) * (k - last))
            last = -1
            for k in range(nz - 1, -1, -1):
                if seen[i, j, k]:
                    last = k
                if last >= 0:
                    r = float((last - k) * (last - k))
                    if r < out[i, j, k]:
                        out[i, j, k] = r
    # along y, then x: lower envelopes of parabolas (x as the middle axis of a transposed view)
    _envelopes(out, f, d, v, z)
    _envelopes(out.transpose(1, 0, 2), f, d, v, z)


@njit(cache=True, nogil=True)
def _envelopes(a, f, d, v, z):
    """Every line a[i, :, k] replaced by its 1-D squared distance transform (f, d, v, z: scratch)."""
    n0, n1, n2 = a.shape
    for i in range(n0):
        for k in range(n2):
            for j in range(n1):
                f[j] = a[i, j, k]
            _envelope(f, n1, d, v, z)
            for j in range(n1):
                a[i, j, k] = d[j]


def squared_distance(seen: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) float64: squared distance in cells from each cell's centre to the nearest True cell of
    ``seen`` (nx, ny, nz) bool; 1e18 everywhere when there is none."""
    seen = np.ascontiguousarray(seen, np.bool_)
    out = np.empty(seen.shape, np.float64)
    if seen.size:
        _squared_distance(seen, out)
    return out


def within(seen: np.ndarray, reach: float, vs: float) -> np.ndarray:
    """(nx, ny, nz) bool: the cells whose centres lie within ``reach`` metres of a ``seen`` cell's centre
    (cells of edge ``vs``), exactly: squared lattice distance <= (reach / vs)^2."""
    return squared_distance(seen) <= (reach / vs) ** 2

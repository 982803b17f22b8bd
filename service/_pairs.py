"""Compiled (numba) exact body-vs-body test: the triangles of the arm's child spheres vs a triangle grid.

FCL's mesh-mesh ``collide`` reports a contact exactly when two triangles of
the meshes intersect, so this decides the same thing without FCL. For a pair
of bodies the pre-pass could not clear, the query body's (a moving arm body)
child spheres that may touch the other body are visited likeliest first;
each child's triangles come in spatially sorted runs of 12 with a bounding
sphere. The other body's triangles sit in a uniform grid in its own frame
(7.5 mm cells, each split 3 x 3 x 3 into sub-cells with an occupancy bit
mask; built once per mesh). A run whose sphere meets no occupied sub-cell is
skipped; each triangle of the others, posed, is tested (boxes, then
separating axes) against the grid triangles that share a sub-cell with its
box. First hit wins.

Why this finds every contact: a contact point p lies in some child sphere c
of the query body (the children cover its surface) and on a query triangle
that meets c (so it is in c's list and in one of c's runs); p is also on a
triangle of the other body, which is registered in the cell and sub-cell
holding p, and that sub-cell lies in the run's and the triangle's boxes.

Safety margin: two triangles count as touching when no axis separates them
by more than TOUCH (10 micrometres, see ``tri_tri``); every filter on the
way is widened by it. A state may thus be called "collision" where FCL finds
a gap of at most 10 um; never "free" where the meshes intersect.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._numba_cache import drop_stale_of
from ._prepass import _arm_lower, _lookup, _matmul, _may_touch, _rigid_inverse, _tri_cube

TOUCH = 1e-5  # metres: gaps below this count as contact (conservative, well above float error)
CELL = 0.0075  # metres: triangle grid cell (a query triangle's sphere meets 1-8 cells)


# ----------------------------------------------------------------------------- build (once per mesh)


# Each cell is split 3 x 3 x 3; bit (sx * 9 + sy * 3 + sz) of a 27-bit mask marks a sub-cell a
# triangle meets. Masks of the sub-cells with one x (y, z) index: these units shifted by s * stride.
_UX, _UY, _UZ = 0x1FF, 0x1C0E07, 0x1249249


def _axis_table(unit: int, stride: int) -> np.ndarray:
    out = np.zeros((3, 3), np.int64)
    for a in range(3):
        for b in range(a, 3):
            for t in range(a, b + 1):
                out[a, b] |= unit << (stride * t)
    return out


# _MX[a, b]: sub-cells with x index in [a, b] (likewise y, z): three lookups make a box's mask
_MX, _MY, _MZ = _axis_table(_UX, 9), _axis_table(_UY, 3), _axis_table(_UZ, 1)


@njit(cache=True, nogil=True, inline="always")
def _range_mask(a0, a1, b0, b1, c0, c1):
    """27-bit mask of sub-cells with x index in [a0, a1], y in [b0, b1], z in [c0, c1] (each in 0..2)."""
    return _MX[a0, a1] & _MY[b0, b1] & _MZ[c0, c1]


@njit(cache=True, nogil=True)
def _grid_cells(tris, lo, h, dims, counts_only, start, cells, emask):
    """Pass 1 (counts_only): per cell, how many triangles meet it; pass 2: fill ``cells`` from ``start``
    and each entry's sub-cell mask ``emask``."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    fill = start.copy() if not counts_only else start
    hh = 0.5 * h + TOUCH
    hs = h / 6.0 + TOUCH
    for t in range(tris.shape[0]):
        i0 = max(int(np.floor((min(tris[t, 0, 0], tris[t, 1, 0], tris[t, 2, 0]) - TOUCH - lo[0]) / h)), 0)
        i1 = min(int(np.floor((max(tris[t, 0, 0], tris[t, 1, 0], tris[t, 2, 0]) + TOUCH - lo[0]) / h)), nx - 1)
        j0 = max(int(np.floor((min(tris[t, 0, 1], tris[t, 1, 1], tris[t, 2, 1]) - TOUCH - lo[1]) / h)), 0)
        j1 = min(int(np.floor((max(tris[t, 0, 1], tris[t, 1, 1], tris[t, 2, 1]) + TOUCH - lo[1]) / h)), ny - 1)
        k0 = max(int(np.floor((min(tris[t, 0, 2], tris[t, 1, 2], tris[t, 2, 2]) - TOUCH - lo[2]) / h)), 0)
        k1 = min(int(np.floor((max(tris[t, 0, 2], tris[t, 1, 2], tris[t, 2, 2]) + TOUCH - lo[2]) / h)), nz - 1)
        for i in range(i0, i1 + 1):
            cx = lo[0] + (i + 0.5) * h
            for j in range(j0, j1 + 1):
                cy = lo[1] + (j + 0.5) * h
                for k in range(k0, k1 + 1):
                    cz = lo[2] + (k + 0.5) * h
                    if not _tri_cube(tris[t, 0, 0] - cx, tris[t, 0, 1] - cy, tris[t, 0, 2] - cz,
                                     tris[t, 1, 0] - cx, tris[t, 1, 1] - cy, tris[t, 1, 2] - cz,
                                     tris[t, 2, 0] - cx, tris[t, 2, 1] - cy, tris[t, 2, 2] - cz, hh):
                        continue
                    c = (i * ny + j) * nz + k
                    if counts_only:
                        start[c + 1] += 1
                        continue
                    m = 0
                    for sx in range(3):
                        ux = cx + (sx - 1) * h / 3.0
                        for sy in range(3):
                            uy = cy + (sy - 1) * h / 3.0
                            for sz in range(3):
                                uz = cz + (sz - 1) * h / 3.0
                                if _tri_cube(tris[t, 0, 0] - ux, tris[t, 0, 1] - uy, tris[t, 0, 2] - uz,
                                             tris[t, 1, 0] - ux, tris[t, 1, 1] - uy, tris[t, 1, 2] - uz,
                                             tris[t, 2, 0] - ux, tris[t, 2, 1] - uy, tris[t, 2, 2] - uz, hs):
                                    m |= 1 << (sx * 9 + sy * 3 + sz)
                    cells[fill[c]] = t
                    emask[fill[c]] = m
                    fill[c] += 1


def triangle_grid(tris: np.ndarray, h: float = CELL) -> tuple[np.ndarray, ...]:
    """Uniform grid of a mesh's triangles (T, 3, 3) in its own frame.

    Returns lo (3,), dims (3,) int64, start (nx*ny*nz + 1,) int64, cells (M,) int32,
    emask (M,) uint32 and cmask (nx*ny*nz,) uint32: cell (i, j, k) spans lo + [i, i+1) * h ...
    and holds triangles cells[start[c]:start[c+1]], c = (i * ny + j) * nz + k (every
    triangle that meets the cell grown by TOUCH); emask: which of the entry's 27 sub-cells
    (grown by TOUCH) the triangle meets, cmask: their union per cell.
    """
    tris = np.ascontiguousarray(tris, np.float64)
    lo = tris.reshape(-1, 3).min(0) - h
    dims = (np.floor((tris.reshape(-1, 3).max(0) + h - lo) / h).astype(np.int64) + 1)
    start = np.zeros(int(np.prod(dims)) + 1, np.int64)
    _grid_cells(tris, lo, h, dims, True, start, np.zeros(1, np.int32), np.zeros(1, np.uint32))
    np.cumsum(start, out=start)
    cells = np.empty(int(start[-1]), np.int32)
    emask = np.zeros(int(start[-1]), np.uint32)
    _grid_cells(tris, lo, h, dims, False, start, cells, emask)
    owner = np.repeat(np.arange(len(start) - 1), np.diff(start))
    cmask = np.zeros(len(start) - 1, np.uint32)
    np.bitwise_or.at(cmask, owner, emask)
    return lo, dims, start, cells, emask, cmask


def chunk_runs(tris: np.ndarray, toff: np.ndarray, tidx: np.ndarray, size: int = 12
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each child's triangle list (CSR toff (C+1,), tidx into tris (T, 3, 3)) sorted along a Morton curve
    and cut into runs of ``size`` with a bounding sphere each.

    Returns tidx reordered (same CSR), chunks (U, 11): centre, radius (+ TOUCH), first and end
    position in tidx, then a slab holding the run's triangles: unit normal n (the vertices' axis of least
    spread) and the least and most n . x over its vertices (less / plus SLAB_PAD); and offsets (C+1,):
    child j's runs are chunks[offsets[j]:offsets[j+1]].
    """
    child = np.repeat(np.arange(len(toff) - 1), np.diff(toff))
    cent = tris[tidx].mean(1)
    q = np.clip(((cent - cent.min(0)) / 0.001).astype(np.int64), 0, 1023)  # 1 mm cells, 10 bits an axis
    code = np.zeros(len(q), np.int64)
    for bit in range(10):
        for d in range(3):
            code |= ((q[:, d] >> bit) & 1) << (3 * bit + d)
    order = np.lexsort((code, child))
    tidx = tidx[order]
    pos = np.arange(len(tidx)) - toff[child]
    run = np.r_[0, np.cumsum((np.diff(toff) + size - 1) // size)]  # runs per child (ceil), cumulated
    rid = run[child] + pos // size  # child is sorted already (lexsort's primary key)
    n_runs = int(run[-1])
    first = np.full(n_runs, len(tidx), np.int64)
    np.minimum.at(first, rid, np.arange(len(tidx)))
    end = np.zeros(n_runs, np.int64)
    np.maximum.at(end, rid, np.arange(len(tidx)) + 1)
    v = tris[tidx]  # (R, 3, 3)
    lo = np.full((n_runs, 3), np.inf)
    hi = np.full((n_runs, 3), -np.inf)
    np.minimum.at(lo, rid, v.min(1))
    np.maximum.at(hi, rid, v.max(1))
    c = 0.5 * (lo + hi)
    rad = np.zeros(n_runs)
    np.maximum.at(rad, rid, np.linalg.norm(v - c[rid][:, None], axis=2).max(1))
    # a run is a small patch of a smooth surface: the slab along its axis of least spread is thin (a cube
    # beside the patch but inside its sphere lies outside the slab: the collision kernel skips its triangles)
    pts = v.reshape(-1, 3)
    prid = np.repeat(rid, 3)
    cov = np.zeros((n_runs, 3, 3))
    d = pts - c[prid]
    np.add.at(cov, prid, d[:, :, None] * d[:, None, :])
    normal = np.linalg.eigh(cov)[1][:, :, 0]  # the eigenvector of the least eigenvalue
    proj = np.einsum("ij,ij->i", pts, normal[prid])
    slab_lo = np.full(n_runs, np.inf)
    slab_hi = np.full(n_runs, -np.inf)
    np.minimum.at(slab_lo, prid, proj)
    np.maximum.at(slab_hi, prid, proj)
    chunks = np.concatenate([c, (rad + TOUCH)[:, None], first[:, None], end[:, None], normal,
                             (slab_lo - SLAB_PAD)[:, None], (slab_hi + SLAB_PAD)[:, None]], axis=1)
    return tidx, np.ascontiguousarray(chunks), run.astype(np.int64)


SLAB_PAD = 1e-7  # metres: a run's slab is widened by this (round-off of the posed normal and projections)


def pack_triangle_grids(meshes: list[np.ndarray], h: float = CELL) -> dict[str, np.ndarray]:
    """Triangle grids of several meshes (each (T_g, 3, 3), own frame) as flat arrays for the kernel.

    tris (sum T, 3, 3); box (M, 6) float32: per cell entry its triangle's lower and upper
    corners; meta (G, 6) int64: offset into start, nx, ny, nz, first triangle, offset into cmask; geo (G, 4): lo, h; start: per grid its own cell offsets, shifted into one cells array
    (indices into the flat tris); emask (M,), cmask (sum cells,): sub-cell masks (``triangle_grid``).
    """
    tris, box, meta, geo, starts, cells, emasks, cmasks = [], [], [], [], [], [], [], []
    n_tri = n_cells = n_start = n_mask = 0
    for t in meshes:
        t = np.ascontiguousarray(t, np.float64)
        lo, dims, start, cl, em, cm = triangle_grid(t, h)
        emasks.append(em)
        cmasks.append(cm)
        tris.append(t)
        box.append(np.concatenate([t.min(1), t.max(1)], axis=1))
        meta.append([n_start, *dims, n_tri, n_mask])
        geo.append([*lo, h])
        starts.append(start + n_cells)
        cells.append(cl.astype(np.int64) + n_tri)
        n_tri += len(t)
        n_cells += len(cl)
        n_start += len(start)
        n_mask += len(start) - 1
    cells = np.concatenate(cells).astype(np.int32)
    box = np.concatenate(box)[cells]
    # float32 boxes rounded outward: a smaller box could miss a contact
    box = np.concatenate([np.nextafter(box[:, :3].astype(np.float32), np.float32(-np.inf)),
                          np.nextafter(box[:, 3:].astype(np.float32), np.float32(np.inf))], axis=1)
    return dict(tris=np.concatenate(tris), box=np.ascontiguousarray(box), meta=np.asarray(meta, np.int64),
                geo=np.asarray(geo, np.float64), start=np.concatenate(starts), cells=cells,
                emask=np.concatenate(emasks), cmask=np.concatenate(cmasks))


# ----------------------------------------------------------------------------- triangle vs triangle


@njit(cache=True, nogil=True, inline="always")
def _separated(ax, ay, az, p, q, gap_min):
    """True when axis (ax, ay, az) separates triangles p, q ((3, 3) each) by more than ``gap_min`` metres."""
    n2 = ax * ax + ay * ay + az * az
    if n2 < 1e-30:  # degenerate axis (parallel edges, zero-area triangle): proves nothing
        return False
    p0 = ax * p[0, 0] + ay * p[0, 1] + az * p[0, 2]
    p1 = ax * p[1, 0] + ay * p[1, 1] + az * p[1, 2]
    p2 = ax * p[2, 0] + ay * p[2, 1] + az * p[2, 2]
    q0 = ax * q[0, 0] + ay * q[0, 1] + az * q[0, 2]
    q1 = ax * q[1, 0] + ay * q[1, 1] + az * q[1, 2]
    q2 = ax * q[2, 0] + ay * q[2, 1] + az * q[2, 2]
    gap = max(min(q0, q1, q2) - max(p0, p1, p2), min(p0, p1, p2) - max(q0, q1, q2))
    return gap > 0.0 and gap * gap > gap_min * gap_min * n2


@njit(cache=True, nogil=True)
def tri_tri(p, q, gap):
    """True when triangles p and q ((3, 3) vertices, one frame) intersect or may be within ``gap`` metres
    (TOUCH for contact; TOUCH plus a margin for the certificate's "within the margin of").

    Separating axes of two flat convex polygons (the limit of thin prisms): both
    normals, each normal x own edges (in-plane sides, the coplanar case), the
    nine edge x edge products, each normal x the other's edges and n_p x n_q.
    Disjoint compact triangles always have one of these 24 axes separating them;
    a degenerate axis is skipped, which can only answer "touching". Separation along a unit axis is a lower
    bound on the distance, so "separated by more than gap" proves them farther apart than gap; the converse
    does not hold (the closest points of two triangles need not lie along one of these axes), which makes a
    gap > TOUCH conservative, never wrong.
    """
    # edges as scalars (no per-call allocation)
    a0x, a0y, a0z = p[1, 0] - p[0, 0], p[1, 1] - p[0, 1], p[1, 2] - p[0, 2]
    a1x, a1y, a1z = p[2, 0] - p[1, 0], p[2, 1] - p[1, 1], p[2, 2] - p[1, 2]
    a2x, a2y, a2z = p[0, 0] - p[2, 0], p[0, 1] - p[2, 1], p[0, 2] - p[2, 2]
    b0x, b0y, b0z = q[1, 0] - q[0, 0], q[1, 1] - q[0, 1], q[1, 2] - q[0, 2]
    b1x, b1y, b1z = q[2, 0] - q[1, 0], q[2, 1] - q[1, 1], q[2, 2] - q[1, 2]
    b2x, b2y, b2z = q[0, 0] - q[2, 0], q[0, 1] - q[2, 1], q[0, 2] - q[2, 2]
    npx = a0y * a1z - a0z * a1y
    npy = a0z * a1x - a0x * a1z
    npz = a0x * a1y - a0y * a1x
    if _separated(npx, npy, npz, p, q, gap):
        return False
    nqx = b0y * b1z - b0z * b1y
    nqy = b0z * b1x - b0x * b1z
    nqz = b0x * b1y - b0y * b1x
    if _separated(nqx, nqy, nqz, p, q, gap):
        return False
    for i in range(3):
        if i == 0:
            ax, ay, az = a0x, a0y, a0z
        elif i == 1:
            ax, ay, az = a1x, a1y, a1z
        else:
            ax, ay, az = a2x, a2y, a2z
        for j in range(3):
            if j == 0:
                bx, by, bz = b0x, b0y, b0z
            elif j == 1:
                bx, by, bz = b1x, b1y, b1z
            else:
                bx, by, bz = b2x, b2y, b2z
            if _separated(ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx, p, q, gap):
                return False
        if i == 0:
            bx, by, bz = b0x, b0y, b0z
        elif i == 1:
            bx, by, bz = b1x, b1y, b1z
        else:
            bx, by, bz = b2x, b2y, b2z
        if _separated(npy * az - npz * ay, npz * ax - npx * az, npx * ay - npy * ax, p, q, gap):
            return False
        if _separated(nqy * az - nqz * ay, nqz * ax - nqx * az, nqx * ay - nqy * ax, p, q, gap):
            return False
        if _separated(nqy * bz - nqz * by, nqz * bx - nqx * bz, nqx * by - nqy * bx, p, q, gap):
            return False
        if _separated(npy * bz - npz * by, npz * bx - npx * bz, npx * by - npy * bx, p, q, gap):
            return False
    if _separated(npy * nqz - npz * nqy, npz * nqx - npx * nqz, npx * nqy - npy * nqx, p, q, gap):
        return False
    return True


# ----------------------------------------------------------------------------- child sphere vs grid


@njit(cache=True, nogil=True, inline="always")
def _apply(m, x, y, z):
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3],
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3],
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])


@njit(cache=True, nogil=True, inline="always")
def _cells_box(gmeta, ggeo, g, x, y, z, r):
    """Cell index ranges (inclusive) of grid g overlapped by the cube [x-r, x+r] x ...; empty: i0 > i1."""
    h = ggeo[g, 3]
    i0 = max(int(np.floor((x - r - ggeo[g, 0]) / h)), 0)
    i1 = min(int(np.floor((x + r - ggeo[g, 0]) / h)), gmeta[g, 1] - 1)
    j0 = max(int(np.floor((y - r - ggeo[g, 1]) / h)), 0)
    j1 = min(int(np.floor((y + r - ggeo[g, 1]) / h)), gmeta[g, 2] - 1)
    k0 = max(int(np.floor((z - r - ggeo[g, 2]) / h)), 0)
    k1 = min(int(np.floor((z + r - ggeo[g, 2]) / h)), gmeta[g, 3] - 1)
    return i0, i1, j0, j1, k0, k1


@njit(cache=True, nogil=True, inline="always")
def _sub(v, i):
    """Sub-cell index (0..2) of fine index v inside coarse cell i, clamped."""
    return min(max(v - 3 * i, 0), 2)


@njit(cache=True, nogil=True)
def child_hits_grid(rel, j, qtris, tidx, chunks, coff_chunk,
                    gtris, gbox, gmeta, ggeo, gstart, gcells, gemask, gcmask, g, stamp, tick, ptri, counts, gap,
                    ddata, dmeta, dgeo, dpad, adata, ameta, ageo, dm, dk, dg):
    """True when a triangle of child sphere j touches one of grid g's triangles (comes within ``gap`` metres
    of one: TOUCH for contact, more for a margin; every filter below is grown by it).

    rel (4, 4): query frame -> grid body frame. The child's triangles qtris[tidx[...]]
    come in spatially sorted runs, chunks[coff_chunk[j]:coff_chunk[j+1]] = (x, y, z, r,
    first, end) into tidx: a run whose box meets no occupied sub-cell (gcmask) is
    skipped whole; each of its triangles, posed, looks in the cells whose occupied
    sub-cells it meets and tests the entries there that share a sub-cell (gemask) and
    a box (gbox) with it. stamp (sum T,) int64 and tick (1,) keep a grid triangle from
    being tested twice against one query triangle. counts (4,) int64 accumulates child
    lookups (counts[0]) and triangle pairs tested (counts[3]).

    The grid body's own distance grid, when it has one, skips a run whose centre it bounds farther than the
    run's radius (+ gap) from the body before the cell scan: dk 1, world body dg's (ddata, dmeta, dgeo, dpad:
    ``_lookup_bound``; grid frame = the triangle grid's), dk 2, arm body dg's (adata, ameta, ageo:
    ``_prepass._arm_lower``; dm (4, 4): the triangle grid's frame -> its mesh frame), dk 0: none.
    """
    off = gmeta[g, 0]
    nx, ny, nz = gmeta[g, 1], gmeta[g, 2], gmeta[g, 3]
    moff = gmeta[g, 5]
    lox, loy, loz, h = ggeo[g, 0], ggeo[g, 1], ggeo[g, 2], ggeo[g, 3]
    f = 3.0 / h
    counts[0] += 1
    for u in range(coff_chunk[j], coff_chunk[j + 1]):
        x, y, z = _apply(rel, chunks[u, 0], chunks[u, 1], chunks[u, 2])
        r = chunks[u, 3] + gap
        if dk == 1 and _lookup_bound(ddata, dmeta, dgeo, dpad, dg, x, y, z) > r:
            continue  # every triangle of the run lies farther than gap from the body
        if dk == 2:
            ax, ay, az = _apply(dm, x, y, z)
            if _arm_lower(adata, ameta, ageo, dg, ax, ay, az) > r:
                continue
        fi0 = int(np.floor((x - r - lox) * f))
        fi1 = int(np.floor((x + r - lox) * f))
        fj0 = int(np.floor((y - r - loy) * f))
        fj1 = int(np.floor((y + r - loy) * f))
        fk0 = int(np.floor((z - r - loz) * f))
        fk1 = int(np.floor((z + r - loz) * f))
        busy = False
        for i in range(max(fi0 // 3, 0), min(fi1 // 3, nx - 1) + 1):
            for jj in range(max(fj0 // 3, 0), min(fj1 // 3, ny - 1) + 1):
                for kk in range(max(fk0 // 3, 0), min(fk1 // 3, nz - 1) + 1):
                    cm = gcmask[moff + (i * ny + jj) * nz + kk]
                    if cm and cm & _range_mask(_sub(fi0, i), _sub(fi1, i), _sub(fj0, jj), _sub(fj1, jj),
                                               _sub(fk0, kk), _sub(fk1, kk)):
                        busy = True
                        break
                if busy:
                    break
            if busy:
                break
        if not busy:
            continue
        for ti in range(int(chunks[u, 4]), int(chunks[u, 5])):
            t = tidx[ti]
            for a in range(3):
                ptri[a, 0], ptri[a, 1], ptri[a, 2] = _apply(rel, qtris[t, a, 0], qtris[t, a, 1], qtris[t, a, 2])
            lx = min(ptri[0, 0], ptri[1, 0], ptri[2, 0]) - gap
            ly = min(ptri[0, 1], ptri[1, 1], ptri[2, 1]) - gap
            lz = min(ptri[0, 2], ptri[1, 2], ptri[2, 2]) - gap
            ux = max(ptri[0, 0], ptri[1, 0], ptri[2, 0]) + gap
            uy = max(ptri[0, 1], ptri[1, 1], ptri[2, 1]) + gap
            uz = max(ptri[0, 2], ptri[1, 2], ptri[2, 2]) + gap
            if dk != 0:
                # the triangle's box (grown by gap) lies within half its diagonal of its centre: a centre the
                # body's distance grid bounds farther than that needs no cell of the triangle grid
                mx, my, mz = 0.5 * (lx + ux), 0.5 * (ly + uy), 0.5 * (lz + uz)
                half = 0.5 * np.sqrt((ux - lx) ** 2 + (uy - ly) ** 2 + (uz - lz) ** 2)
                if dk == 1:
                    lb = _lookup_bound(ddata, dmeta, dgeo, dpad, dg, mx, my, mz)
                else:
                    ax, ay, az = _apply(dm, mx, my, mz)
                    lb = _arm_lower(adata, ameta, ageo, dg, ax, ay, az)
                if lb > half:
                    continue
            fi0 = int(np.floor((lx - lox) * f))
            fi1 = int(np.floor((ux - lox) * f))
            fj0 = int(np.floor((ly - loy) * f))
            fj1 = int(np.floor((uy - loy) * f))
            fk0 = int(np.floor((lz - loz) * f))
            fk1 = int(np.floor((uz - loz) * f))
            i0, i1 = max(fi0 // 3, 0), min(fi1 // 3, nx - 1)
            j0, j1 = max(fj0 // 3, 0), min(fj1 // 3, ny - 1)
            k0, k1 = max(fk0 // 3, 0), min(fk1 // 3, nz - 1)
            if i0 > i1 or j0 > j1 or k0 > k1:
                continue
            big = i1 > i0 + 1 or j1 > j0 + 1 or k1 > k0 + 1
            mark = -1
            for i in range(i0, i1 + 1):
                for jj in range(j0, j1 + 1):
                    c = (i * ny + jj) * nz
                    for kk in range(k0, k1 + 1):
                        cm = gcmask[moff + c + kk]
                        if cm == 0:
                            continue
                        qm = cm & _range_mask(_sub(fi0, i), _sub(fi1, i), _sub(fj0, jj), _sub(fj1, jj),
                                              _sub(fk0, kk), _sub(fk1, kk))
                        if qm == 0:
                            continue
                        if big:
                            # a large triangle looks only in the cells it passes through
                            cx = lox + (i + 0.5) * h
                            cy = loy + (jj + 0.5) * h
                            cz = loz + (kk + 0.5) * h
                            if not _tri_cube(ptri[0, 0] - cx, ptri[0, 1] - cy, ptri[0, 2] - cz,
                                             ptri[1, 0] - cx, ptri[1, 1] - cy, ptri[1, 2] - cz,
                                             ptri[2, 0] - cx, ptri[2, 1] - cy, ptri[2, 2] - cz, 0.5 * h + gap):
                                continue
                        if mark < 0:
                            tick[0] += 1
                            mark = tick[0]
                        for m in range(gstart[off + c + kk], gstart[off + c + kk + 1]):
                            if gemask[m] & qm == 0:
                                continue
                            if (ux < gbox[m, 0] or lx > gbox[m, 3] or uy < gbox[m, 1] or ly > gbox[m, 4]
                                    or uz < gbox[m, 2] or lz > gbox[m, 5]):
                                continue
                            w = gcells[m]
                            if stamp[w] == mark:  # a triangle in several cells: test it once
                                continue
                            stamp[w] = mark
                            counts[3] += 1
                            if tri_tri(ptri, gtris[w], gap):
                                return True
    return False


@njit(cache=True, nogil=True)
def _lookup_bound(data, meta, geo, pad, g, x, y, z):
    """Lower bound on the distance from (x, y, z) to world body g (its distance grid; pad outside it)."""
    lb = _lookup(data, meta[g, 0], meta[g, 1], meta[g, 2], meta[g, 3], geo[g, 0], geo[g, 1], geo[g, 2], geo[g, 3],
                 x, y, z)
    return pad[g] if lb < 0.0 else lb


@njit(cache=True, nogil=True)
def _any_child_hits(ckid, ckey, nc, rel, qtris, tidx, chunks, coff_chunk, gtris, gbox, gmeta, ggeo,
                    gstart, gcells, gemask, gcmask, g, stamp, tick, ptri, counts, gap, ddata, dmeta, dgeo, dpad,
                    adata, ameta, ageo, dm, dk, dg):
    """child_hits_grid over children ckid[:nc] in ascending ckey (likeliest contact first)."""
    if nc == 0:
        return False
    order = np.argsort(ckey[:nc])
    for o in range(nc):
        if child_hits_grid(rel, ckid[order[o]], qtris, tidx, chunks, coff_chunk, gtris, gbox, gmeta, ggeo,
                           gstart, gcells, gemask, gcmask, g, stamp, tick, ptri, counts, gap, ddata, dmeta, dgeo,
                           dpad, adata, ameta, ageo, dm, dk, dg):
            return True
    return False


@njit(cache=True, nogil=True, parallel=True)
def resolve_pairs(poses, need, hit, margin, *args):
    """Decide the pre-pass's flagged body pairs exactly, in place (``_resolve_states``), with the states that
    flag some pair shared among ``threads`` threads (interleaved). args: ``_resolve_states``' arguments after
    margin, but for the scratch one row per thread: stamps (T', sum T) int64, ticks (T', 1), counts (T', 4)
    (T' >= the threads used), then ``threads``. One flagged state, or threads <= 1: on this thread (no thread
    team is started)."""
    nb = args[0]
    stamps, ticks, counts, threads = args[-4], args[-3], args[-2], args[-1]
    n = poses.shape[0]
    rows = np.empty(n, np.int64)
    m = 0
    for s in range(n):
        if hit[s]:
            continue
        for c in range(nb, need.shape[1]):
            if need[s, c]:
                rows[m] = s
                m += 1
                break
    T = min(threads, m, stamps.shape[0], ticks.shape[0], counts.shape[0])  # never past a scratch row
    if T <= 1:
        _resolve_states(rows[:m], 0, 1, poses, need, hit, margin, *args[:-4], stamps[0], ticks[0], counts[0])
        return
    for t in prange(T):
        _resolve_states(rows[:m], t, T, poses, need, hit, margin, *args[:-4], stamps[t], ticks[t], counts[t])


@njit(cache=True, nogil=True)
def _resolve_states(rows, first, stride, poses, need, hit, margin, nb, fixed_pairs, fixed_exact, self_pairs,
                    self_exact, sc, sr, sl, boff, cc, cr, coff, qtris, tidx, chunks, coff_chunk,
                    fixed_data, fixed_meta, fixed_geo, fixed_pad, winv, adata, ameta, ageo, gframe,
                    gtris, gbox, gmeta, ggeo, gstart, gcells, gemask, gcmask, fixed_grid, link_grid, stamp, tick,
                    counts):
    """Decide the pre-pass's flagged body pairs exactly, in place, for states rows[first::stride].

    poses (N, 7, 4, 4) link poses; need (N, NB + F + P) from the pre-pass; hit (N,)
    set True where a pair touches. margin (N or 1, NB) metres, as in the pre-pass: with margins, "touches"
    reads "comes within the margin (the sum of both margins for two arm bodies) of" (zeros: contact). Fixed pair f = (arm body, world grid g) with
    fixed_exact[f]: the body's children that the distance grid of g cannot clear,
    likeliest contact first, look up triangle grid fixed_grid[g], frame winv[g].
    Self pair p = (a, b) with self_exact[p]: children of b that overlap a child of
    a look up a's triangle grid link_grid[a] (frame: inverse pose of link a).
    A pair decided here has its need entry cleared (free) or sets hit (contact). adata, ameta, ageo, gframe:
    the arm bodies' own distance grids (``_prepass._arm_lower``; gframe[b]: link frame -> body b's mesh frame),
    which skip runs of b far from a (ameta with fewer rows than bodies: none).
    Sphere arrays as in ``_prepass.prepass``; qtris/tidx: the arm's triangles
    per child in runs (``chunk_runs``; frames of their FK links). Scratch, kept by the
    caller between calls: stamp (sum T,) int64, tick (1,) int64.
    """
    ptri = np.empty((3, 3))
    rel = np.empty((4, 4))
    inv = np.empty((4, 4))
    ckid = np.empty(cc.shape[0], np.int64)
    ckey = np.empty(cc.shape[0])
    wk1 = np.empty(sc.shape[0], np.bool_)
    for r in range(first, rows.shape[0], stride):
        s = rows[r]
        if hit[s]:
            continue
        mrow = s if margin.shape[0] > 1 else 0
        col = nb
        for f in range(fixed_pairs.shape[0]):
            if hit[s]:
                break
            if need[s, col] and fixed_exact[f]:
                B = fixed_pairs[f, 0]
                g = fixed_pairs[f, 1]
                gap = TOUCH + margin[mrow, B]
                _matmul(winv[g], poses[s, sl[boff[B]]], rel)  # body frame -> world body g's frame
                # children the distance grid cannot clear, deepest (smallest bound - radius) first
                nc = 0
                for k in range(boff[B], boff[B + 1]):
                    gx, gy, gz = _apply(rel, sc[k, 0], sc[k, 1], sc[k, 2])
                    if not _may_touch(fixed_data, fixed_meta, fixed_geo, fixed_pad, g, gx, gy, gz, sr[k] + gap):
                        continue
                    for j in range(coff[k], coff[k + 1]):
                        jx, jy, jz = _apply(rel, cc[j, 0], cc[j, 1], cc[j, 2])
                        lb = _lookup_bound(fixed_data, fixed_meta, fixed_geo, fixed_pad, g, jx, jy, jz)
                        if lb > cr[j] + gap:
                            continue
                        ckid[nc] = j
                        ckey[nc] = lb - cr[j]
                        nc += 1
                if _any_child_hits(ckid, ckey, nc, rel, qtris, tidx, chunks, coff_chunk, gtris, gbox, gmeta, ggeo,
                                   gstart, gcells, gemask, gcmask, fixed_grid[g], stamp, tick, ptri, counts, gap,
                                   fixed_data, fixed_meta, fixed_geo, fixed_pad, adata, ameta, ageo, rel, 1, g):
                    hit[s] = True
                else:
                    need[s, col] = False
            col += 1
        for q in range(self_pairs.shape[0]):
            if hit[s]:
                break
            if need[s, col] and self_exact[q]:
                a = self_pairs[q, 0]
                b = self_pairs[q, 1]
                g = link_grid[a]
                gap = TOUCH + margin[mrow, a] + margin[mrow, b]
                arm_kind = 2 if a < ameta.shape[0] else 0  # a's distance grid, when the checker has them
                _rigid_inverse(poses[s, a], inv)
                _matmul(inv, poses[s, sl[boff[b]]], rel)  # b's spheres' frame -> a's frame (a's spheres' own)
                # children of b that overlap a child of a, deepest overlap first
                nc = 0
                for k2 in range(boff[b], boff[b + 1]):
                    x2, y2, z2 = _apply(rel, sc[k2, 0], sc[k2, 1], sc[k2, 2])
                    for k1 in range(boff[a], boff[a + 1]):
                        dx = x2 - sc[k1, 0]
                        dy = y2 - sc[k1, 1]
                        dz = z2 - sc[k1, 2]
                        rr = sr[k1] + sr[k2] + TOUCH + gap
                        if dx * dx + dy * dy + dz * dz <= rr * rr:
                            wk1[k1 - boff[a]] = True
                        else:
                            wk1[k1 - boff[a]] = False
                    for j in range(coff[k2], coff[k2 + 1]):
                        jx, jy, jz = _apply(rel, cc[j, 0], cc[j, 1], cc[j, 2])
                        best = np.inf
                        for k1 in range(boff[a], boff[a + 1]):
                            if not wk1[k1 - boff[a]]:
                                continue
                            dx = jx - sc[k1, 0]
                            dy = jy - sc[k1, 1]
                            dz = jz - sc[k1, 2]
                            rr = sr[k1] + cr[j] + TOUCH + gap
                            if dx * dx + dy * dy + dz * dz > rr * rr:
                                continue
                            for j1 in range(coff[k1], coff[k1 + 1]):
                                dx = jx - cc[j1, 0]
                                dy = jy - cc[j1, 1]
                                dz = jz - cc[j1, 2]
                                d = np.sqrt(dx * dx + dy * dy + dz * dz) - cr[j1] - cr[j]
                                if d < best:
                                    best = d
                        if best > TOUCH + gap:
                            continue
                        ckid[nc] = j
                        ckey[nc] = best
                        nc += 1
                if _any_child_hits(ckid, ckey, nc, rel, qtris, tidx, chunks, coff_chunk, gtris, gbox, gmeta, ggeo,
                                   gstart, gcells, gemask, gcmask, g, stamp, tick, ptri, counts, gap,
                                   fixed_data, fixed_meta, fixed_geo, fixed_pad, adata, ameta, ageo, gframe[a],
                                   arm_kind, a):
                    hit[s] = True
                else:
                    need[s, col] = False
            col += 1


# the kernels above carry _prepass's helpers compiled into them: recompile after _prepass.py changes
drop_stale_of(resolve_pairs, __file__, ["_prepass.py"])

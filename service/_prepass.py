"""Compiled (numba) kernel of the collision fast path: FK + bounding spheres vs distance grids.

For each state it computes the 7 link poses and, per exact FCL test the checker
could run (arm body vs scene, arm body vs the robot's other bodies, arm body vs
arm body), whether that test
might find a contact. A test is skipped only when a conservative bound proves
"free": sphere radius below a grid's lower distance bound, a joint-space
clearance table above zero, or two bodies' spheres apart. Pure function of
arrays; see collision.py for how the arrays are built.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


# Grid bounds are stored as uint8 in units of 2 mm, floored (a smaller bound stays conservative) and
# capped at 0.51 m: a quarter of float32's memory, so the grids of a whole robot stay in cache.
GRID_UNIT = 0.002


@njit(cache=True, fastmath=False, nogil=True)
def _lookup(data, offset, nx, ny, nz, lox, loy, loz, h, x, y, z):
    """Lower distance bound (>= 0) at the grid node nearest (x, y, z); -1 when outside the grid."""
    i = int(np.floor((x - lox) / h + 0.5))
    j = int(np.floor((y - loy) / h + 0.5))
    k = int(np.floor((z - loz) / h + 0.5))
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return -1.0
    return data[offset + (i * ny + j) * nz + k] * GRID_UNIT


@njit(cache=True, fastmath=False, nogil=True)
def _may_touch(data, meta, geo, pad, g, x, y, z, r):
    """False only when grid g proves a sphere (centre x, y, z; radius r) clear of its geometry."""
    lb = _lookup(data, meta[g, 0], meta[g, 1], meta[g, 2], meta[g, 3], geo[g, 0], geo[g, 1], geo[g, 2], geo[g, 3],
                 x, y, z)
    if lb < 0.0:  # outside the grid: everything there is at least pad away
        return r >= pad[g]
    return lb <= r


@njit(cache=True, fastmath=False, nogil=True)
def _cell_range(occ_sum, occ_lo, occ_v, x, y, z, r, inner):
    """Cell index ranges [i0, i1) x [j0, j1) x [k0, k1), clipped to the grid, of the cells that meet the cube
    [x-r, x+r] x ... (``inner``: of the cells wholly inside it)."""
    nx = occ_sum.shape[0] - 1
    ny = occ_sum.shape[1] - 1
    nz = occ_sum.shape[2] - 1
    if inner:
        i0 = int(np.ceil((x - r - occ_lo[0]) / occ_v))
        j0 = int(np.ceil((y - r - occ_lo[1]) / occ_v))
        k0 = int(np.ceil((z - r - occ_lo[2]) / occ_v))
        i1 = int(np.floor((x + r - occ_lo[0]) / occ_v))
        j1 = int(np.floor((y + r - occ_lo[1]) / occ_v))
        k1 = int(np.floor((z + r - occ_lo[2]) / occ_v))
    else:
        i0 = int(np.floor((x - r - occ_lo[0]) / occ_v))
        j0 = int(np.floor((y - r - occ_lo[1]) / occ_v))
        k0 = int(np.floor((z - r - occ_lo[2]) / occ_v))
        i1 = int(np.floor((x + r - occ_lo[0]) / occ_v)) + 1
        j1 = int(np.floor((y + r - occ_lo[1]) / occ_v)) + 1
        k1 = int(np.floor((z + r - occ_lo[2]) / occ_v)) + 1
    return max(i0, 0), min(i1, nx), max(j0, 0), min(j1, ny), max(k0, 0), min(k1, nz)


@njit(cache=True, fastmath=False, nogil=True)
def _voxel_box(occ_sum, occ_lo, occ_v, x, y, z, r):
    """Cell index ranges [i0, i1) x [j0, j1) x [k0, k1) of the cube [x-r, x+r] x ... and the number of
    occupied voxels in it (summed-volume table: 8 lookups)."""
    i0, i1, j0, j1, k0, k1 = _cell_range(occ_sum, occ_lo, occ_v, x, y, z, r, False)
    return i0, i1, j0, j1, k0, k1, _box_count(occ_sum, i0, i1, j0, j1, k0, k1)


@njit(cache=True, fastmath=False, nogil=True)
def _box_count(occ_sum, i0, i1, j0, j1, k0, k1):
    """Occupied voxels with indices in [i0, i1) x [j0, j1) x [k0, k1) (summed-volume table: 8 lookups)."""
    if not (i0 < i1 and j0 < j1 and k0 < k1):
        return 0
    return (occ_sum[i1, j1, k1] - occ_sum[i0, j1, k1] - occ_sum[i1, j0, k1] - occ_sum[i1, j1, k0]
            + occ_sum[i0, j0, k1] + occ_sum[i0, j1, k0] + occ_sum[i1, j0, k0] - occ_sum[i0, j0, k0])


@njit(cache=True, fastmath=False, nogil=True)
def _inner_cells(occ_sum, occ_lo, occ_v, x, y, z, r):
    """Occupied voxels wholly inside the cube inscribed in the sphere (half-size r / sqrt(3)), hence wholly
    inside the sphere: one of them proves the sphere meets an occupied sub-cell (8 lookups)."""
    i0, i1, j0, j1, k0, k1 = _cell_range(occ_sum, occ_lo, occ_v, x, y, z, r * 0.5773502691896258, True)
    return _box_count(occ_sum, i0, i1, j0, j1, k0, k1)


@njit(cache=True, fastmath=False, nogil=True)
def _box_has_voxels(occ_sum, occ_lo, occ_v, x, y, z, r):
    """True when some occupied voxel lies in the cube [x-r, x+r] x ... (summed-volume count)."""
    return _voxel_box(occ_sum, occ_lo, occ_v, x, y, z, r)[6] > 0


# Chebyshev radii (in cells) up to which ``near_planes`` answers "is some occupied voxel this close?" with one
# lookup; a sphere wider than NEAR_CAP cells takes the summed-volume count.
NEAR_CAP = 7


@njit(cache=True, fastmath=False, nogil=True)
def _voxels_within(near, occ_lo, inv_v, x, y, z, r):
    """False only when no occupied voxel lies among the cells the cube [x-r, x+r] x ... meets (those
    ``_voxel_box`` counts): one word of ``near_planes``. True proves nothing (the caller counts).

    The cube's cells lie within Chebyshev distance D = ceil(r / v) of the cell holding (x, y, z); a centre
    within 1e-6 cells of a cell face, or r within 1e-6 of a whole number of cells, widens D by one so that
    no rounding of ``_cell_range`` can reach a cell beyond D."""
    fx = (x - occ_lo[0]) * inv_v
    fy = (y - occ_lo[1]) * inv_v
    fz = (z - occ_lo[2]) * inv_v
    i = int(np.floor(fx))
    j = int(np.floor(fy))
    k = int(np.floor(fz))
    if i < 0 or j < 0 or k < 0 or i >= near.shape[1] or j >= near.shape[2] or k >= near.shape[3] * 64:
        return True  # outside the grid: counted the long way
    d = int(np.ceil(r * inv_v + 1e-6))
    if (fx - i < 1e-6 or fx - i > 1.0 - 1e-6 or fy - j < 1e-6 or fy - j > 1.0 - 1e-6
            or fz - k < 1e-6 or fz - k > 1.0 - 1e-6):
        d += 1
    if d >= near.shape[0]:
        return True
    return (near[d, i, j, k >> 6] >> np.uint64(k & 63)) & np.uint64(1) != 0


def near_planes(grid: np.ndarray, cap: int = NEAR_CAP) -> np.ndarray:
    """Bit planes (cap + 1, nx, ny, ceil(nz / 64)) uint64 of a voxel grid (nx, ny, nz) (nonzero = occupied):
    bit k of word [d, i, j, k // 64] is set when an occupied cell lies within Chebyshev distance d of cell
    (i, j, k) (plane 0: the occupancy itself). Built by d dilations of one cell each, 64 cells a word."""
    nx, ny, nz = grid.shape
    out = np.zeros((cap + 1, nx, ny, (nz + 63) // 64), np.uint64)
    _pack_bits(grid, out[0])
    _grow(out)
    return out


def _grow(planes: np.ndarray) -> None:
    """planes[d] = planes[d - 1] grown by one cell, d = 1, 2, ... (plane 0 given)."""
    tmp = np.empty(planes.shape[1:], np.uint64)
    for d in range(1, planes.shape[0]):
        _dilate(planes[d - 1], planes[d], tmp)


@njit(cache=True, nogil=True)
def _pack_bits(grid, out):
    """out (nx, ny, ceil(nz / 64)) uint64 |= bit k % 64 of word k // 64 for every nonzero grid[i, j, k]."""
    nx, ny, nz = grid.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if grid[i, j, k] != 0:
                    out[i, j, k >> 6] |= np.uint64(1) << np.uint64(k & 63)


@njit(cache=True, nogil=True)
def _dilate(src, out, tmp):
    """out = src grown by one cell along every axis (a 3 x 3 x 3 cube); tmp: scratch of src's shape. Bits past
    the grid's last cell in its last word of a row hold the distances of those (empty) cells, true all the same."""
    nx, ny, nw = src.shape
    one = np.uint64(1)
    top = np.uint64(63)
    for i in range(nx):  # along z: shifts, with the carry across words
        for j in range(ny):
            for w in range(nw):
                v = src[i, j, w]
                g = v | (v << one) | (v >> one)
                if w > 0:
                    g |= src[i, j, w - 1] >> top
                if w + 1 < nw:
                    g |= src[i, j, w + 1] << top
                out[i, j, w] = g
    _grow_first_axis(out, tmp)  # along x
    _grow_first_axis(tmp.transpose(1, 0, 2), out.transpose(1, 0, 2))  # along y


@njit(cache=True, nogil=True)
def _grow_first_axis(src, out):
    """out[i] = src[i - 1] | src[i] | src[i + 1] (rows past the ends count as empty)."""
    n0, n1, n2 = src.shape
    for i in range(n0):
        for j in range(n1):
            for w in range(n2):
                g = src[i, j, w]
                if i > 0:
                    g |= src[i - 1, j, w]
                if i + 1 < n0:
                    g |= src[i + 1, j, w]
                out[i, j, w] = g


@njit(cache=True, nogil=True, inline="always")
def _row_bits(k0, k1):
    """Where cells [k0, k1) of a grid row lie in ``near_planes``' words: (first word, whether it holds them all,
    the mask of their bits in it). A box scan skips a row whose word has none of those bits set."""
    w0 = k0 >> 6
    full = ~np.uint64(0)
    mask = (full >> np.uint64(63 - ((k1 - 1) & 63))) & (full << np.uint64(k0 & 63))
    return w0, w0 == (k1 - 1) >> 6, mask


# A voxel's value in the occupancy grid: 0 empty, FULL_CELL the whole cube, otherwise a bit mask of which of
# its 3 x 3 x 3 sub-cells (edge voxel_size / 3) are occupied, bit (a * 3 + b) * 3 + c for sub-cell (a, b, c)
# along x, y, z (perception trims the part of a seen surface voxel the camera saw to be free).
FULL_CELL = (1 << 27) - 1


@njit(cache=True, fastmath=False, nogil=True)
def _sphere_hits_subcells(cell, bx, by, bz, v, x, y, z, r2):
    """Exact sphere (squared radius r2) vs the occupied sub-cells (mask ``cell``) of a voxel whose cube starts
    at (bx, by, bz), edge v."""
    s = v / 3.0
    for a in range(3):
        dx = max(bx + a * s - x, 0.0, x - (bx + (a + 1) * s))
        for b in range(3):
            dy = max(by + b * s - y, 0.0, y - (by + (b + 1) * s))
            for c in range(3):
                if (cell >> ((a * 3 + b) * 3 + c)) & 1 == 0:
                    continue
                dz = max(bz + c * s - z, 0.0, z - (bz + (c + 1) * s))
                if dx * dx + dy * dy + dz * dz <= r2:
                    return True
    return False


@njit(cache=True, fastmath=False, nogil=True)
def _sphere_hits_voxels(occ_sum, occ_grid, occ_near, occ_lo, occ_v, x, y, z, r):
    """True when a sphere intersects an occupied voxel (summed-volume count, then exact sphere-vs-cube, or
    vs the occupied sub-cells of a trimmed voxel). occ_near: ``near_planes`` of occ_grid; its plane 0 (the
    occupancy, 64 cells a word) skips the box's empty rows without reading their cells."""
    i0, i1, j0, j1, k0, k1, cnt = _voxel_box(occ_sum, occ_lo, occ_v, x, y, z, r)
    if cnt == 0:
        return False
    if _inner_cells(occ_sum, occ_lo, occ_v, x, y, z, r) > 0:
        return True  # an occupied voxel lies wholly inside the sphere
    r2 = r * r
    w0, one_word, row_mask = _row_bits(k0, k1)
    for ii in range(i0, i1):
        dx = max(occ_lo[0] + ii * occ_v - x, 0.0, x - (occ_lo[0] + (ii + 1) * occ_v))
        if dx * dx > r2:
            continue
        for jj in range(j0, j1):
            dy = max(occ_lo[1] + jj * occ_v - y, 0.0, y - (occ_lo[1] + (jj + 1) * occ_v))
            if dx * dx + dy * dy > r2:
                continue
            if one_word and occ_near[0, ii, jj, w0] & row_mask == 0:
                continue  # no occupied cell in this row of the box
            for kk in range(k0, k1):
                cell = occ_grid[ii, jj, kk]
                if cell == 0:
                    continue
                dz = max(occ_lo[2] + kk * occ_v - z, 0.0, z - (occ_lo[2] + (kk + 1) * occ_v))
                if dx * dx + dy * dy + dz * dz <= r2 and (cell == FULL_CELL or _sphere_hits_subcells(
                        cell, occ_lo[0] + ii * occ_v, occ_lo[1] + jj * occ_v, occ_lo[2] + kk * occ_v, occ_v,
                        x, y, z, r2)):
                    return True
    return False


@njit(cache=True, fastmath=False, nogil=True)
def _axis_separates(ax, ay, az, v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z, h):
    """True when the axis separates the triangle (box-centred vertices) from the cube of half-size h."""
    p0 = ax * v0x + ay * v0y + az * v0z
    p1 = ax * v1x + ay * v1y + az * v1z
    p2 = ax * v2x + ay * v2y + az * v2z
    r = h * (abs(ax) + abs(ay) + abs(az))
    lo = min(p0, p1, p2)
    hi = max(p0, p1, p2)
    return lo > r or hi < -r


@njit(cache=True, fastmath=False, nogil=True)
def _tri_cube(v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z, h):
    """Exact triangle vs axis-aligned cube overlap (separating axes, Akenine-Moeller); vertices relative
    to the cube's centre, h its half-size. A tiny slack (1e-9 m) keeps touching contacts."""
    h = h + 1e-9
    if min(v0x, v1x, v2x) > h or max(v0x, v1x, v2x) < -h:
        return False
    if min(v0y, v1y, v2y) > h or max(v0y, v1y, v2y) < -h:
        return False
    if min(v0z, v1z, v2z) > h or max(v0z, v1z, v2z) < -h:
        return False
    e0x, e0y, e0z = v1x - v0x, v1y - v0y, v1z - v0z
    e1x, e1y, e1z = v2x - v1x, v2y - v1y, v2z - v1z
    e2x, e2y, e2z = v0x - v2x, v0y - v2y, v0z - v2z
    # triangle plane
    nx = e0y * e1z - e0z * e1y
    ny = e0z * e1x - e0x * e1z
    nz = e0x * e1y - e0y * e1x
    d = nx * v0x + ny * v0y + nz * v0z
    if abs(d) > h * (abs(nx) + abs(ny) + abs(nz)):
        return False
    # the nine edge x box-axis cross products
    for ex, ey, ez in ((e0x, e0y, e0z), (e1x, e1y, e1z), (e2x, e2y, e2z)):
        if _axis_separates(0.0, -ez, ey, v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z, h):
            return False
        if _axis_separates(ez, 0.0, -ex, v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z, h):
            return False
        if _axis_separates(-ey, ex, 0.0, v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z, h):
            return False
    return True


@njit(cache=True, fastmath=False, nogil=True)
def _triangles_hit(p, tris, tidx, t0, t1, floor_z, occ_grid, occ_lo, occ_v, d):
    """True when one of triangles tidx[t0:t1] (tris (T, 3, 3), frame posed by p) touches the floor
    half-space or an occupied voxel: the exact verdict the body's mesh would get from FCL. With a margin
    d > 0: True whenever one comes within d of them (and sometimes up to d * sqrt(3)): the floor raised by
    d, each cube grown by d on every side (it holds the cube's d-neighbourhood)."""
    nx = occ_grid.shape[0]
    ny = occ_grid.shape[1]
    nz = occ_grid.shape[2]
    hv = 0.5 * occ_v
    w = np.empty((3, 3))
    for ti in range(t0, t1):
        t = tidx[ti]
        for a in range(3):
            vx = tris[t, a, 0]
            vy = tris[t, a, 1]
            vz = tris[t, a, 2]
            w[a, 0] = p[0, 0] * vx + p[0, 1] * vy + p[0, 2] * vz + p[0, 3]
            w[a, 1] = p[1, 0] * vx + p[1, 1] * vy + p[1, 2] * vz + p[1, 3]
            w[a, 2] = p[2, 0] * vx + p[2, 1] * vy + p[2, 2] * vz + p[2, 3]
        if min(w[0, 2], w[1, 2], w[2, 2]) <= floor_z + d:
            return True
        if occ_v <= 0.0:
            continue
        i0 = max(int(np.floor((min(w[0, 0], w[1, 0], w[2, 0]) - d - occ_lo[0]) / occ_v)), 0)
        i1 = min(int(np.floor((max(w[0, 0], w[1, 0], w[2, 0]) + d - occ_lo[0]) / occ_v)), nx - 1)
        j0 = max(int(np.floor((min(w[0, 1], w[1, 1], w[2, 1]) - d - occ_lo[1]) / occ_v)), 0)
        j1 = min(int(np.floor((max(w[0, 1], w[1, 1], w[2, 1]) + d - occ_lo[1]) / occ_v)), ny - 1)
        k0 = max(int(np.floor((min(w[0, 2], w[1, 2], w[2, 2]) - d - occ_lo[2]) / occ_v)), 0)
        k1 = min(int(np.floor((max(w[0, 2], w[1, 2], w[2, 2]) + d - occ_lo[2]) / occ_v)), nz - 1)
        for ii in range(i0, i1 + 1):
            cx = occ_lo[0] + (ii + 0.5) * occ_v
            for jj in range(j0, j1 + 1):
                cy = occ_lo[1] + (jj + 0.5) * occ_v
                for kk in range(k0, k1 + 1):
                    cell = occ_grid[ii, jj, kk]
                    if cell == 0:
                        continue
                    cz = occ_lo[2] + (kk + 0.5) * occ_v
                    if not _tri_cube(w[0, 0] - cx, w[0, 1] - cy, w[0, 2] - cz, w[1, 0] - cx, w[1, 1] - cy,
                                     w[1, 2] - cz, w[2, 0] - cx, w[2, 1] - cy, w[2, 2] - cz, hv + d):
                        continue
                    if cell == FULL_CELL or _tri_subcells(w, cell, cx, cy, cz, occ_v, d):
                        return True
    return False


@njit(cache=True, fastmath=False, nogil=True)
def _tri_subcells(w, cell, cx, cy, cz, v, d):
    """True when the triangle w (3, 3) touches one of the occupied sub-cells of the voxel centred at c, each
    grown by the margin d."""
    s = v / 3.0
    hs = 0.5 * s + d
    for a in range(3):
        sx = cx + (a - 1) * s
        for b in range(3):
            sy = cy + (b - 1) * s
            for c in range(3):
                if (cell >> ((a * 3 + b) * 3 + c)) & 1 == 0:
                    continue
                sz = cz + (c - 1) * s
                if _tri_cube(w[0, 0] - sx, w[0, 1] - sy, w[0, 2] - sz, w[1, 0] - sx, w[1, 1] - sy, w[1, 2] - sz,
                             w[2, 0] - sx, w[2, 1] - sy, w[2, 2] - sz, hs):
                    return True
    return False


# Arm bodies' own distance grids (collision_assets.arm_distance_grid): uint8 lower bounds in units of 0.5 mm
# (capped at 12.7 cm: only bounds of a few centimetres ever decide), one grid per arm body in its mesh's frame.
ARM_GRID_UNIT = 0.0005
SQRT3 = 1.7320508075688772


@njit(cache=True, fastmath=False, nogil=True)
def _arm_lower(adata, ameta, ageo, b, x, y, z):
    """Lower bound on the distance from (x, y, z) (body b's mesh frame) to body b's mesh surface."""
    h = ageo[b, 3]
    i = int(np.floor((x - ageo[b, 0]) / h + 0.5))
    j = int(np.floor((y - ageo[b, 1]) / h + 0.5))
    k = int(np.floor((z - ageo[b, 2]) / h + 0.5))
    nx = ameta[b, 1]
    ny = ameta[b, 2]
    nz = ameta[b, 3]
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return ageo[b, 4]  # outside the grid: at least the grid's margin from the mesh's bounding box
    return adata[ameta[b, 0] + (i * ny + j) * nz + k] * ARM_GRID_UNIT


@njit(cache=True, fastmath=False, nogil=True)
def _child_hits_cubes(p, m, b, j, cc, cr, runs, run_off, tris, tidx, occ_sum, occ_grid, occ_near, occ_lo, occ_v,
                      adata, ameta, ageo, run_w, d):
    """Exact: does body b (posed by p, link frame -> base) touch an occupied voxel or sub-cell that meets
    its child sphere j? Decided from the voxel's side: a (sub-)cube whose centre's distance to the mesh
    (body b's grid, lower bound) exceeds its half-diagonal cannot touch the mesh; only the remaining
    sub-cubes are tested against the child's triangles. m (4, 4): base -> body b's grid frame.

    Complete: a contact point lies in some child sphere k whose triangle list holds the touching triangle;
    its sub-cube meets sphere k and is within its half-diagonal of the mesh, so child k's call finds it.
    With a margin d > 0 every bound grows by d (the sphere, the half-diagonals, the cubes the triangles are
    tested against), so a mesh point within d of an occupied sub-cube is found the same way."""
    x = p[0, 0] * cc[j, 0] + p[0, 1] * cc[j, 1] + p[0, 2] * cc[j, 2] + p[0, 3]
    y = p[1, 0] * cc[j, 0] + p[1, 1] * cc[j, 1] + p[1, 2] * cc[j, 2] + p[1, 3]
    z = p[2, 0] * cc[j, 0] + p[2, 1] * cc[j, 1] + p[2, 2] * cc[j, 2] + p[2, 3]
    r = cr[j] + d
    i0, i1, j0, j1, k0, k1, cnt = _voxel_box(occ_sum, occ_lo, occ_v, x, y, z, r)
    if cnt == 0:
        return False
    r2 = r * r
    s = occ_v / 3.0
    hs = 0.5 * s
    hd_v = 0.5 * occ_v * SQRT3 + d
    hd_s = hs * SQRT3 + d
    hs = hs + d  # the sub-cube the triangles meet, grown by the margin
    runs_posed = False
    u0 = run_off[j]
    nu = run_off[j + 1] - u0
    w0, one_word, row_mask = _row_bits(k0, k1)
    for ii in range(i0, i1):
        bx = occ_lo[0] + ii * occ_v
        dx = max(bx - x, 0.0, x - (bx + occ_v))
        if dx * dx > r2:
            continue
        for jj in range(j0, j1):
            by = occ_lo[1] + jj * occ_v
            dy = max(by - y, 0.0, y - (by + occ_v))
            if dx * dx + dy * dy > r2:
                continue
            if one_word and occ_near[0, ii, jj, w0] & row_mask == 0:
                continue  # no occupied cell in this row of the box
            for kk in range(k0, k1):
                cell = occ_grid[ii, jj, kk]
                if cell == 0:
                    continue
                bz = occ_lo[2] + kk * occ_v
                dz = max(bz - z, 0.0, z - (bz + occ_v))
                if dx * dx + dy * dy + dz * dz > r2:
                    continue
                cx = bx + 0.5 * occ_v
                cy = by + 0.5 * occ_v
                cz = bz + 0.5 * occ_v
                gx = m[0, 0] * cx + m[0, 1] * cy + m[0, 2] * cz + m[0, 3]
                gy = m[1, 0] * cx + m[1, 1] * cy + m[1, 2] * cz + m[1, 3]
                gz = m[2, 0] * cx + m[2, 1] * cy + m[2, 2] * cz + m[2, 3]
                if _arm_lower(adata, ameta, ageo, b, gx, gy, gz) > hd_v:
                    continue  # the whole voxel is clear of the mesh
                for a in range(3):
                    ox = (a - 1) * s
                    ddx = max(bx + a * s - x, 0.0, x - (bx + (a + 1) * s))
                    for bb in range(3):
                        oy = (bb - 1) * s
                        ddy = max(by + bb * s - y, 0.0, y - (by + (bb + 1) * s))
                        for c in range(3):
                            if (cell >> ((a * 3 + bb) * 3 + c)) & 1 == 0:
                                continue
                            ddz = max(bz + c * s - z, 0.0, z - (bz + (c + 1) * s))
                            if ddx * ddx + ddy * ddy + ddz * ddz > r2:
                                continue  # another child sphere holds any contact in this sub-cell
                            oz = (c - 1) * s
                            sx = cx + ox
                            sy = cy + oy
                            sz = cz + oz
                            lb = _arm_lower(adata, ameta, ageo, b,
                                            gx + m[0, 0] * ox + m[0, 1] * oy + m[0, 2] * oz,
                                            gy + m[1, 0] * ox + m[1, 1] * oy + m[1, 2] * oz,
                                            gz + m[2, 0] * ox + m[2, 1] * oy + m[2, 2] * oz)
                            if lb > hd_s:
                                continue
                            if not runs_posed:
                                for u in range(nu):
                                    ru = runs[u0 + u]
                                    for a_ in range(3):
                                        run_w[u, a_] = p[a_, 0] * ru[0] + p[a_, 1] * ru[1] + p[a_, 2] * ru[2] + p[a_, 3]
                                        run_w[u, 3 + a_] = p[a_, 0] * ru[6] + p[a_, 1] * ru[7] + p[a_, 2] * ru[8]
                                    run_w[u, 6] = run_w[u, 3] * p[0, 3] + run_w[u, 4] * p[1, 3] + run_w[u, 5] * p[2, 3]
                                runs_posed = True
                            for u in range(nu):
                                ru = runs[u0 + u]
                                ex = max(abs(run_w[u, 0] - sx) - hs, 0.0)
                                ey = max(abs(run_w[u, 1] - sy) - hs, 0.0)
                                ez = max(abs(run_w[u, 2] - sz) - hs, 0.0)
                                if ex * ex + ey * ey + ez * ez > ru[3] * ru[3]:
                                    continue
                                # the run's slab (posed: n . y - n . t within [lo, hi]) against the cube's extent
                                nx_, ny_, nz_ = run_w[u, 3], run_w[u, 4], run_w[u, 5]
                                mid = nx_ * sx + ny_ * sy + nz_ * sz - run_w[u, 6]
                                ext = hs * (abs(nx_) + abs(ny_) + abs(nz_))
                                if mid - ext > ru[10] or mid + ext < ru[9]:
                                    continue
                                if _triangles_hit_cube(p, tris, tidx, int(ru[4]), int(ru[5]), sx, sy, sz, hs):
                                    return True
    return False


@njit(cache=True, fastmath=False, nogil=True)
def _triangles_hit_cube(p, tris, tidx, t0, t1, cx, cy, cz, h):
    """True when one of triangles tidx[t0:t1] (posed by p) meets the cube of centre c and half-size h.

    The triangle is posed one axis at a time, each axis's box test (``_tri_cube``'s first three) made before
    the next is posed: near a surface most triangles of a run miss the cube along x already (~65%), y or z
    (~20%), and cost a third or two thirds of the posing."""
    hb = h + 1e-9  # _tri_cube's slack
    for ti in range(t0, t1):
        t = tidx[ti]
        v0x = p[0, 0] * tris[t, 0, 0] + p[0, 1] * tris[t, 0, 1] + p[0, 2] * tris[t, 0, 2] + p[0, 3] - cx
        v1x = p[0, 0] * tris[t, 1, 0] + p[0, 1] * tris[t, 1, 1] + p[0, 2] * tris[t, 1, 2] + p[0, 3] - cx
        v2x = p[0, 0] * tris[t, 2, 0] + p[0, 1] * tris[t, 2, 1] + p[0, 2] * tris[t, 2, 2] + p[0, 3] - cx
        if min(v0x, v1x, v2x) > hb or max(v0x, v1x, v2x) < -hb:
            continue
        v0y = p[1, 0] * tris[t, 0, 0] + p[1, 1] * tris[t, 0, 1] + p[1, 2] * tris[t, 0, 2] + p[1, 3] - cy
        v1y = p[1, 0] * tris[t, 1, 0] + p[1, 1] * tris[t, 1, 1] + p[1, 2] * tris[t, 1, 2] + p[1, 3] - cy
        v2y = p[1, 0] * tris[t, 2, 0] + p[1, 1] * tris[t, 2, 1] + p[1, 2] * tris[t, 2, 2] + p[1, 3] - cy
        if min(v0y, v1y, v2y) > hb or max(v0y, v1y, v2y) < -hb:
            continue
        v0z = p[2, 0] * tris[t, 0, 0] + p[2, 1] * tris[t, 0, 1] + p[2, 2] * tris[t, 0, 2] + p[2, 3] - cz
        v1z = p[2, 0] * tris[t, 1, 0] + p[2, 1] * tris[t, 1, 1] + p[2, 2] * tris[t, 1, 2] + p[2, 3] - cz
        v2z = p[2, 0] * tris[t, 2, 0] + p[2, 1] * tris[t, 2, 1] + p[2, 2] * tris[t, 2, 2] + p[2, 3] - cz
        if _tri_cube(v0x, v0y, v0z, v1x, v1y, v1z, v2x, v2y, v2z, h):
            return True
    return False


PROBES = 4  # mesh vertices per child sphere tried before its exact test


@njit(cache=True, fastmath=False, nogil=True)
def _probes_hit(p, probes, a, b, floor_z, occ_grid, occ_near, occ_lo, occ_v):
    """True when one of the mesh vertices probes[a:b] (link frame, posed by p) lies on or below the floor or
    inside an occupied voxel (sub-cell): proof of a contact (the vertex's triangles meet that cube), found
    without a triangle test. False proves nothing."""
    nx = occ_grid.shape[0]
    ny = occ_grid.shape[1]
    nz = occ_grid.shape[2]
    for t in range(a, b):
        x = p[0, 0] * probes[t, 0] + p[0, 1] * probes[t, 1] + p[0, 2] * probes[t, 2] + p[0, 3]
        y = p[1, 0] * probes[t, 0] + p[1, 1] * probes[t, 1] + p[1, 2] * probes[t, 2] + p[1, 3]
        z = p[2, 0] * probes[t, 0] + p[2, 1] * probes[t, 1] + p[2, 2] * probes[t, 2] + p[2, 3]
        if z <= floor_z:
            return True
        fx = (x - occ_lo[0]) / occ_v
        fy = (y - occ_lo[1]) / occ_v
        fz = (z - occ_lo[2]) / occ_v
        i = int(np.floor(fx))
        j = int(np.floor(fy))
        k = int(np.floor(fz))
        if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
            continue
        if (occ_near[0, i, j, k >> 6] >> np.uint64(k & 63)) & np.uint64(1) == 0:
            continue  # an empty cell, from the occupancy's bits (a small array: in cache)
        cell = occ_grid[i, j, k]
        if cell == 0:
            continue
        if cell == FULL_CELL:
            return True
        # the sub-cell holding the point (a point on a sub-cell boundary is in either: both are closed cubes)
        sa = min(int(np.floor((fx - i) * 3.0)), 2)
        sb = min(int(np.floor((fy - j) * 3.0)), 2)
        sc = min(int(np.floor((fz - k) * 3.0)), 2)
        if (cell >> ((sa * 3 + sb) * 3 + sc)) & 1:
            return True
    return False


@njit(cache=True, fastmath=False, nogil=True)
def _grid_frame(p, g, inv, out):
    """out (4, 4) = g @ inverse(p): base frame -> a body's grid frame, p a rigid link pose (4, 4) and g (4, 4)
    link frame -> grid frame; inv (4, 4) scratch."""
    _rigid_inverse(p, inv)
    _matmul(g, inv, out)


@njit(cache=True, nogil=True)
def _rigid_inverse(p, out):
    for a in range(3):
        for b in range(3):
            out[a, b] = p[b, a]
        out[a, 3] = -(p[0, a] * p[0, 3] + p[1, a] * p[1, 3] + p[2, a] * p[2, 3])
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@njit(cache=True, nogil=True)
def _matmul(a, b, out):
    for i in range(4):
        for j in range(4):
            acc = 0.0
            for k in range(4):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc


@njit(cache=True, fastmath=False, nogil=True)
def _children_hit(p, mB, B, k, d, cc, cr, coff, runs, run_off, tris, tidx, floor_z, occ_sum, occ_grid, occ_near, occ_lo, occ_v,
                  adata, ameta, ageo, run_w, cubes):
    """Exact: does body B (posed by p; mB base -> its grid frame) touch the floor or an occupied voxel within
    sphere k (margin d)? Each child of k that meets a voxel tests its own triangles: from the voxels' side with
    the body's distance grid (``cubes``), or its runs' triangles against the voxels."""
    for j in range(coff[k], coff[k + 1]):
        jx = p[0, 0] * cc[j, 0] + p[0, 1] * cc[j, 1] + p[0, 2] * cc[j, 2] + p[0, 3]
        jy = p[1, 0] * cc[j, 0] + p[1, 1] * cc[j, 1] + p[1, 2] * cc[j, 2] + p[1, 3]
        jz = p[2, 0] * cc[j, 0] + p[2, 1] * cc[j, 1] + p[2, 2] * cc[j, 2] + p[2, 3]
        if jz - cr[j] - d > floor_z and cubes:
            # voxels only: decided from the voxels' side with the body's own distance grid
            if occ_v <= 0.0:
                continue
            if _child_hits_cubes(p, mB, B, j, cc, cr, runs, run_off, tris, tidx, occ_sum, occ_grid, occ_near, occ_lo, occ_v,
                                 adata, ameta, ageo, run_w, d):
                return True
            continue
        if jz - cr[j] - d > floor_z and not (occ_v > 0.0 and _sphere_hits_voxels(
                occ_sum, occ_grid, occ_near, occ_lo, occ_v, jx, jy, jz, cr[j] + d)):
            continue
        # the child's runs: only those whose sphere meets the floor or a voxel test triangles
        for u in range(run_off[j], run_off[j + 1]):
            ux = p[0, 0] * runs[u, 0] + p[0, 1] * runs[u, 1] + p[0, 2] * runs[u, 2] + p[0, 3]
            uy = p[1, 0] * runs[u, 0] + p[1, 1] * runs[u, 1] + p[1, 2] * runs[u, 2] + p[1, 3]
            uz = p[2, 0] * runs[u, 0] + p[2, 1] * runs[u, 1] + p[2, 2] * runs[u, 2] + p[2, 3]
            if uz - runs[u, 3] - d > floor_z and not (occ_v > 0.0 and _sphere_hits_voxels(
                    occ_sum, occ_grid, occ_near, occ_lo, occ_v, ux, uy, uz, runs[u, 3] + d)):
                continue
            if _triangles_hit(p, tris, tidx, int(runs[u, 4]), int(runs[u, 5]), floor_z, occ_grid, occ_lo, occ_v, d):
                return True
    return False


@njit(cache=True, fastmath=False, nogil=True, inline="always")
def _sphere_centres(p, sc, k0, k1, wc):
    """wc[k] = spheres k0..k1-1's centres sc[k] (link frame) posed by p (4, 4)."""
    for k in range(k0, k1):
        wc[k, 0] = p[0, 0] * sc[k, 0] + p[0, 1] * sc[k, 1] + p[0, 2] * sc[k, 2] + p[0, 3]
        wc[k, 1] = p[1, 0] * sc[k, 0] + p[1, 1] * sc[k, 1] + p[1, 2] * sc[k, 2] + p[1, 3]
        wc[k, 2] = p[2, 0] * sc[k, 0] + p[2, 1] * sc[k, 1] + p[2, 2] * sc[k, 2] + p[2, 3]


@njit(cache=True, nogil=True, inline="always")
def _past_a_contact(stops, s):
    """True when some thread's first scene contact (stops, see ``_prepass_states``) comes before state s."""
    for u in range(stops.shape[0]):
        if stops[u] < s:
            return True
    return False


@njit(cache=True, fastmath=False, nogil=True)
def _prepass_states(
    qs, base, origins,
    sc, sr, sl, sb, boff, bsc, bsr, cc, cr, coff, tris, toff, tidx, runs, run_off, gsc, gsr, gboff, gmoff, gmem,
    hit_scene,
    fixed_data, fixed_meta, fixed_geo, fixed_pad, winv, wbound,
    scene_data, scene_meta, scene_geo, scene_pad,
    tab_data, tab_meta, tab_geo,
    ptab_data, ptab_meta, ptab_geo,
    fixed_pairs, self_pairs,
    floor_z,
    occ_sum, occ_grid, occ_lo, occ_v, occ_near,
    adata, ameta, ageo, gframe, probes, margin,
    need, poses, stop_on_hit, first, stride, stops,
):
    """``prepass`` on states first, first + stride, ... of qs (one thread's share: see ``prepass_threads``).
    With ``stop_on_hit`` this share's first scene contact is written to stops[first] and it ends there, or
    before a state that comes after another share's contact (stops[u] < s: that one decides the motion, and
    every state before it is done). Returns (done, hits, flagged) over the states this share did.

    Per state, which exact tests might find a contact. Returns (done, hits, flagged): the number of states
    done (all of them, or with ``stop_on_hit`` (a motion check: one contact decides) up to and including the
    first scene contact), how many of them are in contact with the scene, and how many flag some exact test.

    qs (N, 7) rad; spheres sorted by body: sc (S, 3) centres in the frame of FK
    link sl[k], radii sr, body sb[k], body b owns spheres boff[b]:boff[b+1] and
    is inside the bounding sphere bsc[b] (same frame), bsr[b]. Sphere k's triangles
    are also covered by its children cc[coff[k]:coff[k+1]], radii cr. tris (T, 3, 3):
    the arm bodies' mesh triangles (same frames); child j's are tidx[toff[j]:toff[j+1]]
    (every triangle that meets the child), in runs runs[run_off[j]:run_off[j+1]] (centre, radius of a
    sphere holding the run's triangles, first and end position in tidx). Groups of a body's spheres (tested
    against the robot's other bodies before their members): body b's groups are gboff[b]:gboff[b+1], group u
    (centre gsc[u], link frame, radius gsr[u]: it holds each member sphere) has members gmem[gmoff[u]:gmoff[u+1]]
    (sphere indices). With no scene grids (floor and one
    voxel occupancy only) the scene is decided here exactly, triangle by voxel:
    hit_scene (N,) True = the state collides with the scene.
    World bodies g: distance grid in the body's frame, winv[g] (4, 4) base->body,
    wbound[g] = bounding sphere (x, y, z, R) in the base frame. need (N, NB + F + P):
    body vs scene, fixed_pairs (body, world body), self_pairs (body, body).
    poses (N, 7, 4, 4) receives the FK. occ_near: ``near_planes`` of occ_grid, which clears most spheres near
    the occupancy's box with one lookup before the summed-volume count.
    margin (N or 1, NB) metres: with a margin m_b > 0 every test of body b asks "within m_b of" rather than
    "touching" (two arm bodies: within m_a + m_b), so a state passes only when each body clears everything
    by its margin: the certified motion check (CollisionChecker.clear). Zeros: the plain verdict.
    """
    n = qs.shape[0]
    nl = origins.shape[0]
    pair_tab = np.full(self_pairs.shape[0], -1, np.int64)
    for t in range(ptab_meta.shape[0]):
        pair_tab[ptab_meta[t, 0]] = t
    nb = boff.shape[0] - 1
    ns = sc.shape[0]
    nfix = fixed_meta.shape[0]
    nscene = scene_meta.shape[0]
    ntab = tab_meta.shape[0]
    wc = np.empty((ns, 3))
    bcw = np.empty((nb, 3))
    near_list = np.empty(nfix, np.int64)
    near_fixed = np.zeros((nfix, nb), np.bool_)
    tab_clear = np.zeros((nfix, nb), np.bool_)
    checked = np.zeros((nfix, nb), np.bool_)
    for f in range(fixed_pairs.shape[0]):
        checked[fixed_pairs[f, 1], fixed_pairs[f, 0]] = True
    tf = np.empty((4, 4))
    hits = 0
    flagged = 0
    tmp = np.empty((4, 4))
    cubes = ameta.shape[0] == nb  # every arm body has a distance grid: the voxel-side test
    inv_v = 1.0 / occ_v if occ_v > 0.0 else 0.0
    mB_inv = np.empty((4, 4))
    max_runs = 1
    for j in range(run_off.shape[0] - 1):
        max_runs = max(max_runs, run_off[j + 1] - run_off[j])
    run_w = np.empty((max_runs, 7))  # a child's runs posed: centre, slab normal, the normal . translation
    deferred = np.empty(ns, np.int64)  # a state's spheres near voxels whose probes found no contact
    frame_ready = np.zeros(nb, np.bool_)
    centres_ready = np.zeros(nb, np.bool_)  # wc holds body b's sphere centres at this state
    mB_all = np.empty((nb, 4, 4))
    for s_i in range(first, n, stride):
        if stop_on_hit and _past_a_contact(stops, s_i):
            return s_i, hits, flagged
        mrow = s_i if margin.shape[0] > 1 else 0
        # forward kinematics: tf = base * prod(origin_i * Rz(q_i))
        for a in range(4):
            for b in range(4):
                tf[a, b] = base[a, b]
        for i in range(nl):
            # rigid transforms: their last row stays (0, 0, 0, 1), so only rows 0-2 are multiplied out (the
            # terms dropped are exact zeros: the same floats as the full product)
            o = origins[i]
            for a in range(3):
                for b in range(4):
                    acc = 0.0
                    for c in range(3):
                        acc += tf[a, c] * o[c, b]
                    if b == 3:
                        acc += tf[a, 3]
                    tmp[a, b] = acc
            cq = np.cos(qs[s_i, i])
            sq = np.sin(qs[s_i, i])
            for a in range(3):
                c0 = tmp[a, 0]
                c1 = tmp[a, 1]
                tf[a, 0] = c0 * cq + c1 * sq
                tf[a, 1] = -c0 * sq + c1 * cq
                tf[a, 2] = tmp[a, 2]
                tf[a, 3] = tmp[a, 3]
            for a in range(4):
                for b in range(4):
                    poses[s_i, i, a, b] = tf[a, b]
        for c in range(need.shape[1]):
            need[s_i, c] = False
        hit_scene[s_i] = False
        n_deferred = 0
        frame_ready[:] = False
        centres_ready[:] = False
        near_fixed[:, :] = False
        # joint-space clearance tables of the proximal links first: a clear entry skips their sphere tests
        tab_clear[:, :] = False
        for t in range(ntab):
            L = tab_meta[t, 0]
            g = tab_meta[t, 1]
            off = tab_meta[t, 2]
            idx = 0
            for jd in range(L + 1):
                cnt = tab_meta[t, 3 + jd]
                v = int(np.floor((qs[s_i, jd] - tab_geo[t, jd]) / tab_geo[t, 3 + jd] + 0.5))
                if v < 0:
                    v = 0
                if v >= cnt:
                    v = cnt - 1
                idx = idx * cnt + v
            tab_clear[g, L] = tab_data[off + idx] > margin[mrow, L]
        for Bi in range(nb):
            # distal bodies first (the hand and fingers meet obstacles most): a scene contact ends the state
            B = nb - 1 - Bi
            # body level first: one bounding sphere decides for all of the body's spheres when it is clear
            L = sl[boff[B]]
            p = poses[s_i, L]
            bx = p[0, 0] * bsc[B, 0] + p[0, 1] * bsc[B, 1] + p[0, 2] * bsc[B, 2] + p[0, 3]
            by = p[1, 0] * bsc[B, 0] + p[1, 1] * bsc[B, 1] + p[1, 2] * bsc[B, 2] + p[1, 3]
            bz = p[2, 0] * bsc[B, 0] + p[2, 1] * bsc[B, 1] + p[2, 2] * bsc[B, 2] + p[2, 3]
            bcw[B, 0] = bx
            bcw[B, 1] = by
            bcw[B, 2] = bz
            d = margin[mrow, B]
            R = bsr[B] + d
            scene_clear = bz - R > floor_z
            if scene_clear and occ_v > 0.0:
                scene_clear = not (_voxels_within(occ_near, occ_lo, inv_v, bx, by, bz, R)
                                   and _box_has_voxels(occ_sum, occ_lo, occ_v, bx, by, bz, R))
            if scene_clear:
                for g in range(nscene):
                    if _may_touch(scene_data, scene_meta, scene_geo, scene_pad, g, bx, by, bz, R):
                        scene_clear = False
                        break
            n_near = 0
            for g in range(nfix):
                dx = bx - wbound[g, 0]
                dy = by - wbound[g, 1]
                dz = bz - wbound[g, 2]
                rr = R + wbound[g, 3]
                near = rr > 0.0 and checked[g, B] and not tab_clear[g, B] and dx * dx + dy * dy + dz * dz <= rr * rr
                if near:
                    # g's distance grid at the body's bounding sphere: one lookup clears all of the body's spheres
                    m = winv[g]
                    gx = m[0, 0] * bx + m[0, 1] * by + m[0, 2] * bz + m[0, 3]
                    gy = m[1, 0] * bx + m[1, 1] * by + m[1, 2] * bz + m[1, 3]
                    gz = m[2, 0] * bx + m[2, 1] * by + m[2, 2] * bz + m[2, 3]
                    near = _may_touch(fixed_data, fixed_meta, fixed_geo, fixed_pad, g, gx, gy, gz, R)
                if near:  # the world bodies this body's spheres test, in a list: most bodies have none
                    near_list[n_near] = g
                    n_near += 1
            if scene_clear and n_near == 0:
                continue  # nothing for its spheres to test here: their centres only if a self pair asks
            _sphere_centres(p, sc, boff[B], boff[B + 1], wc)
            centres_ready[B] = True
            for k in range(boff[B], boff[B + 1]):
                x = wc[k, 0]
                y = wc[k, 1]
                z = wc[k, 2]
                r = sr[k] + d
                # scene: floor, voxels, grids
                if not scene_clear and not need[s_i, B] and not hit_scene[s_i]:
                    near = z - r <= floor_z
                    if not near and occ_v > 0.0:
                        near = (_voxels_within(occ_near, occ_lo, inv_v, x, y, z, r)
                                and _sphere_hits_voxels(occ_sum, occ_grid, occ_near, occ_lo, occ_v, x, y, z, r))
                    if near and nscene == 0 and occ_v > 0.0 and _probes_hit(
                            p, probes, coff[k] * PROBES, coff[k + 1] * PROBES, floor_z, occ_grid, occ_near, occ_lo, occ_v):
                        hit_scene[s_i] = True  # a point of the mesh inside an occupied cube: a contact
                    elif near and nscene == 0:
                        # floor and voxels only: the sphere's children test their own triangles exactly, but
                        # only once no other sphere's probes prove a contact (most states near obstacles are in
                        # contact, and a probe finds that for a fraction of a child's exact test)
                        deferred[n_deferred] = k
                        n_deferred += 1
                    elif near:
                        need[s_i, B] = True
                    else:
                        for g in range(nscene):
                            if _may_touch(scene_data, scene_meta, scene_geo, scene_pad, g, x, y, z, r):
                                need[s_i, B] = True
                                break
                if hit_scene[s_i]:
                    break
            if hit_scene[s_i]:
                break
            # the robot's other bodies, each in its own frame: a group of the body's spheres first (its bounding
            # sphere clear of body g clears all of them), then the group's spheres one by one (the two tests are
            # written out: as one helper function the pre-pass measured 1.0-1.46x slower per state)
            for t_g in range(n_near):
                g = near_list[t_g]
                m = winv[g]
                for u in range(gboff[B], gboff[B + 1]):
                    if near_fixed[g, B]:
                        break
                    ux = p[0, 0] * gsc[u, 0] + p[0, 1] * gsc[u, 1] + p[0, 2] * gsc[u, 2] + p[0, 3]
                    uy = p[1, 0] * gsc[u, 0] + p[1, 1] * gsc[u, 1] + p[1, 2] * gsc[u, 2] + p[1, 3]
                    uz = p[2, 0] * gsc[u, 0] + p[2, 1] * gsc[u, 1] + p[2, 2] * gsc[u, 2] + p[2, 3]
                    r = gsr[u] + d
                    dx = ux - wbound[g, 0]
                    dy = uy - wbound[g, 1]
                    dz = uz - wbound[g, 2]
                    rr = r + wbound[g, 3]
                    if dx * dx + dy * dy + dz * dz > rr * rr:
                        continue
                    gx = m[0, 0] * ux + m[0, 1] * uy + m[0, 2] * uz + m[0, 3]
                    gy = m[1, 0] * ux + m[1, 1] * uy + m[1, 2] * uz + m[1, 3]
                    gz = m[2, 0] * ux + m[2, 1] * uy + m[2, 2] * uz + m[2, 3]
                    if not _may_touch(fixed_data, fixed_meta, fixed_geo, fixed_pad, g, gx, gy, gz, r):
                        continue
                    for mm in range(gmoff[u], gmoff[u + 1]):
                        k = gmem[mm]
                        x = wc[k, 0]
                        y = wc[k, 1]
                        z = wc[k, 2]
                        r = sr[k] + d
                        dx = x - wbound[g, 0]
                        dy = y - wbound[g, 1]
                        dz = z - wbound[g, 2]
                        rr = r + wbound[g, 3]
                        if dx * dx + dy * dy + dz * dz > rr * rr:
                            continue
                        gx = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
                        gy = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
                        gz = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
                        if _may_touch(fixed_data, fixed_meta, fixed_geo, fixed_pad, g, gx, gy, gz, r):
                            near_fixed[g, B] = True
                            break
        if not hit_scene[s_i]:
            for t_i in range(n_deferred):
                k = deferred[t_i]
                B = sb[k]
                p = poses[s_i, sl[k]]
                if not frame_ready[B]:
                    _grid_frame(p, gframe[B], mB_inv, mB_all[B])
                    frame_ready[B] = True
                if stop_on_hit and _past_a_contact(stops, s_i):
                    # another thread's contact came first: this state's verdict is never read, and its exact
                    # tests (a pocket of hidden voxels: up to ms) would hold the motion check back
                    return s_i, hits, flagged
                if _children_hit(p, mB_all[B], B, k, margin[mrow, B], cc, cr, coff, runs, run_off, tris, tidx,
                                 floor_z, occ_sum, occ_grid, occ_near, occ_lo, occ_v, adata, ameta, ageo, run_w, cubes):
                    hit_scene[s_i] = True
                    break
        if hit_scene[s_i]:
            hits += 1
            if stop_on_hit:
                stops[first] = s_i
                return s_i + 1, hits, flagged
            continue  # in collision with the scene: the other tests cannot change the verdict
        col = nb
        for f in range(fixed_pairs.shape[0]):
            need[s_i, col] = near_fixed[fixed_pairs[f, 1], fixed_pairs[f, 0]]
            col += 1
        for pidx in range(self_pairs.shape[0]):
            a = self_pairs[pidx, 0]
            b = self_pairs[pidx, 1]
            hit = False
            dx = bcw[a, 0] - bcw[b, 0]
            dy = bcw[a, 1] - bcw[b, 1]
            dz = bcw[a, 2] - bcw[b, 2]
            dab = margin[mrow, a] + margin[mrow, b]
            rr = bsr[a] + bsr[b] + dab
            t = pair_tab[pidx]
            clear = dx * dx + dy * dy + dz * dz > rr * rr
            if not clear and t >= 0:
                # links a and a + 2: the 2-D joint-space clearance table decides first (cheaper than spheres)
                c1 = ptab_meta[t, 2]
                c2 = ptab_meta[t, 3]
                i1 = int(np.floor((qs[s_i, ptab_meta[t, 4]] - ptab_geo[t, 0]) / ptab_geo[t, 2] + 0.5))
                i2 = int(np.floor((qs[s_i, ptab_meta[t, 5]] - ptab_geo[t, 1]) / ptab_geo[t, 3] + 0.5))
                i1 = min(max(i1, 0), c1 - 1)
                i2 = min(max(i2, 0), c2 - 1)
                clear = ptab_data[ptab_meta[t, 1] + i1 * c2 + i2] > dab
            if clear:
                need[s_i, col] = False
                col += 1
                continue
            for body in (a, b):
                if not centres_ready[body]:
                    _sphere_centres(poses[s_i, sl[boff[body]]], sc, boff[body], boff[body + 1], wc)
                    centres_ready[body] = True
            for k1 in range(boff[a], boff[a + 1]):
                # this sphere against b's bounding sphere before b's spheres
                dx = wc[k1, 0] - bcw[b, 0]
                dy = wc[k1, 1] - bcw[b, 1]
                dz = wc[k1, 2] - bcw[b, 2]
                rr = sr[k1] + bsr[b] + dab
                if dx * dx + dy * dy + dz * dz > rr * rr:
                    continue
                for k2 in range(boff[b], boff[b + 1]):
                    dx = wc[k1, 0] - wc[k2, 0]
                    dy = wc[k1, 1] - wc[k2, 1]
                    dz = wc[k1, 2] - wc[k2, 2]
                    rr = sr[k1] + sr[k2] + dab
                    if dx * dx + dy * dy + dz * dz <= rr * rr:
                        hit = True
                        break
                if hit:
                    break
            need[s_i, col] = hit
            col += 1
        for c in range(need.shape[1]):
            if need[s_i, c]:
                flagged += 1
                break
    return n, hits, flagged


# Where ``_prepass_states``' arguments after qs put the arrays the wrappers below read (they pass the rest on as
# they come: the list is written out once, in ``_prepass_states``).
_HIT_SCENE = 22


@njit(cache=True, fastmath=False, nogil=True)
def prepass(qs, *args):
    """Per state, which exact tests might find a contact, on one thread: ``_prepass_states(qs, *args, 0, 1,
    stops)``, args everything after qs up to and including stop_on_hit. Returns (done, hits, flagged)."""
    return _prepass_states(qs, *args, 0, 1, np.full(1, qs.shape[0], np.int64))


@njit(cache=True, fastmath=False, nogil=True, parallel=True)
def prepass_threads(qs, *args):
    """``prepass`` on ``threads`` threads (args: prepass's, then threads): thread t takes states t, t + T, ...
    (interleaved, so a motion's states in bisection order spread over all of them), and the same (done, hits,
    flagged), need, hit_scene and poses (rows [:done]) as one thread. With ``stop_on_hit`` each share stops at
    its first scene contact or once past another's; done is one past the earliest, and the counts are taken
    again over the states before it. threads <= 1 (or a single state) runs ``prepass`` on this thread: no
    thread team is started."""
    threads = args[-1]
    stop_on_hit = args[-2]
    need = args[-4]
    hit_scene = args[_HIT_SCENE]
    n = qs.shape[0]
    T = min(threads, n)
    if T <= 1:
        return prepass(qs, *args[:-1])
    stops = np.full(T, n, np.int64)
    counts = np.zeros((T, 2), np.int64)
    for t in prange(T):
        _, h, f = _prepass_states(qs, *args[:-1], t, T, stops)
        counts[t, 0] = h
        counts[t, 1] = f
    first = n
    for t in range(T):
        first = min(first, stops[t])
    if not stop_on_hit or first >= n:
        hits = 0
        flagged = 0
        for t in range(T):
            hits += counts[t, 0]
            flagged += counts[t, 1]
        return n, hits, flagged
    # a contact at `first` decides: the counts over the states before it and itself (a state in contact counts
    # as a hit and never as flagged, as on one thread)
    hits = 0
    flagged = 0
    for s in range(first + 1):
        if hit_scene[s]:
            hits += 1
            continue
        for c in range(need.shape[1]):
            if need[s, c]:
                flagged += 1
                break
    return first + 1, hits, flagged


def occupancy_table(centers: np.ndarray, voxel_size: float, cells: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Voxel occupancy as (S (nx+1, ny+1, nz+1) int32 summed-volume table, grid (nx, ny, nz) uint32, lo (3,),
    ``near_planes`` of the grid).

    Cell (i, j, k) spans lo + [i, i+1) * voxel_size...; S[i, j, k] counts the
    occupied cells with indices < (i, j, k), so any box of cells is counted
    with 8 lookups. The grid holds FULL_CELL, or for a trimmed voxel the mask of its
    occupied sub-cells (``cells`` (N,) per centre; None: all full).
    """
    c = np.ascontiguousarray(np.asarray(centers, float).reshape(-1, 3))
    if len(c) == 0:
        raise ValueError("occupancy_table needs at least one voxel")
    lo = np.empty(3)
    idx = np.empty(c.shape, np.int64)
    shape = _lattice_indices(c, float(voxel_size), lo, idx) + 1
    grid = np.zeros(shape, np.uint32)
    occ = np.zeros(shape, np.uint8)  # a voxel with an empty sub-cell mask still counts: the table only prunes
    near = np.zeros((NEAR_CAP + 1, shape[0], shape[1], (shape[2] + 63) // 64), np.uint64)
    _mark(idx, np.full(len(c), FULL_CELL, np.uint32) if cells is None else np.asarray(cells, np.uint32), grid, occ,
          near[0])
    _grow(near)
    s = np.zeros(tuple(shape + 1), np.int32)
    _summed_volume(occ, s)
    return s, grid, lo, near


@njit(cache=True, nogil=True)
def _lattice_indices(c, vs, lo, idx):
    """lo = the centres' least coordinate per axis less vs / 2, idx[n] = floor((c[n] - lo) / vs + 1e-6) for
    centres c (N, 3), N > 0, in one call (numpy's minimum per column took as long as the indices); returns the
    largest index per axis (3,)."""
    for a in range(3):
        m = c[0, a]
        for n in range(1, c.shape[0]):
            m = min(m, c[n, a])
        lo[a] = m - vs / 2.0
    top = np.zeros(3, np.int64)
    for n in range(c.shape[0]):
        for a in range(3):
            i = int(np.floor((c[n, a] - lo[a]) / vs + 1e-6))
            idx[n, a] = i
            top[a] = max(top[a], i)
    return top


@njit(cache=True, nogil=True)
def _mark(idx, cells, grid, occ, bits):
    """grid[idx[n]] = cells[n] (the last one wins, as numpy's fancy assignment), occ[idx[n]] = 1 and its bit in
    ``bits`` (nx, ny, ceil(nz / 64)) set."""
    for n in range(idx.shape[0]):
        i, j, k = idx[n, 0], idx[n, 1], idx[n, 2]
        grid[i, j, k] = cells[n]
        occ[i, j, k] = 1
        bits[i, j, k >> 6] |= np.uint64(1) << np.uint64(k & 63)


@njit(cache=True, nogil=True)
def _summed_volume(occ, s):
    """s[i + 1, j + 1, k + 1] = the sum of ``occ`` (nx, ny, nz) over the cells with indices <= (i, j, k);
    s's first planes stay 0. Three running sums, one per axis (the inner loops run along contiguous rows:
    2.5x the one-pass inclusion-exclusion's speed), the same integers as three cumsums."""
    nx, ny, nz = occ.shape
    for i in range(nx):
        for j in range(ny):
            run = 0
            for k in range(nz):
                run += occ[i, j, k]
                s[i + 1, j + 1, k + 1] = run
        for j in range(1, ny):
            for k in range(1, nz + 1):
                s[i + 1, j + 1, k] += s[i + 1, j, k]
    for i in range(1, nx):
        for j in range(1, ny + 1):
            for k in range(1, nz + 1):
                s[i + 1, j, k] += s[i, j, k]


def pack_grids(grids) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """GridCover list -> (flat uint8 data in GRID_UNIT, (G, 4) int64 offset/shape, (G, 4) lo/h, (G,) pad)."""
    from .collision import GRID_PAD

    data, meta, geo, pad = [], [], [], []
    offset = 0
    for g in grids:
        arr = np.ascontiguousarray(np.clip(np.floor(np.asarray(g.lower, np.float64) / GRID_UNIT), 0, 255), np.uint8)
        data.append(arr.reshape(-1))
        meta.append([offset, *arr.shape])
        geo.append([*g.lo, g.h])
        pad.append(getattr(g, "pad", GRID_PAD) - g.h)
        offset += arr.size
    if not data:
        return np.zeros(1, np.uint8), np.zeros((0, 4), np.int64), np.zeros((0, 4)), np.zeros(0)
    return np.concatenate(data), np.asarray(meta, np.int64), np.asarray(geo, float), np.asarray(pad, float)


def pack_tables(tables, body_index: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ClearanceTable list -> (flat float32 data, (T, 6) int64 link/body/offset/counts, (T, 6) lo/step)."""
    data, meta, geo = [], [], []
    offset = 0
    for t in tables:
        arr = np.ascontiguousarray(t.lower, np.float32)
        counts = list(arr.shape) + [1] * (3 - arr.ndim)
        lo = list(t.lo) + [0.0] * (3 - len(t.lo))
        st = list(t.step) + [1.0] * (3 - len(t.step))
        data.append(arr.reshape(-1))
        meta.append([t.link, body_index[t.fixed], offset] + counts)
        geo.append(lo + st)
        offset += arr.size
    if not data:
        return np.zeros(1, np.float32), np.zeros((0, 6), np.int64), np.zeros((0, 6))
    return np.concatenate(data), np.asarray(meta, np.int64), np.asarray(geo, float)


def pack_pair_tables(tables: dict, self_pairs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PairTables (a -> table of links a, a + 2) for the checked ``self_pairs`` -> (flat float32 data,
    (T, 6) int64 pair index/offset/counts/joint indices, (T, 4) lo1, lo2, step1, step2)."""
    data, meta, geo = [], [], []
    offset = 0
    for p, (a, b) in enumerate(self_pairs):
        t = tables.get(a) if b == a + 2 else None
        if t is None:
            continue
        arr = np.ascontiguousarray(t.lower, np.float32)
        data.append(arr.reshape(-1))
        meta.append([p, offset, arr.shape[0], arr.shape[1], a + 1, a + 2])
        geo.append([t.lo[0], t.lo[1], t.step[0], t.step[1]])
        offset += arr.size
    if not data:
        return np.zeros(1, np.float32), np.zeros((0, 6), np.int64), np.zeros((0, 4))
    return np.concatenate(data), np.asarray(meta, np.int64), np.asarray(geo, float)

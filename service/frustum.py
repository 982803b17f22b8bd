"""Which voxels of the workspace lattice one camera cannot see at all (outside its view).

A depth frame says nothing about space outside the camera's frustum (outside the
image, nearer than its minimum range or beyond its maximum): a person standing
just out of view is not in the frame. Perception treats that space like any other
unseen space (occupied, then carved where the robot itself is), so a mount that
does not cover the arm's reach refuses motions into what it cannot see instead of
planning through it. A voxel counts as seen only when its whole cube lies inside
the frustum: all eight corners project into the image within range (the frustum
and the cube are convex, so that is exact).

Things rest on something: a person, a table or a box out of view stands on the
floor or on something else out of view, or on something seen. So an out-of-view
voxel is unseen space only when the column beneath it, down to the floor, meets
no space the frame shows to be free before it meets an obstacle, hidden space or
more out-of-view space (``supported``). Space out of view above a visibly empty
floor (above the top of the image, say) is not assumed full; space above a person
whose head leaves the image is. What support leaves out, something held out
over seen free space from out of view (an arm stretched in from outside the
image), perception's rule 6c covers where the image's edge cuts it (``within``).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from .camera import Camera


@njit(cache=True, nogil=True)
def _outside(k, pose, width, height, z_min, z_max, lo, vs, out):
    """out[i, j, l] = some corner of cell (i, j, l) (edge vs, lattice origin lo) falls outside the frustum
    of the camera (intrinsics k (3, 3), optical frame -> base pose (4, 4), image width x height)."""
    nx, ny, nz = out.shape
    r = pose[:3, :3]
    t = pose[:3, 3]
    # each corner once, then each cell from its 8 corners (marking the cells of every bad corner cost twice)
    bad = np.empty((nx + 1, ny + 1, nz + 1), np.bool_)
    for i in range(nx + 1):
        for j in range(ny + 1):
            for l in range(nz + 1):
                px = lo[0] + i * vs - t[0]
                py = lo[1] + j * vs - t[1]
                pz = lo[2] + l * vs - t[2]
                z = r[0, 2] * px + r[1, 2] * py + r[2, 2] * pz
                b = z < z_min or z > z_max
                if not b:
                    x = r[0, 0] * px + r[1, 0] * py + r[2, 0] * pz
                    y = r[0, 1] * px + r[1, 1] * py + r[2, 1] * pz
                    u = k[0, 0] * x / z + k[0, 2]
                    v = k[1, 1] * y / z + k[1, 2]
                    b = u < 0.0 or u > width or v < 0.0 or v > height
                bad[i, j, l] = b
    for i in range(nx):
        for j in range(ny):
            for l in range(nz):
                out[i, j, l] = (bad[i, j, l] or bad[i, j, l + 1] or bad[i, j + 1, l] or bad[i, j + 1, l + 1]
                                or bad[i + 1, j, l] or bad[i + 1, j, l + 1] or bad[i + 1, j + 1, l]
                                or bad[i + 1, j + 1, l + 1])


@functools.lru_cache(maxsize=16)
def _cached(k_bytes: bytes, pose_bytes: bytes, width: int, height: int, z_min: float, z_max: float,
            lo_bytes: bytes, vs: float, dims: tuple[int, int, int]) -> np.ndarray:
    out = np.zeros(dims, np.bool_)
    _outside(np.frombuffer(k_bytes).reshape(3, 3), np.frombuffer(pose_bytes).reshape(4, 4), float(width),
             float(height), z_min, z_max, np.frombuffer(lo_bytes), vs, out)
    out.setflags(write=False)
    return out


def outside_view(camera: Camera, z_min: float, z_max: float, lo: np.ndarray, vs: float,
                 dims: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) bool, read-only, cached per camera: True for the lattice cells (origin lo, edge vs)
    not wholly inside the camera's view between depths z_min and z_max (metres along the optical axis)."""
    return _cached(np.ascontiguousarray(camera.k, np.float64).tobytes(),
                   np.ascontiguousarray(camera.pose, np.float64).tobytes(), int(camera.width), int(camera.height),
                   float(z_min), float(z_max), np.ascontiguousarray(lo, np.float64).tobytes(), float(vs),
                   tuple(int(d) for d in dims))


@njit(cache=True, nogil=True)
def supported(outside, occupied):
    """(nx, ny, nz) bool: the out-of-view cells (``outside``) that rest, through out-of-view or occupied
    cells, on the floor (below cell 0) or on an occupied cell (``occupied``: seen or hidden), scanning
    each column upwards; an in-view cell that is not occupied (seen free) breaks the support."""
    nx, ny, nz = outside.shape
    out = np.zeros(outside.shape, np.bool_)
    for i in range(nx):
        for j in range(ny):
            held = True  # the floor
            for k in range(nz):
                if occupied[i, j, k]:
                    held = True
                elif outside[i, j, k]:
                    out[i, j, k] = held
                else:
                    held = False
    return out


@njit(cache=True, nogil=True)
def _behind_reading(depth, k, pose, stride, lo, vs, i, j, l, reach):
    """Cell (i, j, l) is in view and part of its cube may lie behind the depth reading of its pixel (its
    centre deeper than the reading minus ``reach``, the cube's half-diagonal): it is not seen free.
    depth: (h, w) metres at the strided pixels (NaN: no reading, which says nothing is there)."""
    px = lo[0] + (i + 0.5) * vs - pose[0, 3]
    py = lo[1] + (j + 0.5) * vs - pose[1, 3]
    pz = lo[2] + (l + 0.5) * vs - pose[2, 3]
    z = pose[0, 2] * px + pose[1, 2] * py + pose[2, 2] * pz
    if z <= 0.0:
        return False
    u = int((k[0, 0] * (pose[0, 0] * px + pose[1, 0] * py + pose[2, 0] * pz) / z + k[0, 2]) // stride)
    v = int((k[1, 1] * (pose[0, 1] * px + pose[1, 1] * py + pose[2, 1] * pz) / z + k[1, 2]) // stride)
    if u < 0 or v < 0 or u >= depth.shape[1] or v >= depth.shape[0]:
        return False
    d = depth[v, u]
    return d == d and z + reach > d


@njit(cache=True, nogil=True)
def _fill_down(occupied, depth, k, pose, stride, lo, vs, reach, box, out):
    """Mark in ``out`` the cells that are not seen free and lie under an occupied cell through such cells
    only, scanning each column downwards (only the cells under something occupied are projected). box (2, 3):
    the cells [box[0], box[1]) hold every occupied one (the columns outside it, and the cells above it, hold
    nothing to fill down from)."""
    for i in range(box[0, 0], box[1, 0]):
        for j in range(box[0, 1], box[1, 1]):
            held = False
            for l in range(box[1, 2] - 1, -1, -1):
                if occupied[i, j, l]:
                    held = True
                elif held and _behind_reading(depth, k, pose, stride, lo, vs, i, j, l, reach):
                    out[i, j, l] = True
                else:
                    held = False


def hidden_below(occupied: np.ndarray, depth_m: np.ndarray, camera: Camera, stride: int, lo: np.ndarray,
                 vs: float, box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(nx, ny, nz) bool: the space under something seen (``occupied``: the cells to fill down from) that the frame
    does not show to be free, down to the floor or to space it shows free. Things stand on something: a
    person seen from above hides her own body and legs far deeper than any fixed shadow depth, and so does
    a table's top hide its legs. depth_m: (H, W) metres, the frame's depth (the strided pixels are used).
    box: (lowest (3,), one past the highest (3,)) cell indices holding every occupied cell, when the caller
    knows them (None: the whole grid is scanned)."""
    out = np.zeros(occupied.shape, np.bool_)
    bounds = np.zeros((2, 3), np.int64)
    bounds[1] = occupied.shape
    if box is not None:
        bounds[0] = np.maximum(box[0], 0)
        bounds[1] = np.minimum(box[1], occupied.shape)
    # float32 as given (a float64 copy of the image cost ~0.4 ms; the comparisons are exact either way)
    _fill_down(occupied, np.ascontiguousarray(depth_m[::stride, ::stride], np.float32),
               np.ascontiguousarray(camera.k, np.float64), np.ascontiguousarray(camera.pose, np.float64),
               float(stride), np.asarray(lo, np.float64), float(vs), float(vs) * np.sqrt(3.0) / 2.0, bounds, out)
    return out


def within(occupied: np.ndarray, reach: float, vs: float, block: int = 4) -> np.ndarray:
    """(nx, ny, nz) bool: cells within ``reach`` metres of an ``occupied`` cell, or a little more (computed on
    blocks of ``block`` cells, then rounded up by a block's diagonal: never less)."""
    from .edt import squared_distance

    shape = np.asarray(occupied.shape)
    nb = -(-shape // block)
    coarse = np.zeros(tuple(nb), np.bool_)
    # the blocks holding an occupied cell, from the cells' indices (sparse: a scan of every cell cost ~1 ms)
    cells = lattice(occupied)
    if len(cells) == 0:
        return np.zeros(occupied.shape, np.bool_)
    coarse[tuple((cells // block).T)] = True
    cell = block * vs
    near = np.sqrt(squared_distance(coarse)) * cell <= reach + cell * np.sqrt(3.0)
    out = np.empty(occupied.shape, np.bool_)
    _spread(near, block, out)
    return out


@njit(cache=True, nogil=True)
def _spread(coarse, block, fine):
    """fine[i, j, k] = coarse[i // block, j // block, k // block]: each block row's cells worked out once and
    copied to the block's block x block rows (no division per cell)."""
    nx, ny, nz = fine.shape
    row = np.empty(nz, np.bool_)
    for a in range(coarse.shape[0]):
        for b in range(coarse.shape[1]):
            for k in range(nz):
                row[k] = coarse[a, b, k // block]
            for i in range(a * block, min((a + 1) * block, nx)):
                for j in range(b * block, min((b + 1) * block, ny)):
                    fine[i, j, :] = row


def lattice(mask: np.ndarray) -> np.ndarray:
    """(N, 3) int64: the indices of the True cells of ``mask`` (nx, ny, nz), in C order: np.argwhere's
    result, three times faster on perception's grids."""
    flat = np.flatnonzero(mask)
    out = np.empty((len(flat), 3), np.int64)
    rest, out[:, 2] = np.divmod(flat, mask.shape[2])
    out[:, 0], out[:, 1] = np.divmod(rest, mask.shape[1])
    return out

"""Which voxels the robot itself fills at one state: the exact carve of perception's hidden space.

Space the camera could not see (behind an obstacle, behind the robot, outside the
camera's view) is occupied for planning, except where the robot itself is at the
state the frame was taken (or at the goal the caller asserts is free): nothing
else can be there. A voxel is released only when its cube meets a body's closed
solid, decided on the bodies' own collision meshes:

* the cube meets a body's surface: every triangle is tested against the cubes its
  bounding box spans (separating axes, the same test the collision pre-pass uses
  for the scene, so a voxel this keeps never collides with the start state);
* the cube lies inside a body: cells enclosed by the body's touched cells (a hole
  fill per body, so a pocket between two bodies is never released).

A voxel 1.5 cm from the arm (3 cm voxels) is thus kept, where the old sampled-surface
test released everything within ~5.6 cm, including most of a box 1.8 cm behind
the forearm. ``slack`` grows each cube a little so float round-off at an exact
touch never leaves a kept voxel touching the start state.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from ._numba_cache import drop_stale_of
from ._prepass import _tri_cube

SLACK = 1e-4  # m: cube growth for the touch test (round-off only)


@functools.lru_cache(maxsize=128)
def _geometry(robot, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(hull vertices (H, 3), vertices (V, 3) float64, faces (T, 3) int64, used (U,) int64: the vertices some
    face holds) of body mesh ``key`` in its own frame; the convex hull's vertices bound the mesh exactly in
    every frame (a tenth of its vertices: the box per pose is cheap)."""
    mesh = robot.body_meshes[key]
    faces = np.ascontiguousarray(mesh.faces, np.int64)
    return (np.asarray(mesh.convex_hull.vertices, np.float64), np.ascontiguousarray(mesh.vertices, np.float64),
            faces, np.unique(faces))


@njit(cache=True, nogil=True)
def _touch(vertices, used, faces, pose, lo, vs, i0, out, slack):
    """Mark in ``out`` (a sub-grid whose cell (0,0,0) is lattice cell ``i0``) every cell whose cube
    (edge vs, lattice origin lo, grown by slack) meets one of the triangles ``faces`` (T, 3) of ``vertices``
    (V, 3) posed by ``pose`` (4, 4) (each vertex is posed once: a vertex is shared by ~6 triangles).
    ``used`` (U,): the vertices the faces hold; the cells holding one meet its triangles without a test."""
    nx, ny, nz = out.shape
    flat = out.reshape(-1)
    h = 0.5 * vs + slack
    inv = 1.0 / vs
    grow = slack * inv
    nv = vertices.shape[0]
    posed = np.empty((nv, 3))
    # each vertex's cell range along each axis (lows, highs: the floors of a triangle's box are its vertices'
    # extremes), and the flat index of its cell when the range is that one cell of out (else -1)
    span = np.empty((nv, 6), np.int64)
    cell = np.empty(nv, np.int64)
    for v in range(nv):
        x, y, z = vertices[v, 0], vertices[v, 1], vertices[v, 2]
        one = True
        for c in range(3):
            w_c = pose[c, 0] * x + pose[c, 1] * y + pose[c, 2] * z + pose[c, 3]
            posed[v, c] = w_c
            f = (w_c - lo[c]) * inv - i0[c]
            a = int(np.floor(f - grow))
            b = int(np.floor(f + grow))
            span[v, c] = a
            span[v, 3 + c] = b
            one = one and a == b and 0 <= a < out.shape[c]
        cell[v] = (span[v, 0] * ny + span[v, 1]) * nz + span[v, 2] if one else -1
    # The cells whose grown cube holds a vertex meet every triangle of it: marked first, they leave most
    # triangles (a 3 cm cell holds the whole of ~70% of them) with no cell to test.
    for n in range(used.shape[0]):
        v = used[n]
        if cell[v] >= 0:
            flat[cell[v]] = True
            continue
        for i in range(max(span[v, 0], 0), min(span[v, 3], nx - 1) + 1):
            for j in range(max(span[v, 1], 0), min(span[v, 4], ny - 1) + 1):
                for k in range(max(span[v, 2], 0), min(span[v, 5], nz - 1) + 1):
                    out[i, j, k] = True
    w = np.empty((3, 3))
    lo_i = np.empty(3, np.int64)
    hi_i = np.empty(3, np.int64)
    for t in range(faces.shape[0]):
        f0, f1, f2 = faces[t, 0], faces[t, 1], faces[t, 2]
        if cell[f0] >= 0 and cell[f0] == cell[f1] and cell[f0] == cell[f2]:
            continue  # the whole triangle lies in one (grown) cube: its vertices' cell, marked already
        for c in range(3):
            lo_i[c] = max(min(span[f0, c], span[f1, c], span[f2, c]), 0)
            hi_i[c] = min(max(span[f0, 3 + c], span[f1, 3 + c], span[f2, 3 + c]), out.shape[c] - 1)
        if lo_i[0] > hi_i[0] or lo_i[1] > hi_i[1] or lo_i[2] > hi_i[2]:
            continue
        loaded = False  # the posed vertices are loaded for the first cell that needs the test
        for i in range(lo_i[0], hi_i[0] + 1):
            for j in range(lo_i[1], hi_i[1] + 1):
                for k in range(lo_i[2], hi_i[2] + 1):
                    if out[i, j, k]:
                        continue
                    if not loaded:
                        for a in range(3):
                            for c in range(3):
                                w[a, c] = posed[faces[t, a], c]
                        loaded = True
                    cx = lo[0] + (i + i0[0] + 0.5) * vs
                    cy = lo[1] + (j + i0[1] + 0.5) * vs
                    cz = lo[2] + (k + i0[2] + 0.5) * vs
                    if _tri_cube(w[0, 0] - cx, w[0, 1] - cy, w[0, 2] - cz, w[1, 0] - cx, w[1, 1] - cy,
                                 w[1, 2] - cz, w[2, 0] - cx, w[2, 1] - cy, w[2, 2] - cz, h):
                        out[i, j, k] = True


def body_cells(robot, key: str, pose: np.ndarray, lo: np.ndarray, vs: float, dims: np.ndarray,
               slack: float = SLACK, box: tuple[np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """The lattice cells one body fills: (i0 (3,) int64, cells (a, b, c) bool), cells[i, j, k] for
    lattice cell i0 + (i, j, k); None when the body lies outside the grid (lattice origin lo,
    edge vs, dims cells). key: the body's collision mesh in the robot model; pose: (4, 4) body -> base;
    box: its ``_body_box`` when the caller has it already."""
    if box is None:
        box = _body_box(robot, key, pose, lo, vs, dims, slack)
    if box is None:
        return None
    i0, i1 = box
    _, vertices, faces, used = _geometry(robot, key)
    cells = np.zeros(tuple(i1 - i0), np.bool_)
    _touch(vertices, used, faces, np.ascontiguousarray(pose, np.float64), np.asarray(lo, np.float64),
           float(vs), i0, cells, float(slack))
    _fill_holes(cells)
    return i0, cells


def _body_box(robot, key: str, pose: np.ndarray, lo: np.ndarray, vs: float, dims: np.ndarray,
              slack: float = SLACK) -> tuple[np.ndarray, np.ndarray] | None:
    """(i0, i1) (3,) int64: the lattice cells [i0, i1) that body mesh ``key`` at ``pose`` can fill, with a cell
    to spare each way (None when it lies outside the grid)."""
    box = np.empty((2, 3), np.int64)
    if not _box(_geometry(robot, key)[0], np.ascontiguousarray(pose, np.float64), np.asarray(lo, np.float64),
                float(vs), np.asarray(dims, np.int64), float(slack), box):
        return None
    return box[0], box[1]


@njit(cache=True, nogil=True)
def _box(hull, pose, lo, vs, dims, slack, out):
    """_body_box's arithmetic in one call (numpy's per-call cost was 0.13 ms a body): out (2, 3) = (i0, i1);
    False when the box is empty."""
    for c in range(3):
        vmin, vmax = np.inf, -np.inf
        for v in range(hull.shape[0]):
            w = pose[c, 0] * hull[v, 0] + pose[c, 1] * hull[v, 1] + pose[c, 2] * hull[v, 2] + pose[c, 3]
            vmin = min(vmin, w)
            vmax = max(vmax, w)
        out[0, c] = max(int(np.floor((vmin - slack - lo[c]) / vs)) - 1, 0)
        out[1, c] = min(int(np.floor((vmax + slack - lo[c]) / vs)) + 2, dims[c])
        if out[1, c] <= out[0, c]:
            return False
    return True


@njit(cache=True, nogil=True)
def _fill_holes(cells):
    """scipy.ndimage.binary_fill_holes in place: every False cell not joined to the box's border through
    False cells (6-connected, scipy's default structure) becomes True (a flood from the border; scipy's
    iterated dilation took 0.2 ms a body)."""
    nx, ny, nz = cells.shape
    outside = np.zeros((nx, ny, nz), np.bool_)
    stack = np.empty((nx * ny * nz, 3), np.int64)
    top = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if (i == 0 or j == 0 or k == 0 or i == nx - 1 or j == ny - 1 or k == nz - 1) and not cells[i, j, k]:
                    outside[i, j, k] = True
                    stack[top, 0], stack[top, 1], stack[top, 2] = i, j, k
                    top += 1
    while top > 0:
        top -= 1
        i, j, k = stack[top, 0], stack[top, 1], stack[top, 2]
        for d in range(6):
            a, b, c = i, j, k
            if d == 0:
                a -= 1
            elif d == 1:
                a += 1
            elif d == 2:
                b -= 1
            elif d == 3:
                b += 1
            elif d == 4:
                c -= 1
            else:
                c += 1
            if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and not cells[a, b, c] and not outside[a, b, c]:
                outside[a, b, c] = True
                stack[top, 0], stack[top, 1], stack[top, 2] = a, b, c
                top += 1
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if not outside[i, j, k]:
                    cells[i, j, k] = True


def robot_cells(bodies, lo: np.ndarray, vs: float, dims: np.ndarray, wanted: np.ndarray | None = None,
                pool=None, ready: dict | None = None) -> np.ndarray:
    """(nx, ny, nz) bool: the lattice cells any of ``bodies`` fills (each with .robot, .key, .pose and
    .moving; a body that does not move with the planned arm is cached by its pose). ``wanted`` (nx, ny, nz)
    bool: only these cells are asked about; a moving body whose box holds none of them is skipped (its
    cells are left False). ``pool``: an executor that may take some of the moving bodies: each is offered
    to it, and this thread works out, from the last, every one it has not started (so an idle pool shares
    the work and a busy one costs nothing but the offers). ``ready``: {position in bodies: ``body_cells``'
    result} of moving bodies worked out already (``early_cells``), marked as they are."""
    out = np.zeros(tuple(int(d) for d in dims), np.bool_)
    lo = np.asarray(lo, np.float64)
    work = []  # (body, pose, box) of the moving bodies to work out
    for n, b in enumerate(bodies):
        pose = np.ascontiguousarray(b.pose, np.float64)
        if b.moving:
            box = _body_box(b.robot, b.key, pose, lo, vs, dims)
            if box is None or (wanted is not None
                               and not wanted[tuple(slice(int(a), int(c)) for a, c in zip(*box))].any()):
                continue
            if ready is not None and n in ready:
                _mark(out, ready[n])
            else:
                work.append((b, pose, box))
        else:
            _mark(out, _static_cells(b.robot, b.key, pose.tobytes(), lo.tobytes(), float(vs),
                                     tuple(int(d) for d in dims)))
    offered = [pool.submit(body_cells, b.robot, b.key, pose, lo, vs, dims, box=box) for b, pose, box in work] \
        if pool is not None and len(work) > 1 else None
    got, here = [None] * len(work), [False] * len(work)
    for n in range(len(work) - 1, -1, -1):
        if offered is None or offered[n].cancel():
            b, pose, box = work[n]
            got[n], here[n] = body_cells(b.robot, b.key, pose, lo, vs, dims, box=box), True
    for n in range(len(work)):
        _mark(out, got[n] if here[n] else offered[n].result())
    return out


def early_cells(bodies, lo: np.ndarray, vs: float, dims: np.ndarray, busy) -> dict:
    """``body_cells`` of the moving ``bodies``, from the last, for as long as ``busy()`` (a thread waiting for
    another's result works out part of what it needs later): {position in bodies: result}, for
    ``robot_cells(..., ready=)``."""
    done: dict = {}
    lo = np.asarray(lo, np.float64)
    for n in range(len(bodies) - 1, -1, -1):
        if not busy():
            break
        b = bodies[n]
        if b.moving:
            done[n] = body_cells(b.robot, b.key, np.ascontiguousarray(b.pose, np.float64), lo, vs, dims)
    return done


def _mark(out: np.ndarray, got: tuple[np.ndarray, np.ndarray] | None) -> None:
    """out |= one body's cells (``body_cells``' result; None: outside the grid)."""
    if got is not None:
        i0, cells = got
        out[tuple(slice(int(a), int(a) + n) for a, n in zip(i0, cells.shape))] |= cells


@functools.lru_cache(maxsize=256)
def _static_cells(robot, key: str, pose_bytes: bytes, lo_bytes: bytes, vs: float, dims: tuple[int, ...]):
    """body_cells for a body that stays put between requests (torso, pedestal, head, left arm), cached."""
    got = body_cells(robot, key, np.frombuffer(pose_bytes).reshape(4, 4), np.frombuffer(lo_bytes), vs, np.array(dims))
    if got is not None:
        got[1].setflags(write=False)
    return got


def release(bodies, centres: np.ndarray, lo: np.ndarray, vs: float, dims: np.ndarray) -> np.ndarray:
    """(N,) True for the voxels (centres (N, 3) on the lattice lo + (i + 0.5) vs) that a body fills."""
    if len(centres) == 0 or not bodies:
        return np.zeros(len(centres), np.bool_)
    shape = tuple(int(d) for d in dims)
    flat = _flat_cells(np.ascontiguousarray(centres, np.float64), np.asarray(lo, np.float64), float(vs),
                       np.asarray(shape, np.int64))
    wanted = np.zeros(shape, np.bool_)
    wanted.reshape(-1)[flat] = True
    filled = robot_cells(bodies, lo, vs, dims, wanted)
    return filled.reshape(-1)[flat]


@njit(cache=True, nogil=True)
def _flat_cells(centres, lo, vs, dims):
    """(N,) int64: the flat (C-order) lattice index of each point's cell, clipped to the grid."""
    out = np.empty(centres.shape[0], np.int64)
    for n in range(centres.shape[0]):
        f = 0
        for c in range(3):
            i = min(max(int(np.floor((centres[n, c] - lo[c]) / vs)), 0), dims[c] - 1)
            f = f * dims[c] + i
        out[n] = f
    return out


# _touch carries _prepass's triangle-cube test compiled into it: recompile after _prepass.py changes
drop_stale_of(_touch, __file__, ["_prepass.py"])

"""Trim a seen surface voxel to the part at or behind its surface: the part in front was seen to be free.

A 3 cm voxel with a reading in it makes the whole cube an obstacle, up to 3 cm in front of the surface
that was measured (the lattice does not follow the surface). A gripper 1-3 cm above a table then touches
a voxel and the start or goal is refused although it is free. Here each seen surface voxel gets a plane
fitted to the readings of its 3 x 3 x 3 neighbourhood of seen voxels (depth against normalised image
coordinates, least squares: one voxel holds only 2-20 readings at 3-4 m, where sigma(z) = coeff z^2 is
2-3 cm), and a 1 cm sub-cell (of 27) is released only when

* it lies wholly in front of the plane by more than
  ``pad = base + sigmas * (rms / sqrt(n) * extrapolation + unexplained)``, rms the fit's residual,
  rms / sqrt(n) its standard error, ``unexplained`` the part of rms the noise model does not account
  for (the surface's own departure from a plane);
* the neighbourhood is planar at the expected noise (rms <= rms_factor * sigma(z) + rms_slack) with at
  least ``min_points`` readings spread over a patch of the image, so edges, corners, thin things and
  noise the model does not expect keep the whole cube;
* no pixel it projects onto has a reading nearer than its far side (within noise), and at most
  ``max_holes`` (20%) of them have none (a sensor's random dropouts): the camera rays through it were
  seen to pass it (``observed_free``). Nothing hides it (an obstacle, a static body, a hole in the
  depth image); only the planned arm's own pixels are excepted, as perception's rule 6 continues what
  is seen around the arm behind it.

What is released is observed free space in front of a measured surface.

A voxel wholly in front of its neighbourhood's plane (every sub-cell released) holds nothing but readings
that lie in front of the surface. It is dropped (mask 0) only when they are as few as the surface's own
noise puts there: a count that a Poisson number of mean lam = N P(noise > g) reaches with probability at
least ``stray_p``, N the pixels of one voxel face at its depth, g its nearest corner's depth in front of
the plane (a thing
standing on the surface is seen as densely as the surface: at 2.6 m a 4 cm box's top puts 18 readings
into a voxel where the noise puts 1), and each within ``stray_sigmas`` sigma(z) of the plane: the noise (at 3 m sigma is
2 cm, so a table's readings scatter into the voxel above it, where a gripper 2-4 cm above the table
is), on a surface within ``stray_max_tilt_deg`` of horizontal (what things rest on; a person's curved side
departs from its plane more than a table does). Otherwise it is kept whole: something may stand there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import special, stats

from ._prepass import FULL_CELL

_ABC = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(3), indexing="ij"), -1).reshape(27, 3)
_CORNERS = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(4), indexing="ij"), -1).reshape(64, 3)
# corner lattice index (i * 4 + j) * 4 + k of each sub-cell's 8 corners: (27, 8)
_SUB_CORNERS = np.array([[((a + i) * 4 + (b + j)) * 4 + (c + k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
                         for a, b, c in _ABC])


@dataclass(frozen=True)
class TrimSettings:
    """When and how much a seen surface voxel is trimmed (metres)."""

    enabled: bool = True
    base: float = 0.006  # calibration and the robot model's own error
    sigmas: float = 3.0
    extrapolation: float = 1.3  # the plane is used within the middle third of the patch it was fitted to
    min_points: int = 20
    rms_factor: float = 1.25
    rms_slack: float = 0.001
    min_spread_px: float = 2.0  # readings must cover a patch of at least this many pixels each way
    # A sub-cell is released only if every pixel it projects onto has a reading no nearer than its far corner
    # less occluder_sigmas * sigma(z) + occluder_base: nothing (robot, obstacle, a hole) hides part of it.
    occluder_sigmas: float = 3.0
    occluder_base: float = 0.005
    # ... and at most this fraction of its pixels has no reading (random dropouts; 0: every pixel must read)
    max_holes: float = 0.2
    # A voxel wholly in front of the plane is dropped when it holds no more readings than the surface's noise
    # would put there with probability stray_p (module doc), each within stray_sigmas * sigma(z) of the
    # plane; otherwise it is kept whole (something as dense as the surface stands on it). stray_p 0: never.
    stray_p: float = 0.01
    stray_sigmas: float = 3.0
    stray_max_tilt_deg: float = 30.0  # and only where the plane is this close to horizontal


def observed_free(lows: np.ndarray, size: float, depth_m: np.ndarray, k: np.ndarray, pose: np.ndarray,
                  min_range: float, max_range: float, noise_coeff: float, settings: TrimSettings = TrimSettings(),
                  arm: np.ndarray | None = None) -> np.ndarray:
    """(J,) bool: cubes (min corners ``lows`` (J, 3), base frame, edge ``size``) wholly in view that every camera
    ray through them passes (within noise): each pixel they project onto has a reading no nearer than the cube's
    far corner less occluder_sigmas * sigma(z) + occluder_base. Nothing hides them, nothing was measured in
    them, and at most settings.max_holes of their pixels lack a reading. depth_m: (H, W) metres (NaN or 0: none). ``arm`` (H, W) bool,
    optional: pixels where the planned arm hides what is behind it; they do not count (what is seen around the
    arm continues behind it, as perception's rule 6 assumes; the carve takes the arm's own volume)."""
    out = np.zeros(len(lows), np.bool_)
    if len(lows):
        skip = np.zeros((1, 1), np.bool_) if arm is None else np.ascontiguousarray(arm, np.bool_)
        _observed_free(np.ascontiguousarray(lows, np.float64), float(size), np.ascontiguousarray(depth_m, np.float32),
                       np.ascontiguousarray(k, np.float64), np.ascontiguousarray(pose, np.float64), float(min_range),
                       float(max_range), float(noise_coeff), float(settings.occluder_sigmas),
                       float(settings.occluder_base), float(settings.max_holes), skip, arm is not None, out)
    return out


@njit(cache=True, nogil=True)
def _observed_free(lows, size, depth, k, pose, z_min, z_max, coeff, sigmas, base, max_holes, skip, use_skip, out):
    h, w = depth.shape
    for i in range(lows.shape[0]):
        u0, v0, u1, v1 = np.inf, np.inf, -np.inf, -np.inf
        znear, zfar = np.inf, -np.inf
        for c in range(8):
            p0 = lows[i, 0] + ((c >> 2) & 1) * size - pose[0, 3]
            p1 = lows[i, 1] + ((c >> 1) & 1) * size - pose[1, 3]
            p2 = lows[i, 2] + (c & 1) * size - pose[2, 3]
            x = pose[0, 0] * p0 + pose[1, 0] * p1 + pose[2, 0] * p2
            y = pose[0, 1] * p0 + pose[1, 1] * p1 + pose[2, 1] * p2
            z = pose[0, 2] * p0 + pose[1, 2] * p1 + pose[2, 2] * p2
            if z <= 1e-6:
                znear = -1.0
                break
            u = k[0, 0] * x / z + k[0, 2]
            v = k[1, 1] * y / z + k[1, 2]
            u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
            znear, zfar = min(znear, z), max(zfar, z)
        if znear < z_min or zfar > z_max:
            continue
        # pixel centres (j + 0.5, r + 0.5) inside the projected box; the box must lie within the image
        j0, j1 = int(np.floor(u0 - 0.5)), int(np.ceil(u1 - 0.5))
        r0, r1 = int(np.floor(v0 - 0.5)), int(np.ceil(v1 - 0.5))
        if j0 < 0 or r0 < 0 or j1 >= w or r1 >= h:
            continue
        limit = zfar - sigmas * coeff * zfar * zfar - base
        ok = True
        holes = 0
        seen = 0
        for r in range(r0, r1 + 1):
            for j in range(j0, j1 + 1):
                if use_skip and skip[r, j]:
                    continue
                d = depth[r, j]
                if np.isnan(d) or d <= 0.0:
                    holes += 1
                elif d > limit:
                    seen += 1
                else:  # a reading nearer than the cube: something is in front of it, or in it
                    ok = False
                    break
            if not ok:
                break
        # a few pixels without a reading (the sensor's random dropouts) do not hide a cube the others see through
        out[i] = ok and holes <= max_holes * (holes + seen)


def trim_cells(points_cam: np.ndarray, voxel_of: np.ndarray, lattice: np.ndarray, camera_pose: np.ndarray,
               k_matrix: np.ndarray, lo: np.ndarray, voxel_size: float, noise_coeff: float, depth_m: np.ndarray,
               ranges: tuple[float, float], settings: TrimSettings = TrimSettings(),
               arm: np.ndarray | None = None) -> np.ndarray:
    """Sub-cell masks (S,) uint32 of the S seen voxels (FULL_CELL: kept whole; 0: dropped, the surface's
    noise in front of it, see the module doc).

    points_cam: (M, 3) readings in the camera's optical frame (z = depth); voxel_of: (M,) index into
    ``lattice`` (S, 3), the lattice indices of the seen voxels (origin lo, edge voxel_size). A voxel's
    plane is fitted to the readings of its 3 x 3 x 3 neighbourhood of seen voxels (a voxel alone holds 2-20
    readings at 3-4 m, where sigma(z) is 2-3 cm: too few to average the noise out). camera_pose: (4, 4) optical frame -> base frame; k_matrix:
    the intrinsics. A sub-cell in front of the plane is released only if ``observed_free`` says every ray
    through it passes it (depth_m, ranges: (min, max) range; arm: as there).
    """
    z = np.ascontiguousarray(points_cam[:, 2])
    return trim_normalised(points_cam[:, 0] / z, points_cam[:, 1] / z, z, voxel_of, lattice, camera_pose, k_matrix,
                           lo, voxel_size, noise_coeff, depth_m, ranges, settings, arm)


def trim_normalised(x: np.ndarray, y: np.ndarray, z: np.ndarray, voxel_of: np.ndarray, lattice: np.ndarray,
                    camera_pose: np.ndarray, k_matrix: np.ndarray, lo: np.ndarray, voxel_size: float,
                    noise_coeff: float, depth_m: np.ndarray, ranges: tuple[float, float],
                    settings: TrimSettings = TrimSettings(), arm: np.ndarray | None = None) -> np.ndarray:
    """``trim_cells`` on readings given as normalised image coordinates x = X / Z, y = Y / Z and depth z = Z
    (each (M,), the optical frame; ``seen_readings`` makes them from base-frame points)."""
    fx = float(k_matrix[0, 0])
    k = len(lattice)
    cells = np.full(k, FULL_CELL, np.uint32)
    if k == 0 or len(z) == 0 or not settings.enabled:
        return cells
    # raw moments per seen voxel, about a common origin (the readings' mean) for precision
    ox, oy, oz = x.mean(), y.mean(), z.mean()
    raw = x, y, z  # as measured, for the noise test below
    per = _moments(x, y, z, ox, oy, oz, np.ascontiguousarray(voxel_of, np.int64), k)  # (S, 10)
    nb = _neighbours(np.ascontiguousarray(lattice, np.int64), _ABC)  # (S, 27): row of each neighbour, -1: none
    agg = _neighbour_sums(per, nb)  # (S, 10)
    # the readings must span a patch, not a line: both principal spreads of (xn, yn) above min_spread_px pixels
    spread = (settings.min_spread_px / fx) ** 2
    idx, mx, my, mz, b, c, pad = _plane_fits(agg, ox, oy, oz, spread, float(settings.min_points),
                                              settings.rms_factor, settings.rms_slack, noise_coeff, settings.base,
                                              settings.sigmas, settings.extrapolation)
    if len(idx) == 0:
        return cells
    centres = lo + (lattice[idx] + 0.5) * voxel_size
    s = voxel_size / 3.0
    rot, eye = camera_pose[:3, :3], camera_pose[:3, 3]
    # the 4 x 4 x 4 corners of the 27 sub-cells against each voxel's plane, in the camera frame
    free, gaps = _in_front(centres, s, np.ascontiguousarray(eye), np.ascontiguousarray(rot), mx, my, mz, b, c, pad,
                           _SUB_CORNERS)
    jj, aa = np.nonzero(free)
    if len(jj):  # and the camera saw through it: nothing hides it, nothing was measured in it
        lows = centres[jj] - 1.5 * s + _ABC[aa] * s
        free[jj, aa] = observed_free(lows, s, depth_m, k_matrix, camera_pose, ranges[0], ranges[1], noise_coeff,
                                     settings, arm)
    mask = _kept_bits(free)
    whole = mask == 0  # every sub-cell in front of the plane: only readings in front of the surface are in it
    if whole.any():
        sel = np.nonzero(whole)[0]
        gap = gaps[sel]  # depth of the nearest corner in front of the plane
        sigma_v = noise_coeff * mz[sel] ** 2
        lam = (fx * voxel_size / mz[sel]) ** 2 * 0.5 * special.erfc(gap / (sigma_v * np.sqrt(2.0)))
        stray = _surface_noise(idx[sel], voxel_of, *raw, mx[sel], my[sel], mz[sel], b[sel], c[sel],
                               lam, settings.stray_p, noise_coeff, settings.stray_sigmas)
        # only above surfaces things rest on (tables, shelves): a person's curved side departs from its plane
        stray &= _up(mx[sel], my[sel], mz[sel], b[sel], c[sel], rot) >= np.cos(np.radians(settings.stray_max_tilt_deg))
        # a wholly-in-front voxel that is not noise is something standing on the surface: its neighbours may be
        # its edges (a box top over four voxels puts few readings in some of them), so they are kept too
        standing = np.zeros(k, np.bool_)
        standing[idx[sel[~stray]]] = True
        near = nb[idx[sel]]
        stray &= ~((near >= 0) & standing[np.maximum(near, 0)]).any(axis=1)
        mask[sel[~stray]] = FULL_CELL
    cells[idx] = mask
    return cells


@njit(cache=True, nogil=True, error_model="numpy")
def _plane_fits(agg, ox, oy, oz, spread, min_points, rms_factor, rms_slack, coeff, base, sigmas, extrapolation):
    """Each voxel's plane depth = mz + b (x - mx) + c (y - my) fitted by least squares to its neighbourhood's
    sums ``agg`` (S, 10) (``_moments``' columns, about the origin o), and which voxels may be trimmed: at least
    ``min_points`` readings over a patch (both principal spreads of (x, y) squared above ``spread``), planar at
    the expected noise (rms <= rms_factor * sigma(z) + rms_slack). Returns (idx (K,) those voxels, then for
    each mx, my, mz (the plane's centre, o added back), b, c and pad (the release margin, module doc), each
    (K,)); one pass (numpy's ~60 array operations took ~1.5 ms for 2,000 voxels)."""
    s_count = agg.shape[0]
    idx = np.empty(s_count, np.int64)
    out = np.empty((6, s_count))
    k = 0
    for i in range(s_count):
        n, sx, sy, sz = agg[i, 0], agg[i, 1], agg[i, 2], agg[i, 3]
        sxx, sxy, syy, sxz, syz, szz = agg[i, 4], agg[i, 5], agg[i, 6], agg[i, 7], agg[i, 8], agg[i, 9]
        safe = max(n, 1.0)
        mx, my, mz = sx / safe, sy / safe, sz / safe
        cxx, cxy, cyy = sxx - sx * mx, sxy - sx * my, syy - sy * my
        cxz, cyz, czz = sxz - sx * mz, syz - sy * mz, szz - sz * mz
        det = cxx * cyy - cxy * cxy
        if not (n >= min_points and det > (spread * safe) ** 2):
            continue
        inv = 1.0 / det
        b = (cyy * cxz - cxy * cyz) * inv
        c = (cxx * cyz - cxy * cxz) * inv
        rms = np.sqrt(max(czz - b * cxz - c * cyz, 0.0) / safe)
        depth = mz + oz
        sigma = coeff * depth * depth
        if not (rms <= rms_factor * sigma + rms_slack):
            continue
        # what the noise model does not explain is taken as the surface's own departure from the plane
        unexplained = np.sqrt(max(rms ** 2 - sigma ** 2, 0.0))
        idx[k] = i
        out[0, k], out[1, k], out[2, k] = mx + ox, my + oy, mz + oz
        out[3, k], out[4, k] = b, c
        out[5, k] = base + sigmas * rms / np.sqrt(n) * extrapolation + sigmas * unexplained
        k += 1
    return idx[:k], out[0, :k], out[1, :k], out[2, :k], out[3, :k], out[4, :k], out[5, :k]


@njit(cache=True, nogil=True)
def _kept_bits(free):
    """(J,) uint32: per voxel, the bits of its sub-cells that are not ``free`` (J, 27)."""
    out = np.zeros(free.shape[0], np.uint32)
    for j in range(free.shape[0]):
        m = np.uint32(0)
        for a in range(27):
            if not free[j, a]:
                m |= np.uint32(1) << np.uint32(a)
        out[j] = m
    return out


@njit(cache=True, nogil=True)
def _moments(x, y, z, ox, oy, oz, voxel_of, k):
    """(k, 10): per voxel, the sums of 1, x, y, z, xx, xy, yy, xz, yz, zz over its readings (x, y, z (M,) less
    the origin o; voxel_of (M,) their voxels), each added in reading order: np.bincount's sums."""
    per = np.zeros((k, 10))
    for i in range(x.shape[0]):
        a = x[i] - ox
        b = y[i] - oy
        c = z[i] - oz
        r = voxel_of[i]
        per[r, 0] += 1.0
        per[r, 1] += a
        per[r, 2] += b
        per[r, 3] += c
        per[r, 4] += a * a
        per[r, 5] += a * b
        per[r, 6] += b * b
        per[r, 7] += a * c
        per[r, 8] += b * c
        per[r, 9] += c * c
    return per


def seen_readings(points: np.ndarray, key: np.ndarray, seen_flat: np.ndarray, camera_pose: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The readings that fall in seen voxels, as ``trim_normalised`` takes them: (x, y, z, voxel_of), each (M',).
    points (M, 3) base frame, key (M,) int64 their voxels' flat lattice indices, seen_flat (S,) the seen
    voxels' flat indices, ascending (voxel_of indexes it); camera_pose (4, 4) optical frame -> base frame."""
    rows = np.full(int(seen_flat[-1] - seen_flat[0]) + 1 if len(seen_flat) else 1, -1, np.int64)
    return _seen_readings(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(key, np.int64),
                          np.ascontiguousarray(seen_flat, np.int64), np.ascontiguousarray(camera_pose, np.float64),
                          rows)


@njit(cache=True, nogil=True)
def _seen_readings(points, key, seen_flat, pose, rows):
    first = seen_flat[0] if seen_flat.shape[0] else 0
    for s in range(seen_flat.shape[0]):
        rows[seen_flat[s] - first] = s
    m = points.shape[0]
    x = np.empty(m)
    y = np.empty(m)
    z = np.empty(m)
    voxel_of = np.empty(m, np.int64)
    n = 0
    for i in range(m):
        f = key[i] - first
        if f < 0 or f >= rows.shape[0] or rows[f] < 0:
            continue  # its voxel fell under min_points
        d0 = points[i, 0] - pose[0, 3]
        d1 = points[i, 1] - pose[1, 3]
        d2 = points[i, 2] - pose[2, 3]
        cz = d0 * pose[0, 2] + d1 * pose[1, 2] + d2 * pose[2, 2]
        x[n] = (d0 * pose[0, 0] + d1 * pose[1, 0] + d2 * pose[2, 0]) / cz
        y[n] = (d0 * pose[0, 1] + d1 * pose[1, 1] + d2 * pose[2, 1]) / cz
        z[n] = cz
        voxel_of[n] = rows[f]
        n += 1
    return x[:n], y[:n], z[:n], voxel_of[:n]


@njit(cache=True, nogil=True, error_model="numpy")
def _in_front(centres, s, eye, rot, mx, my, mz, b, c, pad, sub_corners):
    """(free (J, 27) bool, gap (J,)): which of the 27 sub-cells (edge s) of the voxels centred at ``centres``
    (J, 3) lie wholly in front of their voxel's plane depth = mz + b (x - mx) + c (y - my) (x, y normalised
    image coordinates) by more than ``pad`` (J,) (all 8 corners do, in front of the camera too), and the depth
    of each voxel's corner nearest the plane in front of it (min over its 64 corners of plane - depth).
    eye, rot: the camera's position and rotation in the base frame; sub_corners (27, 8): the module's corner
    lattice (corners numbered as in _CORNERS)."""
    nj = centres.shape[0]
    free = np.empty((nj, 27), np.bool_)
    gap = np.empty(nj)
    front = np.empty(64, np.bool_)
    # the corners' camera coordinates are affine in their lattice index: the lowest corner's, plus s * rot's
    # rows (a base-frame step along x, y, z seen from the camera) per step
    sx0, sx1, sx2 = s * rot[0, 0], s * rot[0, 1], s * rot[0, 2]
    sy0, sy1, sy2 = s * rot[1, 0], s * rot[1, 1], s * rot[1, 2]
    sz0, sz1, sz2 = s * rot[2, 0], s * rot[2, 1], s * rot[2, 2]
    for j in range(nj):
        g = np.inf
        d0 = centres[j, 0] - 1.5 * s - eye[0]
        d1 = centres[j, 1] - 1.5 * s - eye[1]
        d2 = centres[j, 2] - 1.5 * s - eye[2]
        ax = d0 * rot[0, 0] + d1 * rot[1, 0] + d2 * rot[2, 0]
        ay = d0 * rot[0, 1] + d1 * rot[1, 1] + d2 * rot[2, 1]
        az = d0 * rot[0, 2] + d1 * rot[1, 2] + d2 * rot[2, 2]
        q = 0
        for ia in range(4):  # corners in _CORNERS' order: (a * 4 + b) * 4 + c
            for ib in range(4):
                cx = ax + ia * sx0 + ib * sy0
                cy = ay + ia * sx1 + ib * sy1
                cz = az + ia * sx2 + ib * sy2
                for ic in range(4):
                    plane = mz[j] + b[j] * (cx / cz - mx[j]) + c[j] * (cy / cz - my[j])
                    front[q] = cz > 0 and cz < plane - pad[j]
                    g = min(g, plane - cz)
                    q += 1
                    cx += sz0
                    cy += sz1
                    cz += sz2
        gap[j] = g
        for a in range(27):
            ok = True
            for m in range(8):
                ok = ok and front[sub_corners[a, m]]
            free[j, a] = ok
    return free, gap


@njit(cache=True, nogil=True)
def _neighbours(lattice, abc):
    """(S, 27) int64: for each of the S distinct lattice cells (S, 3), the row in ``lattice`` of its neighbour
    at offset abc[m] - 1 (abc (27, 3): the 3 x 3 x 3 block), -1 where that cell is not in the lattice."""
    s = lattice.shape[0]
    out = np.full((s, 27), -1, np.int64)
    if s == 0:
        return out
    lo = lattice[0].copy()
    hi = lattice[0].copy()
    for i in range(s):
        for a in range(3):
            lo[a] = min(lo[a], lattice[i, a])
            hi[a] = max(hi[a], lattice[i, a])
    where = np.full((hi[0] - lo[0] + 3, hi[1] - lo[1] + 3, hi[2] - lo[2] + 3), -1, np.int64)
    for i in range(s):
        where[lattice[i, 0] - lo[0] + 1, lattice[i, 1] - lo[1] + 1, lattice[i, 2] - lo[2] + 1] = i
    for i in range(s):
        x, y, z = lattice[i, 0] - lo[0], lattice[i, 1] - lo[1], lattice[i, 2] - lo[2]
        for m in range(27):
            out[i, m] = where[x + abc[m, 0], y + abc[m, 1], z + abc[m, 2]]
    return out


@njit(cache=True, nogil=True)
def _neighbour_sums(per, nb):
    """(S, 10): per voxel, the sum of ``per`` (S, 10) over its neighbours (rows ``nb`` (S, 27), -1: none),
    added in neighbour order."""
    out = np.zeros(per.shape)
    for i in range(nb.shape[0]):
        for j in range(nb.shape[1]):
            r = nb[i, j]
            if r >= 0:
                for m in range(per.shape[1]):
                    out[i, m] += per[r, m]
    return out


def _up(mx: np.ndarray, my: np.ndarray, mz: np.ndarray, b: np.ndarray, c: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(V,) the base-frame z component of the unit normal of the planes depth = mz + b (x - mx) + c (y - my)
    (x, y normalised image coordinates) at (mx, my); ``rot`` the optical frame's rotation in the base frame."""
    ray = np.stack([mx, my, np.ones_like(mx)], axis=1)
    du = b[:, None] * ray + mz[:, None] * np.array([1.0, 0.0, 0.0])  # d(point)/dx
    dv = c[:, None] * ray + mz[:, None] * np.array([0.0, 1.0, 0.0])  # d(point)/dy
    n = np.cross(du, dv) @ rot.T
    return np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)


def _surface_noise(voxels: np.ndarray, voxel_of: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                   mx: np.ndarray, my: np.ndarray, mz: np.ndarray, b: np.ndarray, c: np.ndarray,
                   lam: np.ndarray, p_min: float, noise_coeff: float, sigmas: float) -> np.ndarray:
    """(V,) bool: the readings of each of ``voxels`` (V,) are the surface's noise: as many as a Poisson count of
    mean ``lam`` (V,) reaches with probability >= p_min, each within sigmas * sigma(z) of its plane
    z = mz + b (x - mx) + c (y - my). x, y, z: (M,) the readings (normalised image coordinates, depth);
    voxel_of (M,) their voxels. p_min 0: never."""
    where = np.full(int(voxel_of.max()) + 1 if len(voxel_of) else 1, -1, np.int64)
    where[voxels] = np.arange(len(voxels))
    row = where[voxel_of]
    mine = np.nonzero(row >= 0)[0]
    r = row[mine]
    count = np.bincount(r, minlength=len(voxels))
    off = mz[r] + b[r] * (x[mine] - mx[r]) + c[r] * (y[mine] - my[r]) - z[mine]  # > 0: in front of the plane
    far = off > sigmas * noise_coeff * z[mine] ** 2
    likely = stats.poisson.sf(count - 1, lam) >= p_min  # P(N >= count)
    return (p_min > 0) & (count > 0) & likely & (np.bincount(r, far, minlength=len(voxels)) == 0)

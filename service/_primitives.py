"""Compiled (numba) margin test of an arm body's triangles against analytic primitives and the floor.

``body_near`` answers "might body b come within d of the scene?" for scenes of
spheres, capsules, cylinders and boxes (the certificate's question,
``CollisionChecker.clear``), in tens of microseconds where FCL's distance on the
body's mesh takes about a millisecond. It is conservative, never the other way:

* sphere and capsule: the exact distance from each triangle to the centre or
  the axis segment, against radius + d, the radius that of the circumscribing
  shape of the polygonal mesh FCL checks them as (``scene._ICO2_SCALE``,
  ``scene._CIRCUM``: every verdict of the checker is about that mesh);
* cylinder: tested as the capsule of the same axis and (circumscribing) radius,
  which holds its mesh;
* box: the triangle against the box grown by d on every side (separating axes),
  which holds the box's d-neighbourhood (it says "near" up to d * sqrt(3) away
  at a corner);
* floor: a triangle corner at or below floor_z + d.

A child sphere or run of triangles is tested only when the primitive's signed
distance at its centre (1-Lipschitz) does not already prove it farther than its
radius + d. Pure functions of arrays; collision.py packs them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._numba_cache import drop_stale_of
from ._prepass import _tri_cube

SPHERE, CAPSULE, BOX = 0, 1, 2


def pack_primitives(obstacles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scene primitives -> ((P,) int64 kind, (P, 4, 4) base -> primitive frame, (P, 3) parameters: sphere
    (R, 0, 0), capsule (R, half-length, 0) (a cylinder too: its capsule holds it), box (half extents)). R is
    the radius that holds the primitive's mesh (``Sphere.mesh``, ``Capsule.mesh``, ``Cylinder.mesh``)."""
    from .scene import _CIRCUM, _ICO2_SCALE, Box, Capsule, Cylinder, Sphere

    kinds, invs, pars = [], [], []
    for ob in obstacles:
        inv = np.linalg.inv(np.asarray(ob.pose, np.float64))
        if isinstance(ob, Sphere):
            kinds.append(SPHERE)
            pars.append((float(ob.radius) * _ICO2_SCALE, 0.0, 0.0))
        elif isinstance(ob, (Capsule, Cylinder)):
            kinds.append(CAPSULE)
            pars.append((float(ob.radius) * _CIRCUM, float(ob.length) / 2.0, 0.0))
        elif isinstance(ob, Box):
            kinds.append(BOX)
            pars.append(tuple(float(s) / 2.0 for s in ob.size))
        else:
            raise TypeError(f"no compiled margin test for {type(ob).__name__}")
        invs.append(inv)
    if not kinds:
        return np.zeros(0, np.int64), np.zeros((0, 4, 4)), np.zeros((0, 3))
    return np.asarray(kinds, np.int64), np.ascontiguousarray(np.stack(invs)), np.asarray(pars, np.float64)


@njit(cache=True, nogil=True)
def _local(m, x, y, z):
    return (m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3],
            m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3],
            m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3])


@njit(cache=True, nogil=True)
def signed_distance(kind, m, par, x, y, z):
    """Signed distance from base-frame point (x, y, z) to primitive (kind, base -> local m, par); a lower bound
    for a cylinder (its capsule's)."""
    lx, ly, lz = _local(m, x, y, z)
    if kind == SPHERE:
        return np.sqrt(lx * lx + ly * ly + lz * lz) - par[0]
    if kind == CAPSULE:
        cz = lz - min(max(lz, -par[1]), par[1])
        return np.sqrt(lx * lx + ly * ly + cz * cz) - par[0]
    qx = abs(lx) - par[0]
    qy = abs(ly) - par[1]
    qz = abs(lz) - par[2]
    ox = max(qx, 0.0)
    oy = max(qy, 0.0)
    oz = max(qz, 0.0)
    return np.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, qy, qz), 0.0)


@njit(cache=True, nogil=True)
def _dot(ax, ay, az, bx, by, bz):
    return ax * bx + ay * by + az * bz


@njit(cache=True, nogil=True)
def point_triangle_sq(px, py, pz, t):
    """Squared distance from point p to triangle t (3, 3) (Ericson, closest point by Voronoi regions)."""
    ax, ay, az = t[0, 0], t[0, 1], t[0, 2]
    abx, aby, abz = t[1, 0] - ax, t[1, 1] - ay, t[1, 2] - az
    acx, acy, acz = t[2, 0] - ax, t[2, 1] - ay, t[2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = _dot(abx, aby, abz, apx, apy, apz)
    d2 = _dot(acx, acy, acz, apx, apy, apz)
    if d1 <= 0.0 and d2 <= 0.0:
        cx, cy, cz = ax, ay, az
    else:
        bpx, bpy, bpz = px - t[1, 0], py - t[1, 1], pz - t[1, 2]
        d3 = _dot(abx, aby, abz, bpx, bpy, bpz)
        d4 = _dot(acx, acy, acz, bpx, bpy, bpz)
        cpx, cpy, cpz = px - t[2, 0], py - t[2, 1], pz - t[2, 2]
        d5 = _dot(abx, aby, abz, cpx, cpy, cpz)
        d6 = _dot(acx, acy, acz, cpx, cpy, cpz)
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            cx, cy, cz = t[1, 0], t[1, 1], t[1, 2]
        elif d6 >= 0.0 and d5 <= d6:
            cx, cy, cz = t[2, 0], t[2, 1], t[2, 2]
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            v = d1 / (d1 - d3) if d1 != d3 else 0.0
            cx, cy, cz = ax + v * abx, ay + v * aby, az + v * abz
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            w = d2 / (d2 - d6) if d2 != d6 else 0.0
            cx, cy, cz = ax + w * acx, ay + w * acy, az + w * acz
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            den = (d4 - d3) + (d5 - d6)
            w = (d4 - d3) / den if den != 0.0 else 0.0
            cx = t[1, 0] + w * (t[2, 0] - t[1, 0])
            cy = t[1, 1] + w * (t[2, 1] - t[1, 1])
            cz = t[1, 2] + w * (t[2, 2] - t[1, 2])
        else:
            den = va + vb + vc
            if den == 0.0:  # a degenerate triangle: its corners
                return min(apx * apx + apy * apy + apz * apz, bpx * bpx + bpy * bpy + bpz * bpz,
                           cpx * cpx + cpy * cpy + cpz * cpz)
            v = vb / den
            w = vc / den
            cx, cy, cz = ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w
    dx, dy, dz = px - cx, py - cy, pz - cz
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def segment_segment_sq(p1x, p1y, p1z, q1x, q1y, q1z, p2x, p2y, p2z, q2x, q2y, q2z):
    """Squared distance between segments p1-q1 and p2-q2 (Ericson, ClosestPtSegmentSegment)."""
    d1x, d1y, d1z = q1x - p1x, q1y - p1y, q1z - p1z
    d2x, d2y, d2z = q2x - p2x, q2y - p2y, q2z - p2z
    rx, ry, rz = p1x - p2x, p1y - p2y, p1z - p2z
    a = _dot(d1x, d1y, d1z, d1x, d1y, d1z)
    e = _dot(d2x, d2y, d2z, d2x, d2y, d2z)
    f = _dot(d2x, d2y, d2z, rx, ry, rz)
    eps = 1e-18
    if a <= eps and e <= eps:
        s = 0.0
        t = 0.0
    elif a <= eps:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = _dot(d1x, d1y, d1z, rx, ry, rz)
        if e <= eps:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = _dot(d1x, d1y, d1z, d2x, d2y, d2z)
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > eps * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    dx = p1x + d1x * s - (p2x + d2x * t)
    dy = p1y + d1y * s - (p2y + d2y * t)
    dz = p1z + d1z * s - (p2z + d2z * t)
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def _segment_crosses(t, h):
    """True when the segment (0, 0, -h)-(0, 0, h) meets triangle t (3, 3) (local frame; the capsule's axis)."""
    # the triangle's edges seen along z: the axis crosses the triangle's projection, then its plane within
    ax, ay, bx, by, cx, cy = t[0, 0], t[0, 1], t[1, 0], t[1, 1], t[2, 0], t[2, 1]
    w0 = bx * cy - by * cx  # barycentric areas of the origin (0, 0) in the xy projection
    w1 = cx * ay - cy * ax
    w2 = ax * by - ay * bx
    if not ((w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0) or (w0 <= 0.0 and w1 <= 0.0 and w2 <= 0.0)):
        return False
    s = w0 + w1 + w2
    if s == 0.0:
        return False  # the triangle is seen edge-on: the edge distances decide
    z = (w0 * t[0, 2] + w1 * t[1, 2] + w2 * t[2, 2]) / s
    return -h <= z <= h


@njit(cache=True, nogil=True)
def axis_triangle_sq(t, h):
    """Squared distance from the segment (0, 0, -h)-(0, 0, h) to triangle t (3, 3)."""
    if _segment_crosses(t, h):
        return 0.0
    best = min(point_triangle_sq(0.0, 0.0, -h, t), point_triangle_sq(0.0, 0.0, h, t))
    for a in range(3):
        b = (a + 1) % 3
        best = min(best, segment_segment_sq(0.0, 0.0, -h, 0.0, 0.0, h, t[a, 0], t[a, 1], t[a, 2],
                                            t[b, 0], t[b, 1], t[b, 2]))
    return best


@njit(cache=True, nogil=True)
def _tri_box(t, hx, hy, hz):
    """Triangle t (3, 3) (box frame) vs the box of half extents (hx, hy, hz): separating axes, by scaling
    to the unit cube along each axis (an affine map keeps intersection)."""
    return _tri_cube(t[0, 0] / hx, t[0, 1] / hy, t[0, 2] / hz, t[1, 0] / hx, t[1, 1] / hy, t[1, 2] / hz,
                     t[2, 0] / hx, t[2, 1] / hy, t[2, 2] / hz, 1.0)


@njit(cache=True, nogil=True)
def triangle_near(t, kind, par, d):
    """Triangle t (3, 3) in the primitive's frame within d of it (conservative for boxes and cylinders)."""
    if kind == SPHERE:
        r = par[0] + d
        return point_triangle_sq(0.0, 0.0, 0.0, t) <= r * r
    if kind == CAPSULE:
        r = par[0] + d
        return axis_triangle_sq(t, par[1]) <= r * r
    return _tri_box(t, par[0] + d, par[1] + d, par[2] + d)


@njit(cache=True, nogil=True)
def body_near(p, b, d, boff, coff, cc, cr, runs, run_off, tris, tidx, floor_z, kinds, invs, pars):
    """True when arm body b (its link posed by p (4, 4)) might lie within d of a primitive or the floor; False
    proves every triangle of it farther than d from all of them. boff/coff/cc/cr/runs/run_off/tris/tidx: the
    checker's packed spheres, children, runs and triangles (``_prepass.prepass``)."""
    npr = kinds.shape[0]
    near = np.zeros(npr, np.bool_)
    composed = np.zeros(npr, np.bool_)
    link_to = np.empty((npr, 4, 4))  # body's link frame -> primitive frame, composed on first use
    loc = np.empty((3, 3))
    for j in range(coff[boff[b]], coff[boff[b + 1]]):
        x, y, z = _local(p, cc[j, 0], cc[j, 1], cc[j, 2])
        r = cr[j] + d
        floor = z - r <= floor_z
        any_near = floor
        for g in range(npr):
            near[g] = signed_distance(kinds[g], invs[g], pars[g], x, y, z) <= r
            any_near = any_near or near[g]
        if not any_near:
            continue
        for u in range(run_off[j], run_off[j + 1]):
            ux, uy, uz = _local(p, runs[u, 0], runs[u, 1], runs[u, 2])
            ru = runs[u, 3] + d
            for g in range(npr):
                if not near[g] or signed_distance(kinds[g], invs[g], pars[g], ux, uy, uz) > ru:
                    continue
                if not composed[g]:
                    m = invs[g]
                    for a in range(4):
                        for c in range(4):
                            link_to[g, a, c] = m[a, 0] * p[0, c] + m[a, 1] * p[1, c] + m[a, 2] * p[2, c] + m[a, 3] * p[3, c]
                    composed[g] = True
                mg = link_to[g]
                for ti in range(int(runs[u, 4]), int(runs[u, 5])):
                    tt = tidx[ti]
                    for a in range(3):
                        loc[a, 0], loc[a, 1], loc[a, 2] = _local(mg, tris[tt, a, 0], tris[tt, a, 1], tris[tt, a, 2])
                    if triangle_near(loc, kinds[g], pars[g], d):
                        return True
            if floor and uz - ru <= floor_z:
                for ti in range(int(runs[u, 4]), int(runs[u, 5])):
                    tt = tidx[ti]
                    for a in range(3):
                        if _local(p, tris[tt, a, 0], tris[tt, a, 1], tris[tt, a, 2])[2] <= floor_z + d:
                            return True
    return False


# the kernels above carry _prepass's helpers compiled into them: recompile after _prepass.py changes
drop_stale_of(body_near, __file__, ["_prepass.py"])

"""Offline builders of the robot's collision assets (run by scripts/vendor_baxter.py).

The runtime checker (service/collision.py) only loads what these write into the
robot directory: two-level sphere covers of the arm's bodies and the triangles
each sphere meets, conservative surface-distance grids of the fixed bodies and of the arm's own bodies,
clearance tables of the proximal links against the torso and pedestal, pair
tables of arm links one link apart, and the measured always-touching pairs.
"""

from __future__ import annotations

import fcl
import numpy as np
from numba import njit
import trimesh
from scipy.cluster.vq import kmeans2

from ._prepass import ARM_GRID_UNIT
from .collision import (
    _SPHERE_PARTS,
    ArmGrid,
    GRID_PAD,
    SQRT3_2,
    ClearanceTable,
    GridCover,
    PairTable,
    sphere_triangles,
)
from .robot import ARM_BODIES, ENVELOPE, WORLD_BODIES, Robot, RobotState
from .scene import bvh_model


def _enclosing(tri: np.ndarray) -> tuple[np.ndarray, float]:
    """A sphere containing every vertex of triangles (T, 3, 3): box centre, farthest vertex (+0.1 mm)."""
    pts = tri.reshape(-1, 3)
    c = 0.5 * (pts.min(0) + pts.max(0))
    return c, float(np.linalg.norm(pts - c, axis=1).max() + 1e-4)


def bounding_spheres(mesh: trimesh.Trimesh, n: int, seed: int = 0, children: int = 0,
                     edge: float = 0.015) -> tuple[np.ndarray, ...]:
    """Cover a mesh with n spheres, each containing every vertex of its triangles.

    A sphere is convex, so containing a triangle's 3 vertices means containing the
    triangle: the union covers the whole surface. Returns centres (n, 3), radii (n,);
    with ``children`` > 0 also a second level: each sphere's triangles split into
    up to ``children`` tighter spheres (child centres (C, 3), radii (C,), and
    offsets (n + 1,): sphere k's children are offsets[k]:offsets[k+1]). A
    triangle belongs to one child of the sphere that holds it, so the children
    of a sphere cover everything the sphere is there for.
    """
    # Small triangles make compact clusters (a long sliver would stretch its sphere).
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge, max_iter=30)
    tri = v[f]  # (F, 3, 3)
    cent = tri.mean(axis=1)
    n = max(1, min(n, len(cent)))
    rng = np.random.default_rng(seed)
    _, label = kmeans2(cent, n, minit="++", seed=rng)
    centres, radii, kids_c, kids_r, offsets = [], [], [], [], [0]
    for k in range(n):
        mine = label == k
        if not mine.any():
            continue
        c, r = _enclosing(tri[mine])
        centres.append(c)
        radii.append(r)
        if children:
            sub_tri, sub_cent = tri[mine], cent[mine]
            m = max(1, min(children, len(sub_cent)))
            _, sub = kmeans2(sub_cent, m, minit="++", seed=rng) if m > 1 else (None, np.zeros(len(sub_cent), int))
            for j in range(m):
                if (sub == j).any():
                    cc, rr = _enclosing(sub_tri[sub == j])
                    kids_c.append(cc)
                    kids_r.append(rr)
            offsets.append(len(kids_r))
    if not children:
        return np.asarray(centres), np.asarray(radii)
    return np.asarray(centres), np.asarray(radii), np.asarray(kids_c), np.asarray(kids_r), np.asarray(offsets, np.int64)


def surface_distance_grid(mesh: trimesh.Trimesh, h: float = 0.01, exact_band: float = 0.0) -> GridCover:
    """Conservative surface-distance grid of a mesh (exact Euclidean transform of its rasterised surface).

    Surface cells are those holding a vertex of the mesh subdivided to edges <= h;
    every surface point is within h/sqrt(3) of such a vertex and each vertex within
    h*sqrt(3)/2 of its cell's node; a query point is within h*sqrt(3)/2 of its
    node. Hence lower = EDT - h*(sqrt(3) + 1/sqrt(3)). Nodes within ``exact_band``
    of the surface get the tighter exact bound: distance(node) - h*sqrt(3)/2.
    """
    from scipy import ndimage

    v, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=h, max_iter=40)
    lo = v.min(0) - GRID_PAD
    shape = np.ceil((v.max(0) + GRID_PAD - lo) / h).astype(int) + 1
    occ = np.zeros(shape, bool)
    idx = np.rint((v - lo) / h).astype(int)
    occ[tuple(idx.T)] = True
    edt = ndimage.distance_transform_edt(~occ) * h
    lower = np.maximum(edt - h * (np.sqrt(3.0) + 1.0 / np.sqrt(3.0)), 0.0)
    if exact_band > 0:
        # Near the surface, where the bound decides, use the exact node distance: a query within
        # h*sqrt(3)/2 of its node is at most that much closer.
        band = np.argwhere(edt < exact_band)
        nodes = lo + band * h
        exact = np.empty(len(band))
        for s in range(0, len(band), 200_000):
            _, exact[s:s + 200_000], _ = trimesh.proximity.closest_point(mesh, nodes[s:s + 200_000])
        lower[tuple(band.T)] = np.maximum(exact - h * SQRT3_2, 0.0)
    return GridCover(lo=lo, h=h, lower=lower.astype(np.float32))


ARM_GRID_H = 0.002  # arm bodies' distance grids: 2 mm nodes, bound 4.6 mm below the true distance
ARM_GRID_PAD = 0.04  # metres beyond the mesh's box (a 3 cm voxel's half-diagonal is 2.6 cm)
ARM_GRID_BAND = 0.015  # exact node distances this close to the surface (a sub-cell's tests are decided there)


def arm_distance_grid(mesh: trimesh.Trimesh, h: float = ARM_GRID_H, pad: float = ARM_GRID_PAD,
                      exact_band: float = ARM_GRID_BAND) -> ArmGrid:
    """A moving arm body's conservative surface-distance grid in its mesh's frame, for the collision
    kernel's voxel-side test (``_prepass._child_hits_cubes``): uint8 lower bounds in ARM_GRID_UNIT.

    Same bound as ``surface_distance_grid`` (EDT of the rasterised subdivided surface less
    h (sqrt(3) + 1/sqrt(3)); exact node distances less h sqrt(3)/2 within ``exact_band``), over the mesh's
    box grown by ``pad`` only: a query outside rounds to no node and is at least pad - h/2 from the box,
    hence from the mesh.
    """
    from scipy import ndimage

    v, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=h, max_iter=40)
    lo = np.asarray(mesh.bounds[0], float) - pad
    shape = np.ceil((np.asarray(mesh.bounds[1], float) + pad - lo) / h).astype(int) + 1
    occ = np.zeros(shape, bool)
    occ[tuple(np.rint((v - lo) / h).astype(int).T)] = True
    edt = ndimage.distance_transform_edt(~occ) * h
    lower = np.maximum(edt - h * (np.sqrt(3.0) + 1.0 / np.sqrt(3.0)), 0.0)
    if exact_band > 0:
        # Where the kernel's tests are decided (within a sub-cell's reach of the surface) the exact node
        # distance, less the query's h*sqrt(3)/2: the bound tightens from 4.6 mm to 1.7 mm below the truth.
        band = np.argwhere(edt < exact_band)
        nodes = lo + band * h
        # the true distance is at most the EDT plus a rounded vertex's offset: search that far
        reach = edt[tuple(band.T)] + h * SQRT3_2 + 1e-6
        exact = exact_distances(np.asarray(mesh.triangles, float), nodes, reach)
        lower[tuple(band.T)] = np.maximum(exact - h * SQRT3_2, 0.0)
    units = np.clip(np.floor(lower / ARM_GRID_UNIT), 0, 255).astype(np.uint8)  # floored: stays a lower bound
    return ArmGrid(lo=lo, h=h, outside=pad - 0.5 * h, lower=units)


def exact_distances(tris: np.ndarray, points: np.ndarray, reach: np.ndarray, cell: float = 0.005) -> np.ndarray:
    """Exact distance (M,) from each point (M, 3) to the triangles (T, 3, 3), for points whose nearest
    triangle is known to lie within ``reach`` (M,) metres: triangles are bucketed by their boxes on a grid
    of ``cell`` and each point scans only the buckets within its reach."""
    lo = tris.reshape(-1, 3).min(0) - cell
    tlo = np.floor((tris.min(1) - lo) / cell).astype(np.int64)
    thi = np.floor((tris.max(1) - lo) / cell).astype(np.int64)
    dims = thi.max(0) + 2
    keys, owners = [], []
    for t in range(len(tris)):  # every bucket a triangle's box meets
        ii, jj, kk = np.meshgrid(*[np.arange(tlo[t, a], thi[t, a] + 1) for a in range(3)], indexing="ij")
        k = (ii.ravel() * dims[1] + jj.ravel()) * dims[2] + kk.ravel()
        keys.append(k)
        owners.append(np.full(len(k), t))
    keys, owners = np.concatenate(keys), np.concatenate(owners)
    order = np.argsort(keys, kind="stable")
    start = np.searchsorted(keys[order], np.arange(int(np.prod(dims)) + 1))
    return _exact_distances(tris, np.asarray(points, float), np.asarray(reach, float), lo, cell, dims,
                            start, owners[order])


@njit(cache=True)
def _point_segment_d2(p, a, b):
    ab = b - a
    den = ab @ ab
    t = 0.0 if den <= 0.0 else min(max((p - a) @ ab / den, 0.0), 1.0)
    d = p - (a + t * ab)
    return d @ d


@njit(cache=True)
def _point_triangle_d2(p, a, b, c):
    """Squared distance from point p to triangle abc (Ericson, Real-Time Collision Detection, 5.1.5); a
    degenerate triangle is its three edges."""
    ab = b - a
    ac = c - a
    n = np.cross(ab, ac)
    if n @ n <= 1e-24 * max((ab @ ab) * (ac @ ac), 1e-300):
        return min(_point_segment_d2(p, a, b), _point_segment_d2(p, b, c), _point_segment_d2(p, c, a))
    ap = p - a
    d1 = ab @ ap
    d2 = ac @ ap
    if d1 <= 0.0 and d2 <= 0.0:
        q = a
    else:
        bp = p - b
        d3 = ab @ bp
        d4 = ac @ bp
        if d3 >= 0.0 and d4 <= d3:
            q = b
        else:
            vc = d1 * d4 - d3 * d2
            if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                q = a + (d1 / (d1 - d3)) * ab
            else:
                cp = p - c
                d5 = ab @ cp
                d6 = ac @ cp
                if d6 >= 0.0 and d5 <= d6:
                    q = c
                else:
                    vb = d5 * d2 - d1 * d6
                    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                        q = a + (d2 / (d2 - d6)) * ac
                    else:
                        va = d3 * d6 - d5 * d4
                        if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
                            q = b + ((d4 - d3) / ((d4 - d3) + (d5 - d6))) * (c - b)
                        else:
                            den = 1.0 / (va + vb + vc)
                            q = a + ab * (vb * den) + ac * (vc * den)
    d = p - q
    return d @ d


@njit(cache=True)
def _exact_distances(tris, points, reach, lo, cell, dims, start, owners):
    out = np.empty(len(points))
    stamp = np.full(len(tris), -1, np.int64)
    for m in range(len(points)):
        p = points[m]
        best = np.inf
        lo_i = np.floor((p - reach[m] - lo) / cell).astype(np.int64)
        hi_i = np.floor((p + reach[m] - lo) / cell).astype(np.int64)
        for i in range(max(lo_i[0], 0), min(hi_i[0], dims[0] - 1) + 1):
            for j in range(max(lo_i[1], 0), min(hi_i[1], dims[1] - 1) + 1):
                for k in range(max(lo_i[2], 0), min(hi_i[2], dims[2] - 1) + 1):
                    key = (i * dims[1] + j) * dims[2] + k
                    for e in range(start[key], start[key + 1]):
                        t = owners[e]
                        if stamp[t] == m:
                            continue
                        stamp[t] = m
                        d2 = _point_triangle_d2(p, tris[t, 0], tris[t, 1], tris[t, 2])
                        if d2 < best:
                            best = d2
        out[m] = np.sqrt(best)
    return out


def save_arm_grids(path, grids: dict[str, ArmGrid]) -> None:
    arrays = {}
    for name, g in grids.items():
        arrays[f"{name}.lo"] = g.lo
        arrays[f"{name}.h"] = np.array(g.h)
        arrays[f"{name}.outside"] = np.array(g.outside)
        arrays[f"{name}.lower"] = g.lower
    np.savez_compressed(path, **arrays)


def save_grids(path, grids: dict[str, GridCover]) -> None:
    arrays = {}
    for name, g in grids.items():
        arrays[f"{name}.lo"] = g.lo
        arrays[f"{name}.h"] = np.array(g.h)
        # millimetres, floored (a smaller bound stays conservative), clipped to uint16
        arrays[f"{name}.lower_mm"] = np.clip(np.floor(g.lower * 1000.0), 0, 65535).astype(np.uint16)
    np.savez_compressed(path, **arrays)


def body_lipschitz(robot: Robot, link: int, rng: np.random.Generator | None = None, n: int = 500) -> float:
    """Metres a vertex of body ``link`` moves per radian of max-norm motion of joints 0..link (sampled bound x 1.2)."""
    rng = rng or np.random.default_rng(0)
    poses = robot.fk(robot.sample_uniform(rng, n))
    v = np.asarray(robot.link_meshes[link].vertices)[::7]
    world = np.einsum("nij,vj->nvi", poses[:, link, :3, :3], v) + poses[:, link, None, :3, 3]
    total = 0.0
    for j in range(link + 1):
        rel = world - poses[:, j, None, :3, 3]
        axis = poses[:, j, None, :3, 2]
        along = np.einsum("nvi,nvi->nv", rel, np.broadcast_to(axis, rel.shape))
        total += float(np.linalg.norm(rel - along[..., None] * axis, axis=-1).max())
    return 1.2 * total


def clearance_table(robot: Robot, link: int, fixed: str, step: float) -> ClearanceTable:
    """Clearance of arm link ``link`` (0 or 1) to a world body that never moves (torso, pedestal)."""
    lim = robot.joint_limits[: link + 1]
    counts = np.ceil((lim[:, 1] - lim[:, 0]) / step).astype(int) + 1
    steps = (lim[:, 1] - lim[:, 0]) / (counts - 1)
    axes = [lim[j, 0] + steps[j] * np.arange(counts[j]) for j in range(link + 1)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, link + 1)
    q = np.zeros((len(grid), robot.dof))
    q[:, : link + 1] = grid
    poses = robot.fk(q)[:, link]
    body = fcl.CollisionObject(bvh_model(robot.link_meshes[link]), fcl.Transform())
    fixed_pose = robot.body_poses(RobotState.default())[fixed]
    other = fcl.CollisionObject(bvh_model(robot.body_meshes[fixed]), fcl.Transform(fixed_pose[:3, :3], fixed_pose[:3, 3]))
    dist = np.empty(len(grid))
    for i, pose in enumerate(poses):
        body.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
        dist[i] = fcl.distance(body, other, fcl.DistanceRequest(), fcl.DistanceResult())
    margin = body_lipschitz(robot, link) * float(steps.max()) / 2.0
    return ClearanceTable(link, fixed, lim[:, 0].copy(), steps, (dist - margin).reshape(tuple(counts)).astype(np.float32))


def _relative_pose(robot: Robot, a: int, q1: float, q2: float) -> np.ndarray:
    def rz(q):
        c, s_ = np.cos(q), np.sin(q)
        m = np.eye(4)
        m[:2, :2] = [[c, -s_], [s_, c]]
        return m

    o = robot.joint_origins
    return o[a + 1] @ rz(q1) @ o[a + 2] @ rz(q2)


def pair_table(robot: Robot, a: int, step: float) -> PairTable:
    """Clearance of arm link a + 2 to arm link a over the joints between them (FCL distance on the meshes)."""
    lim = robot.joint_limits[a + 1: a + 3]
    counts = np.ceil((lim[:, 1] - lim[:, 0]) / step).astype(int) + 1
    steps = (lim[:, 1] - lim[:, 0]) / (counts - 1)
    body_a = fcl.CollisionObject(bvh_model(robot.link_meshes[a]), fcl.Transform())
    body_b = fcl.CollisionObject(bvh_model(robot.link_meshes[a + 2]), fcl.Transform())
    v = np.asarray(robot.link_meshes[a + 2].vertices)
    # metres a vertex of b moves per radian of each joint: its distance to that joint's axis (x 1.2)
    d2 = float(np.linalg.norm(v[:, :2], axis=1).max())
    d1 = 0.0
    for q2 in np.linspace(lim[1, 0], lim[1, 1], 64):
        c, s_ = np.cos(q2), np.sin(q2)
        rz = np.eye(4)
        rz[:2, :2] = [[c, -s_], [s_, c]]
        in1 = v[::5] @ (robot.joint_origins[a + 2] @ rz)[:3, :3].T + (robot.joint_origins[a + 2] @ rz)[:3, 3]
        d1 = max(d1, float(np.linalg.norm(in1[:, :2], axis=1).max()))
    margin = 1.2 * (d1 + d2) * float(steps.max()) / 2.0
    lower = np.empty(tuple(counts), np.float32)
    for i in range(counts[0]):
        q1 = lim[0, 0] + steps[0] * i
        for j in range(counts[1]):
            pose = _relative_pose(robot, a, q1, lim[1, 0] + steps[1] * j)
            body_b.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
            lower[i, j] = fcl.distance(body_a, body_b, fcl.DistanceRequest(), fcl.DistanceResult()) - margin
    return PairTable(a, lim[:, 0].copy(), steps, lower)


def save_pair_tables(path, tables: list[PairTable]) -> None:
    arrays = {}
    for t in tables:
        arrays[f"{t.a}.lo"], arrays[f"{t.a}.step"], arrays[f"{t.a}.lower"] = t.lo, t.step, t.lower
    np.savez_compressed(path, **arrays)


def save_tables(path, tables: list[ClearanceTable]) -> None:
    arrays = {}
    for t in tables:
        key = f"{t.link}:{t.fixed}"
        arrays[key + ".lo"], arrays[key + ".step"], arrays[key + ".lower"] = t.lo, t.step, t.lower
    np.savez_compressed(path, **arrays)


# Spheres per arm body (tighter with more; the pre-pass cost grows linearly).
SPHERES_PER_BODY = {"right_upper_shoulder": 24, "right_lower_shoulder": 16, "right_upper_elbow": 20,
                    "right_lower_elbow": 16, "right_upper_forearm": 20, "right_lower_forearm": 16,
                    "right_wrist": 20, "r_gripper_l_finger": 8, "r_gripper_r_finger": 8}


CHILDREN_PER_SPHERE = 8


def sphere_covers(robot: Robot) -> dict[str, tuple[np.ndarray, ...]]:
    """Two-level conservative sphere cover of every arm body's mesh (and finger envelope), in its own frame:
    (centres, radii, child centres, child radii, child offsets)."""
    out = {}
    for key, mesh in robot.body_meshes.items():
        body = key.split(ENVELOPE)[0]
        if body in SPHERES_PER_BODY:
            out[key] = bounding_spheres(mesh, SPHERES_PER_BODY[body], children=CHILDREN_PER_SPHERE, edge=0.006)
    return out


def save_sphere_triangles(path, robot: Robot, covers: dict) -> None:
    """Per child sphere, the triangles of its body that meet it (see sphere_triangles), for the exact scene test."""
    arrays = {}
    for k, (c, r, cc, cr, coff) in covers.items():
        _, off, idx = sphere_triangles(robot.body_meshes[k], cc, cr)
        arrays[k + ".off"], arrays[k + ".idx"] = off, idx.astype(np.int32)
    np.savez_compressed(path, **arrays)


def save_spheres(path, covers: dict) -> None:
    np.savez_compressed(path, **{f"{k}.{part}": arr for k, cover in covers.items()
                                 for part, arr in zip(_SPHERE_PARTS, cover)})


def always_touching(robot: Robot, n: int = 2000, rng: np.random.Generator | None = None) -> list[tuple[str, str]]:
    """Arm-body pairs (with each other or with world bodies) in contact in >= 99.5% of random states.

    Such pairs touch by construction (a cable guide resting on the next link):
    checking them would refuse every state. Measured on the exact meshes.
    """
    rng = rng or np.random.default_rng(0)
    state = RobotState.default()
    objs = {k: fcl.CollisionObject(bvh_model(m), fcl.Transform()) for k, m in robot.body_meshes.items()}
    world = robot.body_poses(state)
    for name in WORLD_BODIES:
        key = robot.mesh_key(name, state)
        objs[key].setTransform(fcl.Transform(world[name][:3, :3], world[name][:3, 3]))
    pairs = [(a, b) for i, a in enumerate(ARM_BODIES) for b in ARM_BODIES[i + 1:] + WORLD_BODIES
             if not robot.allowed(a, b)]
    hits = np.zeros(len(pairs))
    qs = robot.sample_uniform(rng, n)
    for q in qs:
        poses = robot.body_poses(state.with_arm(q))
        for a in ARM_BODIES:
            key = robot.mesh_key(a, state)
            objs[key].setTransform(fcl.Transform(poses[a][:3, :3], poses[a][:3, 3]))
        for k, (a, b) in enumerate(pairs):
            hits[k] += fcl.collide(objs[robot.mesh_key(a, state)], objs[robot.mesh_key(b, state)],
                                   fcl.CollisionRequest(), fcl.CollisionResult()) > 0
    return [pairs[k] for k in np.nonzero(hits >= 0.995 * n)[0]]



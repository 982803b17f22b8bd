"""State and motion validity: the right arm's meshes vs scene, fixed robot bodies and itself.

Two layers give one verdict:

* exact: python-fcl on the vendored collision meshes (Baxter's visual meshes,
  one BVH per body) against a broadphase manager of the scene, the robot's
  other bodies posed at the request's state (torso, pedestal, head at its pan,
  left arm and left fingers) and the arm's own non-adjacent bodies, fingers
  included (allowed pairs: adjacent in the tree and measured always-touching
  only; never the arm against torso, head or the other arm).
* fast path: every arm body is covered by a few bounding spheres (each sphere
  contains whole triangles, so the cover is conservative) and every obstacle
  by a KD-tree of voxel centres with a covering margin. A body whose spheres
  are all certainly clear skips FCL; only bodies (and self pairs) that might
  touch go to FCL. The fast path never changes a verdict, it only skips work
  whose answer is certainly "free" (tests compare it with exact FCL).

All functions take batches: q (N, 7) radians -> (N,) bool.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import fcl
import numpy as np
import trimesh

from ._pairs import chunk_runs, pack_triangle_grids, resolve_pairs
from ._prepass import occupancy_table, pack_grids, pack_pair_tables, pack_tables, prepass_threads
from ._primitives import body_near, pack_primitives
from .robot import ARM_BODIES, ENVELOPE, WORLD_BODIES, Robot, RobotState
from .scene import Scene, VoxelOccupancy, bvh_model

SQRT3_2 = np.sqrt(3.0) / 2.0

# A path interval is certified once both of its ends clear everything by half its sweep (path_certified);
# one that cannot be certified with margins down to 0.01 mm is refused: the body comes that close to
# something (or touches it) there, closer than FCL's distances and the voxels can be trusted to resolve.
CERTIFY_MIN_MARGIN = 1e-5
# The largest margin of a first pass; it sets the samples' spacing wherever that is finer than the caller's
# resolution (everywhere at 0.01 rad). 4 mm: 39k samples on 27 recorded paths where 2 mm (with the old 0.003
# rad spacing) took 63k, the certificate 1.40 -> 1.17-1.21 s in all; 6 mm 33k but each test dearer, 32 mm
# 2.1 s (RESULTS.md, "Eleventh round").
CERTIFY_MAX_MARGIN = 0.004
# With mesh obstacles in the scene (their margin tests near a surface are FCL's distance, ~1 ms a call) the first
# pass keeps to 2 mm: at 4 mm more samples fall to FCL (one planner test's certificate 3.3 -> 4.8 s). Analytic
# primitives have a compiled margin test (``_primitives``) and take the 4 mm of voxels.
CERTIFY_MAX_MARGIN_FCL = 0.002

# Near-contact pairs the compiled triangle test (_pairs) decides faster than FCL on the meshes, pair by pair:
# those where two measurements on flagged uniform states (benchmarks/collision.py's pair table, RESULTS.md
# "Collision speed") agreed it was faster: small arm links against the left arm's lower links and gripper,
# and the lower shoulder. Elsewhere (the torso, head, the big shoulder meshes, the dense finger meshes as the
# query side) FCL was as fast or up to 10x faster on uniform states. Checkers no longer default to this set
# but to "all" (every pair compiled): on the states planners query in perceived scenes that measured faster
# overall (median in-service rate +5%, 59 held-out problems) and keeps FCL off the hot path entirely (one
# timed-out plan made 4,199 FCL calls under this set); the certificate's margin tests need every pair's grids
# anyway, so "all" costs no extra build. Both routes give the same verdict (tests/test_collision.py).
COMPILED_PAIRS = frozenset(frozenset(p) for p in (
    ("right_lower_forearm", "left_lower_forearm"), ("right_upper_forearm", "left_lower_elbow"), ("right_lower_forearm", "left_lower_elbow"),
    ("right_upper_forearm", "left_upper_elbow"), ("right_lower_forearm", "left_wrist"),
    ("right_wrist", "left_lower_forearm"), ("right_lower_shoulder", "right_lower_forearm"),
    ("right_lower_shoulder", "right_wrist"), ("right_lower_elbow", "left_upper_shoulder"),
    ("right_lower_elbow", "left_lower_forearm"), ("right_lower_forearm", "l_gripper_r_finger"),
    ("right_wrist", "l_gripper_r_finger"),
))


class CollisionInputError(ValueError):
    """Malformed input to a validity query (shape, NaN)."""


def _cover_points(mesh: trimesh.Trimesh, pitch: float) -> tuple[np.ndarray, float]:
    """Centres of a filled voxelisation and the margin that makes them a conservative cover.

    Every point of the solid lies within ``margin`` of some returned centre.
    """
    if len(mesh.faces) == 0:
        return np.zeros((0, 3)), 0.0
    vox = mesh.voxelized(pitch)
    try:
        vox = vox.fill()
    except Exception:  # noqa: BLE001 - non-watertight meshes: surface voxels still cover the surface
        pass
    return np.asarray(vox.points), pitch * (1.0 + SQRT3_2)


GRID_PAD = 0.2  # grids reach this far beyond their geometry; beyond, every sphere is clear


@dataclass(frozen=True, eq=False)
class GridCover:
    """Lower bounds on the distance to a fixed geometry, on a regular grid.

    ``lower[i, j, k]`` (metres) is at most the distance from *any* point within
    half a cell of node (i, j, k) to the geometry's surface, so a sphere whose
    centre rounds to that node and whose radius is below it cannot touch the
    surface. Outside the grid everything is at least GRID_PAD - cell away.
    """

    lo: np.ndarray
    h: float
    lower: np.ndarray = field(repr=False)
    pad: float = GRID_PAD


def points_distance_grid(points: np.ndarray, h: float, point_margin: float, pad: float = GRID_PAD) -> GridCover:
    """Conservative distance grid of a geometry known to lie within ``point_margin`` of ``points``.

    The grid lattice (spacing h) is aligned with the points when they lie on an
    h-lattice (voxel centres), so each point is a node; otherwise a point is
    within h*sqrt(3)/2 of its node and that is added to the margin.
    lower = EDT(node) - h*sqrt(3)/2 (query to node) - [h*sqrt(3)/2] - point_margin.
    """
    from scipy import ndimage

    pts = np.asarray(points, float).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("no points")
    n_pad = int(np.ceil(pad / h))
    lo = pts.min(0) - n_pad * h
    rel = (pts - lo) / h
    idx = np.rint(rel).astype(np.int64)
    on_lattice = bool(np.all(np.abs(rel - idx) < 1e-3))
    shape = idx.max(0) + n_pad + 1
    occ = np.zeros(shape, bool)
    occ[tuple(idx.T)] = True
    edt = ndimage.distance_transform_edt(~occ) * h
    margin = h * SQRT3_2 + (0.0 if on_lattice else h * SQRT3_2) + point_margin
    return GridCover(lo=lo, h=h, lower=np.maximum(edt - margin, 0.0).astype(np.float32), pad=n_pad * h)


# Where the arm's spheres can ever be (base frame, metres): scene grids are clipped to it.
REACH_BOX = (np.array([-1.4, -1.7, -1.05]), np.array([1.6, 1.3, 1.5]))


def primitive_distance_grid(obstacles, h: float = 0.02, pad: float = GRID_PAD) -> GridCover:
    """Lower distance bounds to analytic primitives (Box, Sphere, Capsule, Cylinder) on a grid.

    lower = min_i sdf_i(node) - h*sqrt(3)/2 (a point within half a cell of the node
    is at most that much closer). The grid spans the primitives' bounds plus
    ``pad``, clipped to REACH_BOX (which no arm sphere leaves).
    """
    bounds = np.array([ob.mesh().bounds for ob in obstacles])
    lo = np.maximum(bounds[:, 0].min(0) - pad, REACH_BOX[0])
    hi = np.minimum(bounds[:, 1].max(0) + pad, REACH_BOX[1])
    hi = np.maximum(hi, lo + h)
    shape = np.ceil((hi - lo) / h).astype(int) + 1
    # Nodes farther than ``pad`` from every primitive's box keep the bound ``pad``;
    # each primitive is evaluated only on the nodes of its own box grown by pad.
    d = np.full(tuple(shape), pad, np.float64)
    for ob, (b_lo, b_hi) in zip(obstacles, bounds):
        i0 = np.clip(np.floor((b_lo - pad - lo) / h).astype(int), 0, shape - 1)
        i1 = np.clip(np.ceil((b_hi + pad - lo) / h).astype(int) + 1, 1, shape)
        if np.any(i1 <= i0):
            continue
        axes = [lo[k] + h * np.arange(i0[k], i1[k]) for k in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        block = d[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]]
        np.minimum(block, ob.signed_distance(nodes).reshape(block.shape), out=block)
    lower = np.maximum(d - h * SQRT3_2, 0.0).astype(np.float32)
    return GridCover(lo=lo, h=h, lower=lower, pad=pad)


@dataclass(frozen=True, eq=False)
class ArmGrid:
    """Lower bounds on the distance to an arm body's mesh surface, in the mesh's frame (built by
    ``collision_assets.arm_distance_grid``): ``lower`` (nx, ny, nz) uint8 in _prepass.ARM_GRID_UNIT at nodes
    lo + h * index; a query rounding to no node is at least ``outside`` metres from the mesh."""

    lo: np.ndarray
    h: float
    outside: float
    lower: np.ndarray = field(repr=False)


def load_arm_grids(path) -> dict[str, ArmGrid]:
    data = np.load(path)
    names = {k.rsplit(".", 1)[0] for k in data.files}
    return {n: ArmGrid(lo=data[f"{n}.lo"], h=float(data[f"{n}.h"]), outside=float(data[f"{n}.outside"]),
                       lower=np.ascontiguousarray(data[f"{n}.lower"], np.uint8)) for n in names}


def pack_arm_grids(grids: list[ArmGrid]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per arm body (kernel order) -> (flat uint8 data, (B, 4) int64 offset/shape, (B, 5) lo/h/outside)."""
    data, meta, geo, offset = [], [], [], 0
    for g in grids:
        data.append(g.lower.reshape(-1))
        meta.append([offset, *g.lower.shape])
        geo.append([*g.lo, g.h, g.outside])
        offset += g.lower.size
    return np.concatenate(data), np.asarray(meta, np.int64), np.asarray(geo, float)


def load_grids(path) -> dict[str, GridCover]:
    data = np.load(path)
    names = {k.split(".")[0] for k in data.files}
    return {
        n: GridCover(lo=data[f"{n}.lo"], h=float(data[f"{n}.h"]), lower=data[f"{n}.lower_mm"].astype(np.float32) / 1000.0)
        for n in names
    }


@dataclass(frozen=True, eq=False)
class ClearanceTable:
    """Exact lower bounds on the distance between a proximal arm body and a fixed body.

    Body ``link`` moves with joints 0..link only, so its clearance to a fixed
    body is a function of q[:link+1]; FCL distances on a grid of step ``step``
    (rad) minus ``lipschitz * step / 2`` (``lipschitz``: metres a body vertex can
    move per radian of max-norm motion of those joints) bound the clearance of
    every state whose nearest node is that grid node.
    """

    link: int
    fixed: str
    lo: np.ndarray  # (link+1,) joint lower limits
    step: np.ndarray  # (link+1,)
    lower: np.ndarray = field(repr=False)  # clearance lower bound per node, metres


@dataclass(frozen=True, eq=False)
class PairTable:
    """Exact lower bounds on the distance between arm links ``a`` and ``a + 2`` (one link between them).

    Their relative pose depends on q[a+1] and q[a+2] only, so FCL distances on a
    2-D grid of step ``step`` minus ``lipschitz * step / 2`` bound the clearance of
    every state whose nearest node is that node (as ClearanceTable does).
    """

    a: int
    lo: np.ndarray  # (2,) limits of joints a+1, a+2
    step: np.ndarray  # (2,)
    lower: np.ndarray = field(repr=False)  # (n1, n2) metres


def load_pair_tables(path) -> dict[int, PairTable]:
    data = np.load(path)
    keys = sorted({int(k.split(".")[0]) for k in data.files})
    return {a: PairTable(a, data[f"{a}.lo"], data[f"{a}.step"], data[f"{a}.lower"]) for a in keys}


def load_tables(path) -> list[ClearanceTable]:
    data = np.load(path)
    keys = sorted({k.rsplit(".", 1)[0] for k in data.files})
    out = []
    for key in keys:
        link, fixed = key.split(":")
        out.append(ClearanceTable(int(link), fixed, data[key + ".lo"], data[key + ".step"], data[key + ".lower"]))
    return out


_SPHERE_PARTS = ("c", "r", "cc", "cr", "coff")


def load_spheres(path) -> dict[str, tuple[np.ndarray, ...]]:
    data = np.load(path)
    keys = sorted({k.rsplit(".", 1)[0] for k in data.files})
    return {k: tuple(data[f"{k}.{part}"] for part in _SPHERE_PARTS) for k in keys}


@dataclass(frozen=True, eq=False)
class RobotGeometry:
    """Per-robot collision data, built once and shared by every scene's checker (all in body frames)."""

    robot: Robot
    bvh: dict = field(repr=False)  # mesh key -> fcl.BVHModel
    spheres: dict = field(repr=False)  # arm mesh key -> (centres, radii, child centres, child radii, child offsets)
    grids: dict = field(repr=False)  # world mesh key -> GridCover in the body's frame
    bounds: dict = field(repr=False)  # world mesh key -> (centre (3,) in body frame, radius)
    tables: dict = field(default_factory=dict, repr=False)  # (link, world body) -> ClearanceTable
    pair_tables: dict = field(default_factory=dict, repr=False)  # a -> PairTable of links (a, a + 2)
    triangles: dict = field(default_factory=dict, repr=False)  # arm mesh key -> sphere_triangles(...)
    packed_grids: tuple = ()  # pack_grids over ``grid_keys``
    grid_keys: tuple = ()
    # arm mesh key -> (runs of each child's triangles (U, 6), run offsets (C+1,)): _pairs.chunk_runs
    triangle_runs: dict = field(default_factory=dict, repr=False)


def sphere_triangles(mesh: trimesh.Trimesh, centres: np.ndarray, radii: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh's triangles (T, 3, 3) and, per sphere, the triangles that meet it (CSR: offsets (S+1,), indices).

    Every surface point lies in some sphere of the cover, so a contact between the
    mesh and anything is found among the triangles of a sphere that meets it.
    """
    tris = np.asarray(mesh.triangles, float)
    lo, hi = tris.min(1), tris.max(1)
    offsets, index = [0], []
    for c, r in zip(centres, radii):
        cand = np.nonzero(np.all((lo <= c + r) & (hi >= c - r), axis=1))[0]
        if len(cand):
            with np.errstate(divide="ignore", invalid="ignore"):
                closest = trimesh.triangles.closest_point(tris[cand], np.broadcast_to(c, (len(cand), 3)))
            # degenerate triangles give NaN: keep them (a superset stays exact)
            cand = cand[~(np.linalg.norm(closest - c, axis=1) > r + 1e-9)]
        index.append(cand)
        offsets.append(offsets[-1] + len(cand))
    return tris, np.asarray(offsets, np.int64), np.concatenate(index).astype(np.int64)


class _LazyBVHs(Mapping):
    """FCL BVHs of the robot's meshes, each built when first asked for. The compiled tests decide every check
    of a perceived scene (no FCL call in 36 plans of three planners on held-out problems), so a worker
    that never needs FCL no longer holds the ~225 MB of all 25 (nor spends 1.7 s building them at start-up);
    a problem file's primitives or ``fast=False`` build the few they touch (0.05-0.3 s each)."""

    def __init__(self, meshes: dict[str, trimesh.Trimesh]):
        self._meshes = meshes
        self._built: dict[str, fcl.BVHModel] = {}
        self._lock = threading.Lock()

    def __getitem__(self, key: str) -> fcl.BVHModel:
        with self._lock:  # checkers of one robot share these
            got = self._built.get(key)
            if got is None:
                got = self._built[key] = bvh_model(self._meshes[key])
            return got

    def __iter__(self):
        return iter(self._meshes)

    def __len__(self) -> int:
        return len(self._meshes)


@functools.lru_cache(maxsize=4)
def robot_geometry(robot: Robot) -> RobotGeometry:
    from .collision_assets import sphere_covers, surface_distance_grid  # only for a robot dir without vendored assets

    d = robot.robot_dir
    spheres = load_spheres(d / "spheres.npz") if (d / "spheres.npz").exists() else sphere_covers(robot)
    obstacles = robot.obstacle_meshes()
    grid_file = d / "body_distance.npz"
    grids = load_grids(grid_file) if grid_file.exists() else {k: surface_distance_grid(m) for k, m in obstacles.items()}
    bounds = {}
    for k, m in obstacles.items():
        c = 0.5 * (m.vertices.min(0) + m.vertices.max(0))
        bounds[k] = (c, float(np.linalg.norm(m.vertices - c, axis=1).max()))
    table_file = d / "proximal_clearance.npz"
    tables = {(t.link, t.fixed): t for t in load_tables(table_file)} if table_file.exists() else {}
    pair_file = d / "pair_clearance.npz"
    pair_tables = load_pair_tables(pair_file) if pair_file.exists() else {}
    keys = tuple(sorted(grids))
    tri_file = d / "sphere_triangles.npz"
    if tri_file.exists():  # written by scripts/vendor_baxter.py with the spheres
        data = np.load(tri_file)
        triangles = {k: (np.asarray(robot.body_meshes[k].triangles, float), data[k + ".off"], data[k + ".idx"])
                     for k in spheres}
    else:
        triangles = {k: sphere_triangles(robot.body_meshes[k], sp[2], sp[3]) for k, sp in spheres.items()}
    runs = {}
    for k, (tri, off, idx) in triangles.items():
        # each child's list in spatial runs (the scene test's order does not matter to its verdict)
        idx, chunks, chunk_off = chunk_runs(tri, off, idx)
        triangles[k] = (tri, off, idx)
        runs[k] = (chunks, chunk_off)
    return RobotGeometry(
        triangle_runs=runs,
        pair_tables=pair_tables, triangles=triangles,
        robot=robot,
        bvh=_LazyBVHs(robot.body_meshes),
        spheres=spheres, grids=grids, bounds=bounds, tables=tables,
        packed_grids=pack_grids([grids[k] for k in keys]), grid_keys=keys,
    )


@functools.lru_cache(maxsize=4)
def arm_grids(robot: Robot) -> dict[str, ArmGrid] | None:
    """The arm bodies' distance grids (``arm_distance.npz`` in the robot directory, written by
    scripts/vendor_arm_grids.py), or None without that file: the kernel then tests triangles against every
    voxel a child sphere meets (exact too, slower near obstacles)."""
    path = robot.robot_dir / "arm_distance.npz"
    return load_arm_grids(path) if path.exists() else None


@functools.lru_cache(maxsize=16)
def packed_arm_grids(robot: Robot, keys: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``pack_arm_grids`` of the arm bodies ``keys`` (kernel order), read-only and kept (the same for every
    checker at the same gripper opening); None when some body has no grid (or there are none)."""
    grids_of = arm_grids(robot)
    if grids_of is None or not all(k in grids_of for k in keys):
        return None
    packed = pack_arm_grids([grids_of[k] for k in keys])
    for a in packed:
        a.setflags(write=False)
    return packed


@functools.lru_cache(maxsize=64)
def child_probes(robot: Robot, key: str) -> np.ndarray:
    """(C * PROBES, 3): per child sphere of arm mesh ``key``, PROBES of the mesh vertices of its triangles,
    spread out (farthest-point order from the one nearest the child's centre), in the mesh's frame. A probe
    inside an occupied cube proves a contact before any triangle test (``_prepass._probes_hit``)."""
    from ._prepass import PROBES

    tri, off, idx = robot_geometry(robot).triangles[key]
    centres = robot_geometry(robot).spheres[key][2]
    out = np.empty((len(off) - 1, PROBES, 3))
    for j in range(len(off) - 1):
        v = tri[idx[off[j]:off[j + 1]]].reshape(-1, 3) if off[j + 1] > off[j] else tri[:1].reshape(-1, 3)
        pick = [int(np.argmin(np.linalg.norm(v - centres[j], axis=1)))]
        d = np.linalg.norm(v - v[pick[0]], axis=1)
        while len(pick) < PROBES:
            pick.append(int(np.argmax(d)))
            d = np.minimum(d, np.linalg.norm(v - v[pick[-1]], axis=1))
        out[j] = v[pick]
    return out.reshape(-1, 3)


@functools.lru_cache(maxsize=8)
def triangle_grids(robot: Robot, keys: tuple[str, ...]) -> dict:
    """_pairs.pack_triangle_grids of the meshes ``keys`` (mesh keys, own frames), built on first use: only
    the bodies some checker routes to the compiled pair test pay for it (all of Baxter's: ~3 s, ~100 MB)."""
    return pack_triangle_grids([np.asarray(robot.body_meshes[k].triangles, float) for k in keys])


@dataclass
class CheckStats:
    states: int = 0
    exact_states: int = 0
    fcl_calls: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return dict(states=self.states, exact_states=self.exact_states, fcl_calls=self.fcl_calls, seconds=self.seconds)


def _fixed_joints(state: RobotState) -> tuple:
    """What of a state the robot part of a checker depends on: everything but the right arm."""
    return (np.asarray(state.left, np.float64).tobytes(), float(state.head_pan), state.right_gripper,
            state.left_gripper)


@dataclass(frozen=True, eq=False)
class _RobotPart:
    """The robot's side of a checker at one fixed-joint state (``_fixed_joints``), packed for the kernels; read-only."""

    arm_keys: list
    finger_offsets: dict
    world_keys: dict
    world_poses: dict
    fixed_pairs: list
    self_pairs: list
    checks: list
    packed: dict
    fixed_exact: np.ndarray
    self_exact: np.ndarray
    fixed_grid: np.ndarray
    link_grid: np.ndarray
    pair_grids: dict | None
    arm_grid_args: tuple
    sweep: np.ndarray  # (NB, 7) sweep_radii of the arm bodies at this state's gripper opening


def _fixed_state(robot: Robot, fixed: tuple) -> RobotState:
    """The state of ``_fixed_joints`` with the right arm at zeros."""
    left, head_pan, right_gripper, left_gripper = fixed
    return RobotState(np.zeros(robot.dof), left=np.frombuffer(left).copy(), head_pan=head_pan,
                      right_gripper=right_gripper, left_gripper=left_gripper)


def _body_pairs(robot: Robot, st: RobotState) -> tuple[dict, list, list]:
    """The world bodies' mesh keys at state ``st``, and the body pairs to test: fixed pairs (arm body index,
    world body name) and self pairs (arm body a, arm body b > a); the robot's allowed pairs left out."""
    world_keys = {name: robot.mesh_key(name, st) for name in WORLD_BODIES}
    nb = len(ARM_BODIES)
    self_pairs = [(a, b) for a in range(nb) for b in range(a + 1, nb)
                  if not robot.allowed(ARM_BODIES[a], ARM_BODIES[b])]
    fixed_pairs = [(a, name) for a in range(nb) for name in WORLD_BODIES if not robot.allowed(ARM_BODIES[a], name)]
    return world_keys, fixed_pairs, self_pairs


def _pair_routing(robot: Robot, world_keys: dict, fixed_pairs: list, self_pairs: list, compiled_pairs: frozenset | str
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict | None]:
    """Which flagged body pairs the compiled triangle test (``_pairs.resolve_pairs``) decides: fixed_exact (F,)
    and self_exact (P,) bool, the triangle grid of each world grid (fixed_grid) and arm link (link_grid), -1
    for none, and those grids (``triangle_grids``; None when no pair is routed). Read-only arrays. "all" builds
    the grids of every world mesh variant and arm link, whatever the state: one build serves every state."""
    g = robot_geometry(robot)

    def routed(a: str, b: str) -> bool:
        return compiled_pairs == "all" if isinstance(compiled_pairs, str) else frozenset((a, b)) in compiled_pairs

    fixed_exact = np.array([routed(ARM_BODIES[i], nm) for i, nm in fixed_pairs], np.bool_)
    # a finger's mesh has no grid of its own: such a pair is queried from the finger (b > a always)
    self_exact = np.array([a < 7 and routed(ARM_BODIES[a], ARM_BODIES[b]) for a, b in self_pairs], np.bool_)
    if compiled_pairs == "all":
        keys = list(g.grid_keys) + list(ARM_BODIES[:7])
    else:
        keys = sorted({world_keys[nm] for (i, nm), ok in zip(fixed_pairs, fixed_exact) if ok})
        keys += [ARM_BODIES[a] for a in sorted({a for (a, _), ok in zip(self_pairs, self_exact) if ok})]
    fixed_grid = np.array([keys.index(k) if k in keys else -1 for k in g.grid_keys], np.int64)
    link_grid = np.array([keys.index(b) if b in keys else -1 for b in ARM_BODIES[:7]], np.int64)
    pair_grids = triangle_grids(robot, tuple(keys)) if keys else None
    for a in (fixed_exact, self_exact, fixed_grid, link_grid):
        a.setflags(write=False)
    return fixed_exact, self_exact, fixed_grid, link_grid, pair_grids


@functools.lru_cache(maxsize=16)
def _margin_routing(robot: Robot, fixed: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
    """``_pair_routing`` for margin tests (``CollisionChecker.clear``): every pair to the compiled test. FCL's
    distance costs ~1 ms a call on these meshes (its collision query ~0.1 ms), the compiled test with a
    margin tens of microseconds. The grids hold every world mesh variant and arm link, so one build (~1.5 s,
    by the first checker of a process) serves every fixed-joint state."""
    return _pair_routing(robot, *_body_pairs(robot, _fixed_state(robot, fixed)), "all")


@dataclass(frozen=True, eq=False)
class _ArmPart:
    """The right arm's side of a checker at one right-gripper opening, packed for the kernels; read-only."""

    arm_keys: list
    finger_offsets: dict
    packed: dict  # spheres, children, triangles, runs, probes, bounding spheres, FK constants
    arm_grid_args: tuple
    sweep: np.ndarray  # (NB, 7) sweep_radii of the arm bodies at this opening


def _sweep_points(robot: Robot, key: str) -> np.ndarray:
    """(V, 3) every point of body ``key`` (own frame) whose motion ``sweep_radii`` bounds: the triangles'
    corners and the mesh's vertices."""
    return np.concatenate([robot_geometry(robot).triangles[key][0].reshape(-1, 3),
                           np.asarray(robot.body_meshes[key].vertices)])


@functools.lru_cache(maxsize=64)
def _extreme_points(robot: Robot, key: str) -> np.ndarray:
    """(2, 3): of ``_sweep_points``, the farthest from the frame's origin and from its z axis: all a link's
    ``sweep_radii`` row depends on (maxima over its points, no offset applied)."""
    v = _sweep_points(robot, key)
    return v[[int(np.argmax(np.einsum("ij,ij->i", v, v))), int(np.argmax(np.einsum("ij,ij->i", v[:, :2], v[:, :2])))]]


@functools.lru_cache(maxsize=64)
def _hull_points(robot: Robot, key: str) -> np.ndarray:
    """(H, 3): the vertices of the convex hull of ``_sweep_points``. A finger's sweep radii are maxima of
    convex functions of its points (distances from an axis or a point, after its offset on the wrist), which a
    hull vertex attains: the same radii from a few hundred points as from all of them."""
    from scipy.spatial import ConvexHull, QhullError

    v = _sweep_points(robot, key)
    try:
        return np.ascontiguousarray(v[ConvexHull(v).vertices])
    except (QhullError, ValueError):  # a flat or degenerate body: all of its points
        return v


@dataclass
class _BodyPieces:
    """Per-body arrays of arm bodies, in kernel order, with their offsets into the concatenated arrays."""

    centres: list = field(default_factory=list)
    radii: list = field(default_factory=list)
    frame: list = field(default_factory=list)
    body: list = field(default_factory=list)
    boff: list = field(default_factory=lambda: [0])
    kid_c: list = field(default_factory=list)
    kid_r: list = field(default_factory=list)
    kid_off: list = field(default_factory=lambda: [np.zeros(1, np.int64)])
    tris: list = field(default_factory=list)
    toffs: list = field(default_factory=lambda: [np.zeros(1, np.int64)])
    tidxs: list = field(default_factory=list)
    runs: list = field(default_factory=list)
    run_offs: list = field(default_factory=lambda: [np.zeros(1, np.int64)])
    probes: list = field(default_factory=list)
    n_tri: int = 0
    n_ref: int = 0
    n_run: int = 0

    @classmethod
    def of(cls, robot: Robot, bodies: list, after: "_BodyPieces | None" = None) -> "_BodyPieces":
        """The pieces of ``bodies`` [(index, name, mesh key, offset (4, 4) on the wrist or None)], placed
        after those of ``after`` (their own lists then hold only the new bodies; offsets continue)."""
        g = robot_geometry(robot)
        out = cls()
        if after is not None:
            out.boff = [after.boff[-1]]
            out.kid_off = [after.kid_off[-1][-1:]]
            out.toffs, out.run_offs = [after.toffs[-1][-1:]], [after.run_offs[-1][-1:]]
            out.n_tri, out.n_ref, out.n_run = after.n_tri, after.n_ref, after.n_run
        for b, name, key, off in bodies:
            c, r, cc, cr, coff = g.spheres[key]
            t, toff, tidx = g.triangles[key]  # per child sphere
            chunks, chunk_off = g.triangle_runs[key]
            pr = child_probes(robot, key)
            if off is not None:  # finger spheres and triangles expressed in the wrist frame
                pr = pr @ off[:3, :3].T + off[:3, 3]
                c = c @ off[:3, :3].T + off[:3, 3]
                cc = cc @ off[:3, :3].T + off[:3, 3]
                t = t @ off[:3, :3].T + off[:3, 3]
                normal = chunks[:, 6:9] @ off[:3, :3].T  # the runs' slabs move with them: n' = R n, n' . t added
                shift = (normal @ off[:3, 3])[:, None]
                chunks = np.concatenate([chunks[:, :3] @ off[:3, :3].T + off[:3, 3], chunks[:, 3:6], normal,
                                         chunks[:, 9:11] + shift], axis=1)
            out.probes.append(pr)
            out.kid_off.append(coff[1:] + out.kid_off[-1][-1])
            out.kid_c.append(cc)
            out.kid_r.append(cr)
            out.tris.append(t)
            chunks = chunks.copy()
            chunks[:, 4:6] += out.n_ref  # positions in the concatenated tidx
            out.runs.append(chunks)
            out.run_offs.append(chunk_off[1:] + out.n_run)
            out.n_run += len(chunks)
            out.tidxs.append(tidx + out.n_tri)
            out.toffs.append(toff[1:] + out.n_ref)
            out.n_tri += len(t)
            out.n_ref += len(tidx)
            out.centres.append(c)
            out.radii.append(r)
            out.frame.append(np.full(len(r), min(b, 6)))
            out.body.append(np.full(len(r), b))
            out.boff.append(out.boff[-1] + len(r))
        if after is not None:  # the seeds above were the previous pieces' ends, not new entries
            out.kid_off, out.toffs, out.run_offs = out.kid_off[1:], out.toffs[1:], out.run_offs[1:]
        return out


SPHERE_GROUPS = 3  # per arm body: the pre-pass tests each against the robot's other bodies before its spheres


def sphere_groups(sc: np.ndarray, sr: np.ndarray, boff: np.ndarray, per_body: int = SPHERE_GROUPS) -> dict:
    """Each body's spheres (sc (S, 3) link frame, sr (S,), body b's at boff[b]:boff[b+1]) in ``per_body`` groups of
    neighbours along the body's longest extent, and each group's bounding sphere (it holds every member): the
    pre-pass's arguments gsc (G, 3), gsr (G,), gboff (NB + 1,), gmoff (G + 1,), gmem (S,)."""
    gsc, gsr, gmem, gmoff, gboff = [], [], [], [0], [0]
    for b in range(len(boff) - 1):
        idx = np.arange(boff[b], boff[b + 1])
        c, r = sc[idx], sr[idx]
        axis = int(np.argmax(np.ptp(c, axis=0))) if len(idx) else 0
        for part in np.array_split(idx[np.argsort(c[:, axis], kind="stable")], min(per_body, len(idx))):
            pc, pr = sc[part], sr[part]
            centre = 0.5 * ((pc - pr[:, None]).min(0) + (pc + pr[:, None]).max(0))
            gsc.append(centre)
            gsr.append(float((np.linalg.norm(pc - centre, axis=1) + pr).max()))
            gmem.extend(part.tolist())
            gmoff.append(len(gmem))
        gboff.append(len(gsr))
    return dict(gsc=np.ascontiguousarray(np.reshape(gsc, (-1, 3)), np.float64), gsr=np.asarray(gsr, np.float64),
                gboff=np.asarray(gboff, np.int64), gmoff=np.asarray(gmoff, np.int64), gmem=np.asarray(gmem, np.int64))


@functools.lru_cache(maxsize=4)
def _link_pieces(robot: Robot) -> _BodyPieces:
    """The 7 links' pieces: the same at every state (only the fingers ride on an opening)."""
    return _BodyPieces.of(robot, [(b, name, name, None) for b, name in enumerate(ARM_BODIES[:7])])


# ~16 MB an opening (the arm's triangles with the fingers' at that opening). A measured opening differs in
# every request's joint state, so a deep cache mostly held parts never used again (16 of them: 256 MB a
# worker); a few keep the openings a cell does reuse (open, closed, the envelope).
_ARM_PARTS = 4


@functools.lru_cache(maxsize=_ARM_PARTS)
def _arm_part(robot: Robot, right_gripper: float | None, voxel_side: bool) -> _ArmPart:
    """Build (once per robot, right-gripper opening and scene-test design) the arm bodies' spheres, triangles,
    runs and probes (fingers in the wrist frame), their own distance grids and sweep radii. Nothing here
    depends on the left arm or the head: a request with its own left-arm state (each of them, typically)
    reuses it, and only the cheap world part is built anew (the sweep radii alone took ~35 ms a request)."""
    st = RobotState(np.zeros(robot.dof), right_gripper=right_gripper)
    g = robot_geometry(robot)
    # Arm bodies: the 7 links, then the fingers riding on the wrist at the state's opening.
    arm_keys = [robot.mesh_key(b, st) for b in ARM_BODIES]
    finger_offsets = robot.finger_offsets(st)
    links = _link_pieces(robot)
    fingers = _BodyPieces.of(robot, [(b, name, key, finger_offsets[name]) for b, (name, key)
                                     in enumerate(zip(ARM_BODIES, arm_keys)) if b >= 7], links)
    centres, radii, frame, body = (links.centres + fingers.centres, links.radii + fingers.radii,
                                   links.frame + fingers.frame, links.body + fingers.body)
    kid_c, kid_r, kid_off = links.kid_c + fingers.kid_c, links.kid_r + fingers.kid_r, links.kid_off + fingers.kid_off
    tris, toffs, tidxs = links.tris + fingers.tris, links.toffs + fingers.toffs, links.tidxs + fingers.tidxs
    runs, run_offs, probes = links.runs + fingers.runs, links.run_offs + fingers.run_offs, links.probes + fingers.probes
    boff = links.boff + fingers.boff[1:]
    nb = len(ARM_BODIES)
    sc_all, sr_all = np.concatenate(centres), np.concatenate(radii)
    bsc = np.zeros((nb, 3))
    bsr = np.zeros(nb)
    for b in range(nb):
        c, r_ = sc_all[boff[b]:boff[b + 1]], sr_all[boff[b]:boff[b + 1]]
        bsc[b] = 0.5 * ((c - r_[:, None]).min(0) + (c + r_[:, None]).max(0))
        bsr[b] = float((np.linalg.norm(c - bsc[b], axis=1) + r_).max())
    packed = dict(
        bsc=bsc, bsr=bsr, cc=np.ascontiguousarray(np.concatenate(kid_c)), cr=np.concatenate(kid_r).astype(np.float64),
        coff=np.concatenate(kid_off).astype(np.int64), tris=np.ascontiguousarray(np.concatenate(tris)),
        toff=np.concatenate(toffs).astype(np.int64), tidx=np.concatenate(tidxs).astype(np.int64),
        base=np.ascontiguousarray(robot.base_to_mount), origins=np.ascontiguousarray(robot.joint_origins),
        sc=np.ascontiguousarray(sc_all), sr=sr_all.astype(np.float64),
        sl=np.concatenate(frame).astype(np.int64), sb=np.concatenate(body).astype(np.int64),
        boff=np.asarray(boff, np.int64),
        runs=np.ascontiguousarray(np.concatenate(runs)),
        probes=np.ascontiguousarray(np.concatenate(probes)),
        run_off=np.concatenate(run_offs).astype(np.int64),
        **sphere_groups(sc_all, sr_all, np.asarray(boff, np.int64)),
    )
    # The arm bodies' own distance grids for the voxel-side scene test (none: the triangle-side test).
    arm_packed = packed_arm_grids(robot, tuple(arm_keys)) if voxel_side else None
    if arm_packed is not None:
        ad, am, ag = arm_packed
        gframe = np.stack([np.eye(4) if b < 7 else np.linalg.inv(finger_offsets[name])
                           for b, name in enumerate(ARM_BODIES)])
    else:
        ad, am, ag, gframe = np.zeros(1, np.uint8), np.zeros((0, 4), np.int64), np.zeros((0, 5)), np.zeros((0, 4, 4))
    arm_grid_args = (ad, am, ag, np.ascontiguousarray(gframe))
    for a in (*packed.values(), *arm_grid_args):
        a.setflags(write=False)
    # a link's sweep radii need only its two extreme points (the fingers' depend on their offset: all of them)
    sweep = sweep_radii(robot, [_extreme_points(robot, k) if b < robot.dof else _hull_points(robot, k)
                                for b, k in enumerate(arm_keys)], finger_offsets)
    sweep.setflags(write=False)
    return _ArmPart(arm_keys, finger_offsets, packed, arm_grid_args, sweep)


@functools.lru_cache(maxsize=_ARM_PARTS)  # each holds its arm part: no more of them than of those (~1 ms to build)
def _robot_part(robot: Robot, fixed: tuple, compiled_pairs: frozenset | str, voxel_side: bool) -> _RobotPart:
    """Build (once per robot, fixed-joint state, pair routing and scene-test design) what a checker needs of the
    robot: the arm's part (``_arm_part``, shared by every state with the same right-gripper opening), the fixed
    bodies' poses, grids and clearance tables, the body pairs to test and how. The right arm is set to zeros:
    none of this depends on it (the fingers ride on the wrist)."""
    st = _fixed_state(robot, fixed)
    g = robot_geometry(robot)
    arm = _arm_part(robot, st.right_gripper, voxel_side)
    # World bodies posed once.
    poses = robot.body_poses(st)
    world_keys, fixed_pairs, self_pairs = _body_pairs(robot, st)
    grid_index = {k: i for i, k in enumerate(g.grid_keys)}
    winv = np.zeros((len(g.grid_keys), 4, 4))
    wbound = np.zeros((len(g.grid_keys), 4))
    wbound[:, 3] = -1e9  # grids of variants not in use: never near
    for name, key in world_keys.items():
        gi = grid_index[key]
        winv[gi] = np.linalg.inv(poses[name])
        c, rad = g.bounds[key]
        wbound[gi, :3] = poses[name][:3, :3] @ c + poses[name][:3, 3]
        wbound[gi, 3] = rad
    nb = len(ARM_BODIES)
    # Every exact test there is: (0, body, None) scene, (1, body, world body), (2, body, body).
    checks = ([(0, i, None) for i in range(nb)] + [(1, i, name) for i, name in fixed_pairs]
                    + [(2, i, j) for i, j in self_pairs])
    fd, fm, fg, fp = g.packed_grids
    body_of_key = {key: name for name, key in world_keys.items()}
    tables = [t for (link, name), t in g.tables.items() if name in body_of_key.values()]
    td, tm, tg = pack_tables(tables, {name: grid_index[world_keys[name]] for name in WORLD_BODIES})
    pd, pm, pg = pack_pair_tables(g.pair_tables, self_pairs)
    world = dict(
        fixed_data=fd, fixed_meta=fm, fixed_geo=fg, fixed_pad=fp, winv=winv, wbound=wbound,
        tab_data=td, tab_meta=tm, tab_geo=tg, ptab_data=pd, ptab_meta=pm, ptab_geo=pg,
        fixed_pairs=np.array([(i, grid_index[world_keys[nm]]) for i, nm in fixed_pairs], np.int64).reshape(-1, 2),
        self_pairs=np.array(self_pairs, np.int64).reshape(-1, 2),
    )
    for a in world.values():
        a.setflags(write=False)
    # Exact compiled pair test (_pairs) for the routed pairs; the rest of the flagged pairs go to FCL.
    if isinstance(compiled_pairs, str) and compiled_pairs not in ("all", "none"):
        raise ValueError(f"compiled_pairs: a set of body pairs, 'all' or 'none', not {compiled_pairs!r}")
    fixed_exact, self_exact, fixed_grid, link_grid, pair_grids = _pair_routing(
        robot, world_keys, fixed_pairs, self_pairs, compiled_pairs)
    return _RobotPart(arm.arm_keys, arm.finger_offsets, world_keys, {name: poses[name] for name in WORLD_BODIES},
                      fixed_pairs, self_pairs, checks, {**arm.packed, **world}, fixed_exact, self_exact, fixed_grid,
                      link_grid, pair_grids, arm.arm_grid_args, arm.sweep)


# The most threads one checker shares a batch among: a batch of a motion check is a few dozen states, and more
# threads than that only add start-up per call.
MAX_CHECK_THREADS = 8
GOMP_SPINCOUNT = 10_000  # see threads_available


@functools.cache
def threads_available() -> bool:
    """Whether numba has a thread-safe threading layer here (OpenMP or TBB). Its fallback (workqueue) aborts
    the process when two threads start parallel kernels at once, so without one every checker runs on one
    thread; with one, numba is told never to fall back (``THREADING_LAYER = "threadsafe"``)."""
    import importlib

    import numba

    # GNU OpenMP's idle threads spin for ~300,000 turns (milliseconds) after each parallel kernel before they
    # sleep: after a plan they held a core through the next request's perception (25 -> 30 ms p50, two cores).
    # 10,000 turns still bridge the gaps between one plan's kernels (no change in checked states/s). Read when
    # libgomp loads (the import below); a value the environment sets stays.
    os.environ.setdefault("GOMP_SPINCOUNT", str(GOMP_SPINCOUNT))
    for layer in ("numba.np.ufunc.omppool", "numba.np.ufunc.tbbpool"):
        try:
            importlib.import_module(layer)
        except ImportError:
            continue
        if numba.config.THREADING_LAYER == "default":
            numba.config.THREADING_LAYER = "threadsafe"
        return True
    return False


def default_check_threads() -> int:
    """The cores this process may run on, at most MAX_CHECK_THREADS (1 without ``threads_available``): the
    compiled tests' threads by default."""
    if not threads_available():
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_CHECK_THREADS))


def _pair_scratch(triangles: int, threads: int) -> tuple[np.ndarray, np.ndarray]:
    """The compiled pair test's scratch, one row per thread: stamps (T, triangles) and ticks (T, 1) int64."""
    return np.zeros((threads, max(triangles, 1)), np.int64), np.zeros((threads, 1), np.int64)


@dataclass(frozen=True)
class CompiledTests:
    """What ``_prepass.prepass`` and ``_pairs.resolve_pairs`` take besides the states and scratch (see
    ``CollisionChecker._flags`` for the call): ``resolve`` None when no pair goes to the compiled pair test;
    ``has_scene`` False when the scene is empty (body-vs-scene flags mean nothing); ``margin`` (1, NB) zeros;
    ``checks``: the number of exact tests (need's columns); ``threads``: how many threads a batch's states are
    shared among (``CollisionChecker.threads``)."""
    head: tuple
    tail: tuple
    resolve: tuple | None
    has_scene: bool
    margin: np.ndarray
    checks: int
    threads: int = 1


class CollisionChecker:
    """Validity of right-arm states against one scene, the rest of the robot posed at ``state``.

    ``state`` fixes everything but the right arm (left arm, head pan, grippers;
    default: RobotState.default()). Build once per scene and state; not
    thread-safe. fast=False turns the sphere pre-pass off (every state goes to
    FCL): the reference the fast path is tested against. The pre-pass's flagged self
    and other-body pairs go to the compiled triangle test (``_pairs``) for the pairs in
    ``compiled_pairs`` ("all", the default; or a set such as COMPILED_PAIRS, or "none", for comparisons), to
    FCL otherwise. ``voxel_side`` (default): a child sphere that meets voxels is
    decided from the voxels' side (each occupied (sub-)cube against the body's own distance grid, only the
    cubes within their half-diagonal of the mesh against its triangles); False: every triangle of the child
    against the voxels (the earlier design, for comparisons). Both are exact.
    ``threads`` (default 1): the compiled tests share each batch's states among this many threads (the same
    verdicts; a motion check still stops at its first contact in order); 1 starts no thread team.
    """

    def __init__(self, robot: Robot, scene: Scene | None = None, *, state: RobotState | None = None,
                 fast: bool = True, scene_pitch: float = 0.02, compiled_pairs: frozenset | str = "all",
                 voxel_side: bool = True, threads: int = 1):
        if isinstance(threads, bool) or not (isinstance(threads, int) and 1 <= threads <= MAX_CHECK_THREADS):
            raise ValueError(f"threads must be an int in [1, {MAX_CHECK_THREADS}], got {threads!r}")
        self._threads = threads if threads == 1 or threads_available() else 1
        self.robot = robot
        self.geometry = g = robot_geometry(robot)
        self.state = state if state is not None else RobotState.default()
        self.scene = scene if scene is not None else Scene()
        self.fast = fast
        self.stats = CheckStats()
        # FCL's broadphase over the scene is built on first use: a scene of one voxel occupancy and the floor
        # (every perceived scene) is decided by the compiled pass alone, and building a box per voxel column
        # took longer than most plans (~130 ms for a perceived frame).
        self._manager = self._scene_objs = None
        self._has_scene = self.scene.floor_z is not None or any(
            not (isinstance(ob, VoxelOccupancy) and len(ob) == 0) for ob in self.scene.obstacles)
        self._request = fcl.CollisionRequest()
        # What depends on the robot only (its bodies' spheres, triangles, grids and pairs at this state's left
        # arm, head and grippers: not on the right arm) is built once per such state and shared read-only.
        pairs = compiled_pairs if isinstance(compiled_pairs, str) else frozenset(compiled_pairs)
        self._fixed = _fixed_joints(self.state)
        part = _robot_part(robot, self._fixed, pairs, bool(voxel_side))
        self._arm_keys, self._finger_offsets, self._world_keys = part.arm_keys, part.finger_offsets, part.world_keys
        self._fixed_pairs, self._self_pairs, self._checks = part.fixed_pairs, part.self_pairs, part.checks
        self._packed, self._fixed_exact, self._self_exact = part.packed, part.fixed_exact, part.self_exact
        self._fixed_grid, self._link_grid, self._pair_grids = part.fixed_grid, part.link_grid, part.pair_grids
        self._arm_grid_args = part.arm_grid_args
        self._world_poses = part.world_poses
        self._pair_scratch = _pair_scratch(len(part.pair_grids["tris"]) if part.pair_grids else 1, self._threads)
        self._no_margin = np.zeros((1, len(ARM_BODIES)))
        self._distances: dict[int, tuple[np.ndarray, float]] = {}  # check -> (state, FCL distance) last measured
        self._sweep = part.sweep
        self._pair_counts = np.zeros((self._threads, 4), np.int64)  # per thread: see ``pair_counts``
        # Conservative distance grids of the scene for the pre-pass.
        grids = []
        prim_meshes, analytic = [], []
        self._occ = (np.zeros((1, 1, 1), np.int32), np.zeros((1, 1, 1), np.uint32), np.zeros(3), 0.0,
                     np.zeros((1, 1, 1, 1), np.uint64))
        voxels = [ob for ob in self.scene.obstacles if isinstance(ob, VoxelOccupancy) and len(ob)]
        if len(voxels) == 1:
            # exact sphere-box vs voxel test, no distance transform to build
            table, grid, lo, near = occupancy_table(voxels[0].centers, voxels[0].voxel_size, voxels[0].cells)
            self._occ = (table, grid, lo, float(voxels[0].voxel_size), near)
        for ob in self.scene.obstacles:
            if isinstance(ob, VoxelOccupancy):
                if len(ob) and len(voxels) > 1:
                    grids.append(points_distance_grid(ob.centers, ob.voxel_size, ob.voxel_size * SQRT3_2))
            elif hasattr(ob, "signed_distance"):
                analytic.append(ob)
            else:
                prim_meshes.append(ob.mesh())
        if analytic:
            grids.append(primitive_distance_grid(analytic, scene_pitch))
        if prim_meshes:
            pts, margin = _cover_points(trimesh.util.concatenate(prim_meshes), scene_pitch)
            grids.append(points_distance_grid(pts, scene_pitch, margin))
        self._scene_grids = grids
        # a scene of analytic primitives (and the floor): the certificate's margin tests go to the compiled test
        # first (``_primitives.body_near``, tens of microseconds), FCL's distance on the meshes (~1 ms a call)
        # only for what it cannot prove (it holds the round primitives' meshes in their circumscribing shapes:
        # within a few millimetres of one only FCL can tell)
        self._primitives = pack_primitives(analytic) if analytic and not prim_meshes and not voxels else None
        self._floor_z = -np.inf if self.scene.floor_z is None else float(self.scene.floor_z)
        self._scene_packed = pack_grids(grids)
        self._pack_call_args()

    def _pack_call_args(self) -> None:
        """The compiled kernels' fixed arguments, packed once (a call's Python glue is part of its cost), and
        scratch buffers for small batches."""
        p = self._packed
        sd, sm, sg, spad = self._scene_packed
        self._prepass_args = (
            (p["base"], p["origins"], p["sc"], p["sr"], p["sl"], p["sb"], p["boff"], p["bsc"], p["bsr"],
             p["cc"], p["cr"], p["coff"], p["tris"], p["toff"], p["tidx"], p["runs"], p["run_off"], p["gsc"], p["gsr"],
             p["gboff"], p["gmoff"], p["gmem"]),
            (p["fixed_data"], p["fixed_meta"], p["fixed_geo"], p["fixed_pad"], p["winv"], p["wbound"],
             sd, sm, sg, spad, p["tab_data"], p["tab_meta"], p["tab_geo"], p["ptab_data"], p["ptab_meta"], p["ptab_geo"],
             p["fixed_pairs"], p["self_pairs"], self._floor_z, *self._occ, *self._arm_grid_args, p["probes"]),
        )
        self._primitive_args = None if self._primitives is None else (
            p["boff"], p["coff"], p["cc"], p["cr"], p["runs"], p["run_off"], p["tris"], p["tidx"], self._floor_z,
            *self._primitives)
        self._resolve_args = None
        if self.fast and (self._fixed_exact.any() or self._self_exact.any()):
            self._resolve_args = self._resolve_pack(self._fixed_exact, self._self_exact, self._fixed_grid,
                                                    self._link_grid, self._pair_grids, self._pair_scratch)
        self._margin_resolve_args = None  # packed on the first margin test (``_margin_args``)
        if self.fast:
            # the margin tests' grids of every body (~1.5 s, once per process): here, not inside a plan's budget
            _margin_routing(self.robot, self._fixed)
        m = 64
        self._scratch = (np.empty((m, len(self._checks)), np.bool_), np.zeros(m, np.bool_),
                         np.empty((m, self.robot.dof, 4, 4)))

    def compiled_tests(self) -> "CompiledTests | None":
        """The compiled tests' packed arguments, for kernels that check states without coming back to Python
        (``service._grow``: RRT-Connect's inner loop); read-only. None for a checker with ``fast=False``
        (every state goes to FCL)."""
        if not self.fast:
            return None
        head, tail = self._prepass_args
        return CompiledTests(head=head, tail=tail, resolve=self._resolve_args, has_scene=self._has_scene,
                             margin=self._no_margin, checks=len(self._checks), threads=self.threads)

    @property
    def threads(self) -> int:
        """How many threads the compiled tests share a batch among (fixed at construction: the scratch is per
        thread)."""
        return self._threads

    @property
    def pair_counts(self) -> np.ndarray:
        """(4,) int64: the compiled pair test's child lookups [0] and triangle pairs tested [3] so far."""
        return self._pair_counts.sum(axis=0)

    def _resolve_pack(self, fixed_exact, self_exact, fixed_grid, link_grid, tg: dict, scratch: tuple) -> tuple:
        """resolve_pairs' arguments after (poses, need, hit, margin) for one pair routing (``_pair_routing``)."""
        p = self._packed
        return (len(ARM_BODIES), p["fixed_pairs"], fixed_exact, p["self_pairs"],
                self_exact, p["sc"], p["sr"], p["sl"], p["boff"], p["cc"], p["cr"], p["coff"], p["tris"],
                p["tidx"], p["runs"], p["run_off"], p["fixed_data"], p["fixed_meta"], p["fixed_geo"], p["fixed_pad"],
                p["winv"], *self._arm_grid_args, tg["tris"], tg["box"], tg["meta"], tg["geo"], tg["start"], tg["cells"],
                tg["emask"], tg["cmask"],
                fixed_grid, link_grid, *scratch, self._pair_counts)

    def _margin_args(self) -> tuple:
        """resolve_pairs' arguments for margin tests: every pair routed to the compiled test (``_margin_routing``)."""
        if self._margin_resolve_args is None:
            fe, se, fg, lg, tg = _margin_routing(self.robot, self._fixed)
            scratch = _pair_scratch(len(tg["tris"]), self.threads)
            self._margin_resolve_args = self._resolve_pack(fe, se, fg, lg, tg, scratch)
        return self._margin_resolve_args

    # ------------------------------------------------------------------ exact
    # FCL objects are the checker's own (a check moves its arm bodies), made on the first exact test: most
    # checkers never make one (the compiled tests decide), and making them would build the meshes' BVHs.
    @functools.cached_property
    def _links(self) -> list[fcl.CollisionObject]:
        g = robot_geometry(self.robot)
        return [fcl.CollisionObject(g.bvh[k], fcl.Transform()) for k in self._arm_keys]

    @functools.cached_property
    def _world_objects(self) -> dict[str, fcl.CollisionObject]:
        g = robot_geometry(self.robot)
        return {name: fcl.CollisionObject(g.bvh[key], fcl.Transform(self._world_poses[name][:3, :3],
                                                                  self._world_poses[name][:3, 3]))
                for name, key in self._world_keys.items()}

    def prepare_exact(self) -> None:
        """Build now what the first exact (FCL) tests would build inside a plan: the BVHs of the arm's meshes
        (shared by a robot's checkers; ~0.5 s the first time) and the scene's broadphase. For a scene of
        primitives, where FCL decides a share of the states (17% of random states on the example scene); a
        perceived scene seldom needs either. The other bodies' BVHs stay lazy: the compiled pair tests decide
        nearly every arm-vs-body check."""
        self._links  # noqa: B018 (a cached property: built on first access)
        if self._has_scene and any(not isinstance(ob, VoxelOccupancy) for ob in self.scene.obstacles):
            self._broadphase()

    def _broadphase(self) -> fcl.DynamicAABBTreeCollisionManager:
        """FCL's broadphase over the scene, built on first use (see ``__init__``)."""
        if self._manager is None:
            self._manager, self._scene_objs = self.scene.fcl_manager()
        return self._manager

    def _set_body(self, i: int, link_poses: np.ndarray) -> fcl.CollisionObject:
        """Place arm body i (0..6 links, 7..8 fingers) from the 7 link poses of one state."""
        pose = link_poses[i] if i < 7 else link_poses[6] @ self._finger_offsets[ARM_BODIES[i]]
        obj = self._links[i]
        obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
        return obj

    def _collide_pair(self, a: fcl.CollisionObject, b: fcl.CollisionObject) -> bool:
        self.stats.fcl_calls += 1
        return fcl.collide(a, b, self._request, fcl.CollisionResult()) > 0

    def _bodies(self, check: tuple, link_poses: np.ndarray, placed: set
                ) -> tuple[fcl.CollisionObject, fcl.CollisionObject | None]:
        """The two FCL objects of exact test ``check`` (kind, arm body, other) at one state's link poses (the
        second None: the scene); arm bodies are posed once per state (``placed`` holds those done)."""
        kind, i, other = check
        for body in (i, other) if kind == 2 else (i,):
            if body not in placed:
                self._set_body(body, link_poses)
                placed.add(body)
        if kind == 0:
            return self._links[i], None
        return self._links[i], self._world_objects[other] if kind == 1 else self._links[other]

    def _distance_pair(self, a: fcl.CollisionObject, b: fcl.CollisionObject) -> float:
        self.stats.fcl_calls += 1
        return float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))

    def _distance_scene(self, obj: fcl.CollisionObject) -> float:
        if not self._has_scene:
            return np.inf
        manager = self._broadphase()
        self.stats.fcl_calls += 1
        data = fcl.DistanceData()
        manager.distance(obj, data, fcl.defaultDistanceCallback)
        return float(data.result.min_distance)

    def _collide_scene(self, obj: fcl.CollisionObject) -> bool:
        if not self._has_scene:
            return False
        manager = self._broadphase()
        self.stats.fcl_calls += 1
        data = fcl.CollisionData(request=self._request)
        manager.collide(obj, data, fcl.defaultCollisionCallback)
        return bool(data.result.is_collision)

    # ------------------------------------------------------------------ batch
    def _need(self, qs: np.ndarray, stop_on_hit: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Link poses (N, 7, 4, 4), (N, C) True where check c (``self._checks``) might find a contact and
        still needs FCL, and (N,) True where the compiled path proved a contact itself (floor and voxels,
        other bodies, self pairs: exact triangle tests). With ``stop_on_hit`` the compiled pass ends at the
        first state in contact with the scene and the arrays hold only the states up to it (N' <= N)."""
        return self._flags(qs, stop_on_hit)[:3]

    def _flags(self, qs: np.ndarray, stop_on_hit: bool = False, scratch: bool = False,
               margin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
        """``_need`` and two counts: states in contact, states flagging some exact test (-1: not counted).
        With ``scratch`` small batches use the checker's own buffers: valid until the next call. With
        ``margin`` (N, NB) metres the compiled tests ask "within the margin of" (see ``clear``); the flagged
        pairs go to the compiled triangle test with the margin (every pair it has grids for) rather than to FCL's
        distance."""
        n = len(qs)
        if scratch and n <= len(self._scratch[1]):  # small batches (motion checks, OMPL's single states)
            need, hit_scene, poses = (a[:n] for a in self._scratch)
        else:
            need = np.empty((n, len(self._checks)), np.bool_)
            hit_scene = np.zeros(n, np.bool_)
            poses = np.empty((n, self.robot.dof, 4, 4))
        head, tail = self._prepass_args
        done, hits, flagged = prepass_threads(qs, *head, hit_scene, *tail,
                                              self._no_margin if margin is None else margin, need, poses,
                                              stop_on_hit, self.threads)
        if done < n:
            poses, need, hit_scene = poses[:done], need[:done], hit_scene[:done]
        if flagged and self.fast:  # most states flag no pair at all
            if margin is None and self._resolve_args is not None:
                resolve_pairs(poses, need, hit_scene, self._no_margin, *self._resolve_args, self.threads)
                hits, flagged = -1, -1  # unknown again
            elif margin is not None:
                resolve_pairs(poses, need, hit_scene, margin, *self._margin_args(), self.threads)
                hits, flagged = -1, -1
        if not self.fast:
            need[:] = True
            hit_scene[:] = False
            hits, flagged = 0, len(need)
        if not self._has_scene and flagged:
            need[:, : len(ARM_BODIES)] = False
            flagged = -1
        return poses, need, hit_scene, hits, flagged

    def check(self, qs: np.ndarray) -> np.ndarray:
        """Validity of states. qs: (N, 7) radians -> (N,) bool, True = collision-free."""
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim == 1:
            qs = qs[None]
        if qs.ndim != 2 or qs.shape[1] != self.robot.dof:
            raise CollisionInputError(f"states must be (N, {self.robot.dof}), got {qs.shape}")
        if not np.isfinite(qs).all():
            raise CollisionInputError("states contain NaN or inf")
        return self._check(np.ascontiguousarray(qs))

    def _all_free(self, qs: np.ndarray) -> bool:
        """True when every state of (N, 7) (finite, contiguous) is free; stops at the first contact (the
        compiled pass at the first scene contact, FCL at the first state in contact)."""
        valid = self._check(qs, first_hit=True)
        return len(valid) == len(qs) and bool(valid.all())

    def _check(self, qs: np.ndarray, first_hit: bool = False, prefix: bool = False) -> np.ndarray:
        """check() on validated input; with ``first_hit`` only the states up to the first one found in
        collision are decided (the result is that long; it ends with False unless all are free): with
        ``prefix`` that one is the first in order, without it (an all-free test) only some state in
        collision, and True entries before it may be undecided."""
        t0 = time.perf_counter()
        poses, need, hit_scene, hits, flagged = self._flags(qs, stop_on_hit=first_hit, scratch=True)
        n = len(hit_scene)
        valid = ~hit_scene
        any_hit = hits > 0 or (hits < 0 and hit_scene.any())
        if first_hit and any_hit:
            k = int(np.argmax(hit_scene))
            if not prefix or not flagged or not need[:k].any():
                self.stats.states += n
                self.stats.seconds += time.perf_counter() - t0
                return valid[: k + 1]
            # states before the first scene contact still need FCL (self / other-body pairs): decide them
            n = k + 1
            poses, need, valid = poses[:n], need[:n], valid[:n]
        todo = ()
        if flagged:  # some state may still need FCL
            rows = need.any(axis=1)
            if any_hit:
                rows &= valid
            todo = np.flatnonzero(rows)
        checks = self._checks
        for k in todo:
            self.stats.exact_states += 1
            placed = set()
            for c in np.nonzero(need[k])[0]:
                a, b = self._bodies(checks[c], poses[k], placed)
                hit = self._collide_scene(a) if b is None else self._collide_pair(a, b)
                if hit:
                    valid[k] = False
                    break
            if first_hit and not valid[k]:
                self.stats.states += k + 1
                self.stats.seconds += time.perf_counter() - t0
                return valid[: k + 1]
        self.stats.states += n
        self.stats.seconds += time.perf_counter() - t0
        return valid

    def clear(self, qs: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """(N,) True where every arm body b of state qs[i] is proven farther than margin[i, b] from the scene
        and the robot's other bodies, and two arm bodies a, b farther apart than margin[i, a] + margin[i, b].

        qs (N, 7) rad, margin (N, NB) metres >= 0 (NB = len(ARM_BODIES)). Conservative like ``check``: False
        means "closer than the margin" or only "not proven" (the compiled tests grow each occupied cube by
        the margin on every side, which holds its margin-neighbourhood with room to spare; two bodies' triangles
        count as within the margin unless a separating axis proves them farther apart). What the compiled
        tests leave open (scene tests against primitives that ``_primitives.body_near`` cannot prove clear, a
        finger against the other finger) is FCL's exact distance on the meshes. Zero margins give ``check``'s
        verdict.
        """
        qs = np.ascontiguousarray(np.asarray(qs, dtype=np.float64))
        margin = np.ascontiguousarray(np.asarray(margin, dtype=np.float64))
        if qs.ndim != 2 or qs.shape[1] != self.robot.dof or not np.isfinite(qs).all():
            raise CollisionInputError(f"states must be finite (N, {self.robot.dof}), got {qs.shape}")
        if margin.shape != (len(qs), len(ARM_BODIES)) or not (np.isfinite(margin).all() and (margin >= 0).all()):
            raise CollisionInputError(f"margins must be finite, >= 0 and ({len(qs)}, {len(ARM_BODIES)})")
        return self._clear(qs, margin)[0]

    def _clear(self, qs: np.ndarray, margin: np.ndarray, deadline: float | None = None
               ) -> tuple[np.ndarray, bool] | None:
        """``clear`` on validated input, and whether FCL found some state's bodies in contact; None when
        ``deadline`` (time.perf_counter) passes (looked at before each state that needs FCL).

        FCL's distances are remembered per test: a body whose points moved at most s (``sweep_radii``) from
        a state where FCL measured distance D is still farther than D - s (D - s_a - s_b for two arm
        bodies), so along a path most tests are decided by the last measurement (conservative advancement)."""
        t0 = time.perf_counter()
        poses, need, hit, _, flagged = self._flags(qs, margin=margin)
        ok = ~hit
        contact = False
        if flagged:
            checks, sweep, memo = self._checks, self._sweep, self._distances
            for k in np.flatnonzero(need.any(axis=1) & ok):
                if deadline is not None and time.perf_counter() > deadline:
                    self.stats.seconds += time.perf_counter() - t0
                    return None
                self.stats.exact_states += 1
                placed = set()
                q = qs[k]
                for c in np.nonzero(need[k])[0]:
                    kind, i, other = checks[c]
                    limit = margin[k, i] + (margin[k, other] if kind == 2 else 0.0)
                    if kind == 0 and self._primitives is not None and not body_near(
                            poses[k, min(i, self.robot.dof - 1)], i, limit, *self._primitive_args):
                        continue  # compiled proof (the link frame: a finger's triangles ride in the wrist's)
                    seen = memo.get(c)
                    if seen is not None:
                        step = np.abs(q - seen[0])
                        if kind == 2:
                            # two arm bodies: the joints up to the proximal one's link move both rigidly
                            first = min(i, self.robot.dof - 1) + 1
                            moved = step[first:] @ sweep[other, first:]
                        else:
                            moved = step @ sweep[i]
                        if seen[1] - moved > limit:
                            continue
                    a, b = self._bodies(checks[c], poses[k], placed)
                    dist = self._distance_scene(a) if b is None else self._distance_pair(a, b)
                    memo[c] = (q.copy(), dist)
                    if not dist > limit:  # FCL reports a contact as a distance <= 0
                        ok[k] = False
                        contact = contact or dist <= 0.0
                        break
        self.stats.states += len(qs)
        self.stats.seconds += time.perf_counter() - t0
        return ok, contact

    def _clear_batches(self, qs: np.ndarray, margin: np.ndarray, deadline: float | None
                       ) -> np.ndarray | bool | None:
        """``_clear`` in batches of 64 (the deadline is looked at every few ms): (N,) bool, False when FCL
        found a contact (nothing can certify that path), None when the deadline passed."""
        ok = np.empty(len(qs), bool)
        for s in range(0, len(qs), 64):
            if deadline is not None and time.perf_counter() > deadline:
                return None
            part = self._clear(qs[s : s + 64], margin[s : s + 64], deadline)
            if part is None:
                return None
            if part[1]:
                return False
            ok[s : s + 64] = part[0]
        return ok

    def path_certified(self, path: np.ndarray, resolution: float, deadline: float | None = None,
                       min_margin: float = CERTIFY_MIN_MARGIN, max_margin: float | None = None) -> bool | None:
        """True when every configuration on the straight joint-space segments of a (M, 7) path is proven
        collision-free, between the samples too; False when that cannot be proven (a contact, or a
        clearance below ``min_margin`` metres); None when ``deadline`` (time.perf_counter) passes first.

        A discrete check at any step can step over a contact thinner than the step (a finger grazing the
        pedestal for 0.001 rad of a 0.12 rad segment). Here the path is sampled at most ``resolution`` rad
        apart (max-norm), and closer where a body sweeps more than 2 * ``max_margin`` between samples, and each
        interval [qa, qb] is certified by its end states: a point of body b moves at most
        S_b = sum_j |qb_j - qa_j| R[b, j] along it (R: ``sweep_radii``), so every configuration inside lies
        within S_b / 2 of an end's pose, and both ends clearing everything by S_b / 2 (``clear``) proves the
        interval free. An interval whose ends do not clear their margin is halved (the margin halves with it)
        until it is certified or its margins fall below ``min_margin``. ``max_margin`` defaults to
        CERTIFY_MAX_MARGIN, or CERTIFY_MAX_MARGIN_FCL when the scene holds mesh obstacles (FCL's distance).
        """
        path = self._path_input(path, resolution)
        if max_margin is None:
            max_margin = CERTIFY_MAX_MARGIN_FCL if self._scene_grids and self._primitives is None else CERTIFY_MAX_MARGIN
        if len(path) == 1:
            return bool(self.check(path)[0])
        dq = np.abs(np.diff(path, axis=0))  # (M-1, 7)
        sweep = dq @ self._sweep.T  # (M-1, NB): how far each body's points can move along each segment
        # samples at most ``resolution`` apart and close enough that no margin exceeds ``max_margin``: a margin
        # of several millimetres makes every test near a surface expensive (more voxels and triangles in reach)
        steps = np.maximum(1, np.maximum(np.ceil(dq.max(axis=1) / resolution),
                                         np.ceil(sweep.max(axis=1) / (2.0 * max_margin))).astype(int))
        half = 0.5 * sweep / steps[:, None]  # (M-1, NB): each interval's half-sweep
        # sample points (P, 7) and their margins: the larger half-sweep of the intervals they end
        seg = np.repeat(np.arange(len(steps)), steps)
        frac = np.concatenate([np.arange(1, n + 1) / n for n in steps])
        points = np.concatenate([path[:1], path[seg] + frac[:, None] * (path[seg + 1] - path[seg])])
        margins = np.concatenate([half[:1], half[seg]])
        ends = np.cumsum(steps)[:-1]  # the points shared by two segments
        margins[ends] = np.maximum(half[:-1], half[1:])
        ok = self._clear_batches(points, margins, deadline)
        if ok is None or ok is False:
            return ok
        bad = np.flatnonzero(~(ok[:-1] & ok[1:]))  # interval i runs from point i to point i + 1
        if len(bad) == 0:
            return True
        if not self._check(points[~ok]).all():
            return False  # a sample in collision: no finer look can certify the path
        # Halve the intervals not yet certified; an end that cleared a margin clears every smaller one.
        qa, qb, h = points[bad], points[bad + 1], half[seg[bad]]
        ka, kb = ok[bad], ok[bad + 1]
        while len(qa):
            if deadline is not None and time.perf_counter() > deadline:
                return None
            h = 0.5 * h
            if (h.max(axis=1) < min_margin).any():
                return False
            mid = 0.5 * (qa + qb)
            if not self._check(mid).all():
                return False  # a state on the path in collision: no finer look can certify it
            # each unknown end and the midpoint, tested at the halved margin
            res = self._clear_batches(np.concatenate([qa[~ka], mid, qb[~kb]]), np.concatenate([h[~ka], h, h[~kb]]),
                                      deadline)
            if res is None or res is False:
                return res
            na = int((~ka).sum())
            ka = ka.copy()
            kb = kb.copy()
            ka[~ka] = res[:na]
            km = res[na : na + len(mid)]
            kb[~kb] = res[na + len(mid):]
            # halves: [qa, mid] and [mid, qb]; keep those with an end still not clear
            qa2 = np.concatenate([qa, mid])
            qb2 = np.concatenate([mid, qb])
            ka2 = np.concatenate([ka, km])
            kb2 = np.concatenate([km, kb])
            h2 = np.concatenate([h, h])
            keep = ~(ka2 & kb2)
            qa, qb, ka, kb, h = qa2[keep], qb2[keep], ka2[keep], kb2[keep], h2[keep]
        return True

    def sweep_radii(self) -> np.ndarray:
        """(NB, 7) metres per radian: how far any point of arm body b can move per radian of joint j at this
        checker's gripper opening (``sweep_radii``); read-only."""
        out = self._sweep.view()
        out.flags.writeable = False
        return out

    def free_prefix(self, qs: np.ndarray) -> int:
        """How many of the states qs (N, 7), taken in order, are free before the first one in collision (N when
        all are): one compiled pass that stops at the first contact (a CONNECT's whole line in one call)."""
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim != 2 or qs.shape[1] != self.robot.dof or not np.isfinite(qs).all():
            raise CollisionInputError(f"states must be finite (N, {self.robot.dof}), got {qs.shape}")
        valid = self._check(np.ascontiguousarray(qs), first_hit=True, prefix=True)
        return len(qs) if len(valid) == len(qs) and valid.all() else len(valid) - 1

    def is_valid(self, q: np.ndarray) -> bool:
        """One state (7,) -> True if collision-free."""
        return bool(self.check(np.asarray(q, float)[None])[0])

    def _segment_input(self, q0, q1, resolution: float) -> tuple[np.ndarray, np.ndarray]:
        dof = self.robot.dof
        try:
            q0 = np.asarray(q0, float)
            q1 = np.asarray(q1, float)
            resolution = float(resolution)
        except (TypeError, ValueError) as exc:
            raise CollisionInputError("segment end points and resolution must be numbers") from exc
        if q0.shape != (dof,) or q1.shape != (dof,):
            raise CollisionInputError(f"segment end points must be ({dof},), got {q0.shape} and {q1.shape}")
        if not (np.isfinite(q0).all() and np.isfinite(q1).all()):
            raise CollisionInputError("segment end points contain NaN or inf")
        if not (np.isfinite(resolution) and resolution > 0):
            raise CollisionInputError(f"resolution must be a positive number of radians, got {resolution}")
        return q0, q1

    def motion_valid(self, q0: np.ndarray, q1: np.ndarray, resolution: float) -> bool:
        """Straight joint-space segment q0 -> q1 checked at steps of at most ``resolution`` rad (max-norm).

        The end state q1 is checked too; q0 is assumed valid (it is in the tree).
        """
        q0, q1 = self._segment_input(q0, q1, resolution)
        steps = max(1, int(np.ceil(np.max(np.abs(q1 - q0)) / resolution)))
        # Check in an order that finds collisions early: end first, then midpoints outward (van der Corput).
        qs = q0 + bisection_order(steps)[:, None] * (q1 - q0)
        return self._all_free(qs)  # one compiled pass that stops at the first contact

    def _path_input(self, path, resolution) -> np.ndarray:
        try:
            path = np.asarray(path, float)
            resolution = float(resolution)
        except (TypeError, ValueError) as exc:
            raise CollisionInputError("path must be an (M, 7) array of numbers, resolution a number") from exc
        if path.ndim != 2 or path.shape[1] != self.robot.dof or len(path) == 0:
            raise CollisionInputError(f"path must be (M>=1, {self.robot.dof}), got {path.shape}")
        if not np.isfinite(path).all():
            raise CollisionInputError("path contains NaN or inf")
        if not (np.isfinite(resolution) and resolution > 0):
            raise CollisionInputError(f"resolution must be a positive number of radians, got {resolution}")
        return path

    def path_valid(self, path: np.ndarray, resolution: float, deadline: float | None = None) -> bool | None:
        """Every state of a (M, 7) path and every segment at ``resolution`` rad (max-norm), in big batches.

        Returns None when ``deadline`` (time.perf_counter) passes before the answer is known.
        """
        path = self._path_input(path, resolution)
        states = [path[:1]]
        for a, b in zip(path[:-1], path[1:]):
            n = max(1, int(np.ceil(np.max(np.abs(b - a)) / resolution)))
            states.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
        qs = np.concatenate(states)
        for s in range(0, len(qs), 64):  # small batches: the deadline is looked at every few ms
            if deadline is not None and time.perf_counter() > deadline:
                return None
            if not self._all_free(np.ascontiguousarray(qs[s : s + 64])):
                return False
        return True


def compile_primitive_test(robot: Robot) -> "CollisionChecker":
    """Compile (or load from numba's cache) the margin test against primitives (``_primitives.body_near``,
    ~4 s to compile) by one call on a small scene: a checker built later finds it ready, and the first
    certificate of a problem file's scene does not pay for it inside its planning time. Returns the small
    scene's checker (for warming other kernels on a scene of primitives)."""
    from .scene import Sphere, translation

    checker = CollisionChecker(robot, Scene((Sphere(0.1, translation((0.7, -0.4, 0.3))),), floor_z=-0.9))
    poses = robot.fk(np.zeros((1, robot.dof)))[0]
    body_near(poses[robot.dof - 1], len(ARM_BODIES) - 1, 0.002, *checker._primitive_args)
    return checker


def sweep_radii(robot: Robot, vertices: list[np.ndarray], finger_offsets: dict[str, np.ndarray]) -> np.ndarray:
    """R (NB, 7): metres a point of arm body b can move per radian of joint j, a bound valid in every state.

    vertices[b] (V_b, 3): body b's mesh in its own frame (a finger's in the finger's frame, riding on the
    wrist at ``finger_offsets``). A joint turning at unit rate moves a point at its distance from the
    joint's axis; for the body's own link that is the vertex's distance from the frame's z axis, for a joint
    j further up at most the chain of joint-origin offsets from joint j to the body's link plus the
    vertex's distance from that link's origin (triangle inequality: no sampling, nothing state-dependent).
    The motion of a straight segment qa -> qb moves every point of b by at most |qb - qa| @ R[b].
    """
    dof = robot.dof
    offsets = np.linalg.norm(robot.joint_origins[:, :3, 3], axis=1)  # |origin of joint k - origin of joint k-1|
    out = np.zeros((len(ARM_BODIES), dof))
    for b, name in enumerate(ARM_BODIES):
        v = np.asarray(vertices[b], float)
        link = min(b, dof - 1)
        if b >= dof:  # a finger: its vertices in the wrist's frame
            off = finger_offsets[name]
            v = v @ off[:3, :3].T + off[:3, 3]
        reach = float(np.linalg.norm(v, axis=1).max())
        out[b, link] = float(np.linalg.norm(v[:, :2], axis=1).max())
        for j in range(link):
            out[b, j] = float(offsets[j + 1 : link + 1].sum()) + reach
    return np.where(out > 0.0, out * (1.0 + 1e-9) + 1e-9, 0.0)  # rounding: never below the bound


@functools.lru_cache(maxsize=512)
def bisection_order(steps: int) -> np.ndarray:
    """Fractions (steps,) of a segment in the order a motion check visits them: the end first, then
    midpoints outward (cached: segments of the same length share it)."""
    ts = np.arange(1, steps + 1) / steps
    order = ts[np.argsort(_van_der_corput(steps))]
    order.setflags(write=False)
    return order


def _van_der_corput(n: int) -> np.ndarray:
    """A permutation key for 0..n-1: the last index first, then bisection order."""
    keys = np.empty(n)
    for i in range(n):
        x, f, k = 0.0, 0.5, i + 1
        while k:
            x += f * (k & 1)
            k >>= 1
            f *= 0.5
        keys[i] = x
    keys[-1] = -1.0
    return keys


def max_link_speed(robot: Robot, rng: np.random.Generator | None = None, n: int = 2000) -> float:
    """Largest displacement (m) of any collision-mesh vertex per radian of max-norm joint motion.

    Estimated as the sum over joints of the farthest vertex distance from that
    joint's axis over sampled states (a joint moves every point downstream of it
    by at most its distance to the axis per radian). Used to choose the motion
    check resolution.
    """
    rng = rng or np.random.default_rng(0)
    qs = robot.sample_uniform(rng, n)
    poses = robot.fk(qs)
    verts = [np.asarray(m.vertices) for m in robot.link_meshes]
    # the fingers ride on the wrist: count their envelopes' vertices as the wrist's
    offsets = robot.finger_offsets(RobotState.default())
    extra = [np.asarray(robot.body_meshes[b + ENVELOPE].vertices) @ offsets[b][:3, :3].T + offsets[b][:3, 3]
             for b in ARM_BODIES[7:]]
    verts[6] = np.concatenate([verts[6]] + extra)
    total = 0.0
    for j in range(robot.dof):
        axis_p = poses[:, j, :3, 3]
        axis_d = poses[:, j, :3, 2]
        best = 0.0
        for b in range(j, robot.dof):
            world = np.einsum("nij,vj->nvi", poses[:, b, :3, :3], verts[b][::20]) + poses[:, b, None, :3, 3]
            rel = world - axis_p[:, None]
            along = np.einsum("nvi,ni->nv", rel, axis_d)
            dist = np.linalg.norm(rel - along[..., None] * axis_d[:, None], axis=-1)
            best = max(best, float(dist.max()))
        total += best
    return total

"""RGB-D frame + camera -> point cloud -> self-filter -> conservative voxel occupancy.

Steps (all numpy, one frame):
1. depth (REP 118: uint16 millimetres or float32 metres, 0/NaN = no reading)
   -> points in the base frame, readings outside [min_range, max_range] dropped;
2. crop to the arm's workspace, bin into voxels (``voxel_size``);
3. self-filter: points within a noise-aware margin of the robot's own surface
   (arm at the start state, torso, head, left arm) are removed: depth noise
   grows with z^2 (sigma ~ 2 cm at 3 m), so the margin does too;
4. voxels seen by fewer than ``min_points`` points are dropped (speckle);
5. occlusion: one depth frame hides the back of every obstacle, so each
   occupied voxel is extended away from the camera by ``shadow_depth``; for
   person-sized clusters (taller than ``tall_cluster_height``) by the longer
   ``tall_shadow_depth`` (a body-shaped prior: a person is ~0.3 m deep and may
   hold arms out behind what the camera sees).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from .camera import Camera
from .robot import FLOOR_Z, Robot
from .scene import Scene, VoxelOccupancy


class BadFrame(ValueError):
    """The RGB-D frame cannot be used (wrong size or dtype, no valid depth, NaN camera)."""


@dataclass(frozen=True)
class PerceptionSettings:
    """Perception parameters (metres)."""

    voxel_size: float = 0.03
    min_range: float = 0.2
    max_range: float = 5.5
    pixel_stride: int = 2
    # workspace crop in the base frame: (min xyz, max xyz)
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-0.6, -1.7, -0.95), (1.9, 1.2, 1.4))
    min_points: int = 2
    self_filter_base: float = 0.03
    self_filter_sigmas: float = 2.5
    depth_noise_coeff: float = 0.0022  # sigma(z) = coeff * z^2 (RealSense D435-like)
    shadow_depth: float = 0.32
    tall_cluster_height: float = 1.0
    tall_shadow_depth: float = 0.42
    # The floor is known (the robot stands on it): readings within floor_band of it
    # are floor, and the floor enters the scene as one slab instead of thousands of voxels.
    floor_z: float | None = FLOOR_Z
    floor_band: float = 0.04

    def __post_init__(self) -> None:
        if not (0.005 <= self.voxel_size <= 0.2):
            raise ValueError("voxel_size must be within [0.005, 0.2] m")
        if not (0 < self.min_range < self.max_range):
            raise ValueError("need 0 < min_range < max_range")
        if self.pixel_stride < 1:
            raise ValueError("pixel_stride must be >= 1")

    def noise_sigma(self, z: np.ndarray) -> np.ndarray:
        return self.depth_noise_coeff * np.square(z)


@dataclass
class PerceptionResult:
    occupancy: VoxelOccupancy
    points_total: int
    points_valid: int
    points_self: int
    voxels_surface: int
    voxels_shadow: int
    seconds: float
    stats: dict = field(default_factory=dict)

    floor_z: float | None = None
    hidden: np.ndarray | None = None  # (N,) bool over occupancy.centers: voxels assumed, not seen

    def scene(self) -> Scene:
        return Scene((self.occupancy,), floor_z=self.floor_z)


def carve_state(result: PerceptionResult, robot: Robot, q: np.ndarray, margin: float | None = None) -> PerceptionResult:
    """Free the hidden voxels that the arm at ``q`` itself would fill (the caller's goal, typically).

    A goal behind a person is in space the camera could not see, which perception
    treats as occupied. The caller asserts the goal pose is free, so the hidden
    voxels the arm occupies there are released, and only those: voxels whose cube
    reaches the arm's surface (``margin`` defaults to the voxel's half-diagonal plus
    the surface-sampling error). Seen surfaces are never carved, and the approach
    to the goal still has to pass through space that is seen to be free.
    Returns a new result; ``stats["voxels_goal_carved"]`` counts what was freed.
    """
    if result.hidden is None or not result.hidden.any():
        return result
    q = robot.validate(q, what="goal")
    arm_tree, _, sample_err = robot_surface_tree(robot, q)
    vs = result.occupancy.voxel_size
    m = vs * np.sqrt(3.0) / 2.0 + sample_err if margin is None else float(margin)
    centres = result.occupancy.centers
    idx = np.nonzero(result.hidden)[0]
    d = _near_query(arm_tree, centres[idx], m)
    drop = idx[d <= m]
    if len(drop) == 0:
        return result
    keep = np.ones(len(centres), bool)
    keep[drop] = False
    stats = dict(result.stats, voxels_goal_carved=int(len(drop)))
    return replace(result, occupancy=VoxelOccupancy(centres[keep], vs), hidden=result.hidden[keep], stats=stats,
                   voxels_shadow=result.voxels_shadow - int(len(drop)))


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """REP 118: uint16 -> millimetres; float -> metres. 0 and NaN mean no reading. Returns float32 metres, NaN = none."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise BadFrame(f"depth must be a 2-D image, got shape {d.shape}")
    if d.dtype == np.uint16:
        m = d.astype(np.float32) / 1000.0
    elif d.dtype in (np.float32, np.float64):
        m = d.astype(np.float32)
    else:
        raise BadFrame(f"depth must be uint16 millimetres or float32 metres, got {d.dtype}")
    m = np.where(np.isfinite(m) & (m > 0), m, np.nan)
    return m


def back_project(depth_m: np.ndarray, camera: Camera, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres -> (points (N, 3) in the base frame, z (N,) along the optical axis).

    Pixels with NaN are skipped. ``stride`` subsamples rows and columns.
    """
    if depth_m.shape != (camera.height, camera.width):
        raise BadFrame(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but the camera is {camera.width}x{camera.height}")
    rays = _pixel_rays(camera.width, camera.height, camera.k.tobytes(), camera.pose.tobytes(), stride)
    z = depth_m[::stride, ::stride].reshape(-1)
    ok = np.isfinite(z)
    z = z[ok].astype(np.float64)
    return rays[ok] * z[:, None] + camera.pose[:3, 3], z


@functools.lru_cache(maxsize=8)
def _pixel_rays(width: int, height: int, k_bytes: bytes, pose_bytes: bytes, stride: int) -> np.ndarray:
    """Base-frame direction of each (strided) pixel scaled so its optical-axis component is 1: (N, 3)."""
    k = np.frombuffer(k_bytes).reshape(3, 3)
    pose = np.frombuffer(pose_bytes).reshape(4, 4)
    v, u = np.mgrid[0:height:stride, 0:width:stride]
    x = (u.reshape(-1) + 0.5 - k[0, 2]) / k[0, 0]
    y = (v.reshape(-1) + 0.5 - k[1, 2]) / k[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1) @ pose[:3, :3].T


@functools.lru_cache(maxsize=4)
def _robot_surface(robot: Robot, spacing: float = 0.03):
    """Surface samples: per arm body in its link frame, and the fixed bodies in the base frame."""
    links = []
    for m in robot.link_meshes:
        v, _ = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=spacing, max_iter=30)
        links.append(np.unique(np.round(v, 4), axis=0))
    fixed = []
    for m in robot.fixed_meshes.values():
        v, _ = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=spacing, max_iter=30)
        fixed.append(np.unique(np.round(v, 4), axis=0))
    fixed_pts = np.concatenate(fixed)
    return links, cKDTree(fixed_pts), spacing / np.sqrt(3.0)


def _near_query(tree: cKDTree, pts: np.ndarray, bound: float) -> np.ndarray:
    """Nearest distances (inf beyond ``bound``), querying only points inside the tree's box grown by bound."""
    out = np.full(len(pts), np.inf)
    if len(pts) == 0:
        return out
    lo = tree.mins - bound
    hi = tree.maxes + bound
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    if inside.any():
        out[inside], _ = tree.query(pts[inside], distance_upper_bound=bound)
    return out


def robot_surface_tree(robot: Robot, q: np.ndarray) -> tuple[cKDTree, cKDTree, float]:
    """KD-trees of the robot's surface at q: (arm at q, fixed bodies), and their sampling error bound."""
    links, fixed_tree, err = _robot_surface(robot)
    poses = robot.fk(np.asarray(q, float))
    arm = np.concatenate([pts @ p[:3, :3].T + p[:3, 3] for pts, p in zip(links, poses)])
    return cKDTree(arm), fixed_tree, err


def perceive(
    depth: np.ndarray,
    camera: Camera,
    robot: Robot,
    q_start: np.ndarray,
    settings: PerceptionSettings = PerceptionSettings(),
) -> PerceptionResult:
    """One depth frame -> conservative occupancy in the base frame.

    depth: (H, W) uint16 mm or float32 m; camera: intrinsics + pose; q_start: (7,) rad,
    the arm's state when the frame was taken (for the self-filter).
    """
    t0 = time.perf_counter()
    q_start = robot.validate(q_start, what="q_start")
    depth_m = depth_to_metres(depth)
    pts, z = back_project(depth_m, camera, settings.pixel_stride)
    total = int(np.ceil(camera.height / settings.pixel_stride) * np.ceil(camera.width / settings.pixel_stride))
    rng_ok = (z >= settings.min_range) & (z <= settings.max_range)
    lo = np.asarray(settings.workspace[0], float)
    hi = np.asarray(settings.workspace[1], float)
    in_ws = np.all((pts >= lo) & (pts < hi), axis=1)
    keep = rng_ok & in_ws
    if settings.floor_z is not None:
        band = settings.floor_band + settings.self_filter_sigmas * settings.noise_sigma(z)
        keep &= pts[:, 2] > settings.floor_z + band
    pts, z = pts[keep], z[keep]
    n_valid = int(rng_ok.sum())
    if n_valid == 0:
        raise BadFrame("the depth image has no valid reading within range")

    vs = settings.voxel_size
    dims = np.ceil((hi - lo) / vs).astype(np.int64)
    idx = np.floor((pts - lo) / vs).astype(np.int64)
    idx = np.minimum(idx, dims - 1)
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]

    # Self-filter. Voxels decide wholesale where they can (certainly inside or
    # outside the margin); only voxels straddling the margin test their points.
    n_self = 0
    if len(pts):
        arm_tree, fixed_tree, sample_err = robot_surface_tree(robot, q_start)
        ukey, inv = np.unique(key, return_inverse=True)
        ucent = lo + (np.stack(np.unravel_index(ukey, tuple(dims)), axis=1) + 0.5) * vs
        half_diag = vs * np.sqrt(3.0) / 2.0
        zc = (ucent - camera.pose[:3, 3]) @ camera.pose[:3, 2]
        m_lo = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(np.maximum(zc - half_diag, 0))
        m_hi = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(zc + half_diag) + sample_err
        reach = float(m_hi.max()) + half_diag
        dc = np.full(len(ukey), np.inf)
        for tree in (arm_tree, fixed_tree):
            dc = np.minimum(dc, _near_query(tree, ucent, reach))
        all_self = dc + half_diag <= m_lo
        no_self = dc - half_diag > m_hi
        is_self = all_self[inv]
        cand = ~(all_self | no_self)[inv]
        if cand.any():
            margin = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(z[cand]) + sample_err
            dmin = np.full(int(cand.sum()), np.inf)
            for tree in (arm_tree, fixed_tree):
                dmin = np.minimum(dmin, _near_query(tree, pts[cand], float(margin.max())))
            is_self[np.nonzero(cand)[0][dmin <= margin]] = True
        n_self = int(is_self.sum())
        key = key[~is_self]

    counts = np.bincount(key, minlength=int(np.prod(dims))).reshape(tuple(dims))
    surface = counts >= settings.min_points
    n_surface = int(surface.sum())
    shadow = _shadow(surface, lo, vs, camera.pose[:3, 3], settings) if n_surface else np.zeros_like(surface)
    hidden = lo + (np.argwhere(shadow) + 0.5) * vs
    n_carved = 0
    if len(hidden) and len(pts):
        # The robot itself fills the space around it at the start state, so no
        # obstacle can be there: carve hidden voxels (space behind other objects)
        # out where the robot is known to be. Seen surface voxels stay: their
        # points already passed the self-filter.
        zc = (hidden - camera.pose[:3, 3]) @ camera.pose[:3, 2]
        margin = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(zc) + sample_err
        d = np.full(len(hidden), np.inf)
        for tree in (arm_tree, fixed_tree):
            d = np.minimum(d, _near_query(tree, hidden, float(margin.max())))
        inside = d <= margin
        n_carved = int(inside.sum())
        hidden = hidden[~inside]
    seen = lo + (np.argwhere(surface) + 0.5) * vs
    centres = np.concatenate([seen, hidden])
    occ = VoxelOccupancy(centres, vs)
    return PerceptionResult(
        hidden=np.concatenate([np.zeros(len(seen), bool), np.ones(len(hidden), bool)]),
        floor_z=settings.floor_z,
        occupancy=occ,
        points_total=total,
        points_valid=n_valid,
        points_self=n_self,
        voxels_surface=n_surface,
        voxels_shadow=len(hidden),
        seconds=time.perf_counter() - t0,
        stats={"voxels_carved": n_carved},
    )


def _shadow(surface: np.ndarray, lo: np.ndarray, vs: float, eye: np.ndarray, settings: PerceptionSettings) -> np.ndarray:
    """Voxels behind each surface voxel (seen from ``eye``) up to the cluster's shadow depth."""
    occ_idx = np.argwhere(surface)
    b0 = occ_idx.min(0)
    b1 = occ_idx.max(0) + 1
    labels, n = ndimage.label(surface[b0[0] : b1[0], b0[1] : b1[1], b0[2] : b1[2]], structure=np.ones((3, 3, 3)))
    lab = labels[tuple((occ_idx - b0).T)]
    # Cluster heights decide which prior applies.
    zmin = ndimage.minimum(occ_idx[:, 2], lab, index=np.arange(1, n + 1))
    zmax = ndimage.maximum(occ_idx[:, 2], lab, index=np.arange(1, n + 1))
    height = (np.asarray(zmax) - np.asarray(zmin) + 1) * vs
    depth_of = np.where(height >= settings.tall_cluster_height, settings.tall_shadow_depth, settings.shadow_depth)
    shadow_len = depth_of[lab - 1]
    centres = lo + (occ_idx + 0.5) * vs
    ray = centres - eye
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    step = vs * 0.5
    n_steps = int(np.ceil(settings.tall_shadow_depth / step))
    out = np.zeros_like(surface)
    dims = np.asarray(surface.shape)
    for s in range(1, n_steps + 1):
        dist = s * step
        active = shadow_len >= dist
        if not active.any():
            break
        p = centres[active] + ray[active] * dist
        ii = np.floor((p - lo) / vs).astype(np.int64)
        ok = np.all((ii >= 0) & (ii < dims), axis=1)
        ii = ii[ok]
        out[ii[:, 0], ii[:, 1], ii[:, 2]] = True
    # Rays from voxel centres leave isolated gaps between them: close voxels that
    # have at least 4 of their 6 neighbours in the hidden volume.
    occ = out | surface
    b0 = np.maximum(np.argwhere(occ).min(0) - 1, 0)
    b1 = np.argwhere(occ).max(0) + 2
    sub = occ[b0[0] : b1[0], b0[1] : b1[1], b0[2] : b1[2]].astype(np.uint8)
    cross = np.zeros((3, 3, 3), np.uint8)
    cross[1, 1, :] = cross[1, :, 1] = cross[:, 1, 1] = 1
    cross[1, 1, 1] = 0
    count = ndimage.convolve(sub, cross, mode="constant")
    out[b0[0] : b1[0], b0[1] : b1[1], b0[2] : b1[2]] |= (count >= 4) & (sub == 0)
    return out & ~surface

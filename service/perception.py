"""RGB-D frame + camera -> point cloud -> self-filter -> conservative voxel occupancy.

Steps (numpy and two numba kernels, one frame):
1. depth (REP 118: uint16 millimetres or float32 metres, 0/NaN = no reading)
   -> points in the base frame, readings outside [min_range, max_range] dropped;
2. crop to the arm's workspace, bin into voxels (``voxel_size``); readings
   within the noise band of the known floor are floor, not voxels;
3. self-filter (``self_filter="image"``, the default): the whole robot (every
   body at the request's start state) is rendered into the request's camera
   (``service.selfmask``, a z-buffer with the same pixel centres as the
   back-projection here). A reading is "robot" and dropped only when its pixel
   lies inside the rendered silhouette dilated by ``image_filter_dilate_px``
   (mesh and calibration error) AND its depth lies within the band
   [z_min - m, z_max + m], z_min the nearest and z_max the farthest rendered
   robot surface in that window (a reading between them can be the robot
   seen through a gap between its covers), m = image_filter_base + the render
   mesh's error + self_filter_sigmas * sigma(z), sigma(z) = depth_noise_coeff
   * z^2. Consequences, by design:
   * a pixel outside the (dilated) silhouette is never dropped: a person 2 cm
     beside the arm stays an obstacle (if the start touches it, the start is
     in collision, which is the true answer);
   * inside the silhouette, a reading clearly IN FRONT of the robot (z <
     z_min - m) is something between the camera and the robot: an obstacle;
   * inside the silhouette, a reading clearly BEHIND the robot's farthest
     rendered surface (z > z_max + m) cannot happen if the model and
     calibration are right (the robot occludes it); it is kept as an obstacle
     too, the conservative reading of a contradiction.
   The old 3-D filter (``self_filter="radius"``: drop points within
   self_filter_base + self_filter_sigmas * sigma(z) of the robot's surface)
   is kept as a fallback only: at 2.6 m its 6.7 cm margin deletes a forearm
   next to the elbow;
4. voxels seen by fewer than ``min_points`` points are dropped (speckle);
5. occlusion: one depth frame hides the back of every obstacle, so each
   occupied voxel is extended away from the camera by ``shadow_depth``; for
   person-sized clusters (taller than ``tall_cluster_height``, or whose top is
   that high above the floor: things stand on something, and a person seen from
   above shows only her head and shoulders) by the longer ``tall_shadow_depth``
   (1.25 m) cut to a body model: only within ``tall_shadow_reach`` (0.9 m) of
   the person's own readings, as far as an arm reaches from a shoulder that
   lies up to 0.15 m inside what is seen of her. That covers a forearm held
   0.6-1.1 m behind her own torso or head along the camera ray (hard problems
   84, 158 and 236: 4 end-to-end paths went into such forearms under the old
   0.42 m shadow; the forearms lie 0.50-0.63 m from her nearest reading), and
   leaves free what lies farther from her than an arm reaches. Their shadow is
   also cast along pixel rays (every second pixel each way): rays from voxel centres fan out
   and leave holes a metre back;
6. unknown space behind the robot (image filter, ``robot_shadow``): the robot
   hides what is behind it just as an obstacle does, and the same shadow rule
   applies there (``shadow_depth`` along the camera ray, every voxel the ray
   passes through), starting from the rendered robot surface (exact, never a
   noisy reading):
   * behind the bodies that stay put during a plan (torso, pedestal, head, the
     left arm), everywhere they are in view, from their own surface (also
     where the planned arm is in front of them);
   * behind the planned (right) arm, "extend" (the default) assumes what is
     seen beside it continues behind it: at each pixel where the arm is the
     nearest robot surface, the nearest obstacle reading farther than the
     arm's *back* there, within ``robot_shadow_reach`` (at the arm's depth)
     of that pixel, is taken as a surface behind the arm, with its shadow. A
     person or box partly hidden by the arm is thus occupied where the arm
     hides it. An object hidden *entirely* behind the arm, with nothing of it
     in view nearby, is not seen (the limit of this rule). The arm's back is
     its farthest rendered surface there, capped at ``arm_thickness`` behind
     its front (the far surface may be another link) and at a static body's
     front. A reading nearer than the back would, continued at its depth,
     lie inside the arm, where nothing can be: it is beside the arm, not
     behind it, and is not continued. The continued surface also lies no
     nearer than the deepest back within ``robot_shadow_slab`` of the pixel,
     so the arm can move sideways a little: continuing a person
     who stands beside the arm at its depth walled the arm in (2-37% of
     0.1 rad moves from the start were free; measured in RESULTS.md);
   * ``robot_shadow="all"`` applies the plain rule behind the arm too (from
     its nearest surface at every silhouette pixel): that also covers objects
     hidden entirely behind it, but the arm then hides its own way out: every
     motion that sweeps its back into the space behind it is refused, and in
     an empty workspace ~90% of 0.15 rad moves from the start are (measured in
     ``benchmarks/perception.py``, where "fixed" (the static bodies only)
     and "off" are measured too);
5b. support (``support``): things stand on something, so hidden space under
   a seen surface voxel is occupied down to the floor, or to the first voxel
   the frame shows free (``service.frustum.hidden_below``): a person seen from
   above hides her own body and legs far deeper than any shadow depth. It
   fills down from seen surfaces only: from hidden space too, the arm's own
   continued shadow walled it in;
6b. out of view (``out_of_view="occupied"``): space outside the camera's
   frustum is unseen space too, where it rests on something (the floor, an
   obstacle, hidden or more out-of-view space; ``service.frustum``): a person
   just outside the image is not known to be absent. Space out of view above a
   floor the frame shows free is not assumed full (above the top of the
   image, say), except:
6c. cut by the border (``border_reach``): an obstacle the image's edge cuts
   (a seen voxel holding a reading within ``border_px`` of the edge) goes on
   out of view, so out-of-view space within ``border_reach`` (0.9 m: an arm's
   length and a hand) of it is unseen space, held up or not. Problem 41 of
   the hard set: a person seen from above held her arms out beyond the image
   over floor seen free, and 6 Table I paths went into them. The same reach
   around *every* seen obstacle covered them too but cut true success from
   39% to 25% on 67 hard problems; around what the border cuts it costs
   little (measured in RESULTS.md);
7. carve: the robot itself fills part of the hidden space at the start state,
   and nothing else can be there, so hidden voxels inside the volume the robot
   fills are released. Two kinds of hidden space, two rules:
   * behind something seen (an obstacle's shadow, an obstacle continued behind
     the arm, the space under a seen surface): exact (``service.carve``): only
     voxels whose cubes meet a body's closed solid at the start state are
     released, so a box 1.8 cm behind the forearm stays occupied (the old
     rule released everything within ~5.6 cm of the arm, and with it most of
     such a box);
   * with nothing seen near it (behind the static bodies, out of view;
     ``PerceptionResult.assumed``): voxels within half a voxel diagonal plus
     the sampling and lookup errors (~5.6 cm) of a body are released, so the
     arm is not walled in by space it hides itself.
   ``carve_state`` applies the same two rules at the caller's goal. Seen
   surface voxels are never carved. (The radius fallback keeps its own rule:
   hidden voxels within its 3-D noise margin of the robot are released.)
8. trim (``trim``; ``service.trim``; image filter only): a seen surface voxel
   keeps only the 1 cm sub-cells at or behind a plane fitted to the readings
   of its 3 x 3 x 3 neighbourhood (planar at the expected noise, or kept
   whole), and only sub-cells that every camera ray through them was seen
   to pass are released (the planned arm's pixels, and its dropouts inside
   its dilated silhouette, do not count). A gripper 2 cm above a seen table
   then no longer touches the table's voxels. A voxel wholly in front of a
   near-horizontal plane that holds no more readings than the surface's noise
   puts there (a Poisson test) is dropped, unless next to one that holds more
   (something standing on the table).

The cost of rule 6 (voxels it adds, states it refuses, its time) is measured by
``benchmarks/perception.py``. Robot bodies come from one helper,
``_robot_bodies``, which reads the robot model's per-body meshes (in body
frames, cached) and poses at the start state (a ``RobotState`` or the right
arm's (7,) joints with the model's defaults for the rest).
"""

from __future__ import annotations

import functools
import time
import weakref
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from numba import njit
from scipy import ndimage
from scipy.spatial import cKDTree

from . import carve, edt, frustum, selfmask, trim
from .camera import Camera
from .overlap import beside
from .robot import ARM_BODIES, FLOOR_Z, Robot, RobotState
from .scene import Scene, VoxelOccupancy
from .trim import TrimSettings

SELF_FILTERS = ("image", "radius")
ROBOT_SHADOWS = ("extend", "all", "fixed", "off")
OUT_OF_VIEW = ("occupied", "free")


class BadFrame(ValueError):
    """The RGB-D frame cannot be used (wrong size or dtype, no valid depth, NaN camera)."""


@dataclass(frozen=True)
class PerceptionSettings:
    """Perception parameters (metres)."""

    voxel_size: float = 0.03
    min_range: float = 0.2
    max_range: float = 5.5
    pixel_stride: int = 1  # every pixel: at stride 2 a person's side seen at a grazing angle gave 1 reading a voxel, under min_points
    # workspace crop in the base frame: (min xyz, max xyz)
    # the crop must hold everything the arm can reach (collision.REACH_BOX): behind the robot too
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-1.41, -1.7, -0.95), (1.9, 1.3, 1.5))
    min_points: int = 2
    # Self-filter: "image" (render the robot, drop only pixels inside its silhouette and within the
    # depth band) or "radius" (the old 3-D margin around the robot's surface; a fallback).
    self_filter: str = "image"
    # radius filter's (and its carve's) fixed margin; both filters add self_filter_sigmas * sigma(z)
    self_filter_base: float = 0.03
    self_filter_sigmas: float = 2.5
    depth_noise_coeff: float = 0.0022  # sigma(z) = coeff * z^2 (RealSense D435-like)
    # image filter: fixed part of the depth band (calibration), silhouette dilation in full-resolution
    # pixels (mesh and calibration error), the render's resolution as a fraction 1/scale of the image,
    # and the cell of the vertex clustering that simplifies the robot's meshes for rendering (its error,
    # cell * sqrt(3), is added to the depth band)
    image_filter_base: float = 0.012
    image_filter_dilate_px: int = 2
    image_filter_scale: int = 1
    image_filter_mesh_cell: float = 0.004
    # Unknown space behind the robot's own body gets the shadow rule (image filter only; module doc,
    # rule 6): "extend" (behind the bodies that stay put during a plan: torso, pedestal, head, left arm;
    # behind the planned arm, surfaces seen beside it within robot_shadow_reach continue behind it),
    # "all" (behind every body, the planned arm too: it then hides its own way out), "fixed" (behind
    # the bodies that stay put only), "off".
    robot_shadow: str = "extend"
    robot_shadow_reach: float = 0.15
    arm_thickness: float = 0.15  # the most a ray can travel through one arm link (the arm's back, rule 6)
    robot_shadow_slab: float = 0.03  # an obstacle continued behind the arm lies behind its back within this
    shadow_depth: float = 0.32
    tall_cluster_height: float = 1.0
    # Behind a person-sized cluster: 1.25 m along each ray (a forearm held 0.6-1.1 m behind her own torso or
    # head, hard problems 84, 158, 236), but only within tall_shadow_reach of what is seen of her (the body
    # model: an arm reaches 0.75 m from a shoulder that lies up to 0.15 m inside the seen surface; the
    # hidden forearms of those problems lie 0.50-0.63 m from her nearest reading). Module doc, rule 5.
    tall_shadow_depth: float = 1.25
    tall_shadow_reach: float = 0.9
    # The floor is known (the robot stands on it): readings within floor_band of it
    # are floor, and the floor enters the scene as one slab instead of thousands of voxels.
    floor_z: float | None = FLOOR_Z
    floor_band: float = 0.04
    # Space outside the camera's view (outside the image, nearer than min_range, beyond max_range):
    # "occupied" (the default: unseen space, carved where the robot is; module doc rule 6b) or "free"
    # (what a frame that does not show it literally says; a person just out of view is then not there).
    out_of_view: str = "occupied"
    # Rule 6c: something the image border cuts continues out of view. Out-of-view space within
    # border_reach of a seen obstacle voxel holding a reading within border_px pixels of the image's edge
    # is unseen space, held up or not (an arm's length and a hand: a person's arm leaves the image).
    border_reach: float = 0.9
    border_px: int = 3
    # Things stand on something: hidden space under a seen surface is occupied down to the floor or to space
    # the frame shows free (rule 5b; a person seen from above hides her legs, far deeper than shadow_depth).
    support: bool = True
    # Rule 8: a seen surface voxel in full view keeps only the sub-cells at or behind its fitted surface.
    trim: TrimSettings = field(default_factory=TrimSettings)

    def __post_init__(self) -> None:
        if not (0.005 <= self.voxel_size <= 0.2):
            raise ValueError("voxel_size must be within [0.005, 0.2] m")
        if not (0 < self.min_range < self.max_range):
            raise ValueError("need 0 < min_range < max_range")
        if self.pixel_stride < 1:
            raise ValueError("pixel_stride must be >= 1")
        if self.self_filter not in SELF_FILTERS:
            raise ValueError(f"self_filter must be one of {SELF_FILTERS}, got {self.self_filter!r}")
        if self.out_of_view not in OUT_OF_VIEW:
            raise ValueError(f"out_of_view must be one of {OUT_OF_VIEW}, got {self.out_of_view!r}")
        if self.robot_shadow not in ROBOT_SHADOWS:
            raise ValueError(f"robot_shadow must be one of {ROBOT_SHADOWS}, got {self.robot_shadow!r}")
        if not (0.0 <= self.image_filter_base <= 0.2):
            raise ValueError("image_filter_base must be within [0, 0.2] m")
        if not (isinstance(self.image_filter_dilate_px, (int, np.integer)) and 0 <= self.image_filter_dilate_px <= 32):
            raise ValueError("image_filter_dilate_px must be an integer within [0, 32]")
        if not (isinstance(self.image_filter_scale, (int, np.integer)) and 1 <= self.image_filter_scale <= 8):
            raise ValueError("image_filter_scale must be an integer within [1, 8]")
        if not (0.0 < self.robot_shadow_reach <= 1.0):
            raise ValueError("robot_shadow_reach must be within (0, 1] m")
        if not (0.0 <= self.border_reach <= 2.0):
            raise ValueError("border_reach must be within [0, 2] m")
        if not (isinstance(self.border_px, (int, np.integer)) and 0 <= self.border_px <= 64):
            raise ValueError("border_px must be an integer within [0, 64]")
        if not (0.0 <= self.robot_shadow_slab <= self.robot_shadow_reach):
            raise ValueError("robot_shadow_slab must be within [0, robot_shadow_reach] m")
        if not (0.0 < self.arm_thickness <= 1.0):
            raise ValueError("arm_thickness must be within (0, 1] m")
        if not (0.0 <= self.image_filter_mesh_cell <= 0.02):
            raise ValueError("image_filter_mesh_cell must be within [0, 0.02] m")
        if not (isinstance(self.min_points, (int, np.integer)) and 1 <= self.min_points <= 1000):
            raise ValueError("min_points must be an integer within [1, 1000]")
        if not (0.0 <= self.tall_shadow_reach <= 3.0):
            raise ValueError("tall_shadow_reach must be within [0, 3] m")

    @property
    def image_band_base(self) -> float:
        """Fixed part of the image filter's depth band: image_filter_base + the render mesh's error."""
        return self.image_filter_base + self.image_filter_mesh_cell * np.sqrt(3.0)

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
    # (N,) bool: the hidden voxels with nothing seen near them (behind the static bodies, out of view); the
    # others are hidden behind something seen. None: all hidden voxels are of the second kind.
    assumed: np.ndarray | None = None

    def scene(self) -> Scene:
        return Scene((self.occupancy,), floor_z=self.floor_z)


def carve_state(result: PerceptionResult, robot: Robot, q, margin: float | None = None) -> PerceptionResult:
    """Free the hidden voxels that the arm at ``q`` itself would fill (the caller's goal, typically).

    A goal behind a person is in space the camera could not see, which perception
    treats as occupied. The caller asserts the goal pose is free, so the hidden
    voxels the arm (its links and gripper fingers) occupies there are released, and
    only those: voxels whose cube may reach the arm's surface (``margin`` defaults to
    the voxel's half-diagonal; the surface-sampling and lookup errors are added) or
    that lie inside one of its bodies. Seen surfaces are never carved, and the
    approach to the goal still has to pass through space that is seen to be free.
    ``q``: (7,) right-arm joints or a RobotState. Returns a new result;
    ``stats["voxels_goal_carved"]`` counts what was freed.
    """
    _, bodies = _robot_bodies(robot, q, what="goal")
    if result.hidden is None or not result.hidden.any():
        return result
    vs = result.occupancy.voxel_size
    centres = result.occupancy.centers
    idx = np.nonzero(result.hidden)[0]
    moving = [b for b in bodies if b.moving]
    if margin is None:  # as at the start (rule 7): exact behind what is seen, the voxel's half-diagonal elsewhere
        # any origin on the voxels' own lattice (column by column: numpy's min(0) over (N, 3) is 5x slower)
        lo = np.array([centres[:, a].min() for a in range(3)]) - vs / 2.0
        dims = np.floor((np.array([centres[:, a].max() for a in range(3)]) - lo) / vs).astype(np.int64) + 1
        assumed = result.assumed[idx] if result.assumed is not None else np.zeros(len(idx), bool)
        inside = np.zeros(len(idx), bool)
        inside[~assumed] = carve.release(moving, centres[idx[~assumed]], lo, vs, dims)
        inside[assumed] = _inside_volume(moving, centres[idx[assumed]], vs * np.sqrt(3.0) / 2.0)
    else:
        inside = _inside_volume(moving, centres[idx], float(margin))
    drop = idx[inside]
    if len(drop) == 0:
        return result
    keep = np.ones(len(centres), bool)
    keep[drop] = False
    return _keep_voxels(result, keep, voxels_goal_carved=int(len(drop)))


def _keep_voxels(result: PerceptionResult, keep: np.ndarray, **stats) -> PerceptionResult:
    """``result`` with only the voxels where ``keep`` (N,) is True (their sub-cells and hidden / assumed flags with
    them; ``voxels_shadow`` less the hidden ones dropped) and ``stats`` added to its stats."""
    cells = result.occupancy.cells
    occupancy = VoxelOccupancy(result.occupancy.centers[keep], result.occupancy.voxel_size,
                               cells=None if cells is None else cells[keep])
    hidden_dropped = 0 if result.hidden is None else int(np.count_nonzero(result.hidden[~keep]))
    return replace(result, occupancy=occupancy, stats=dict(result.stats, **stats),
                   hidden=None if result.hidden is None else result.hidden[keep],
                   assumed=None if result.assumed is None else result.assumed[keep],
                   voxels_shadow=result.voxels_shadow - hidden_dropped)


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """REP 118: uint16 -> millimetres; float -> metres. 0 and NaN mean no reading. Returns float32 metres, NaN = none."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise BadFrame(f"depth must be a 2-D image, got shape {d.shape}")
    if d.dtype not in (np.uint16, np.float32, np.float64):
        raise BadFrame(f"depth must be uint16 millimetres or float32 metres, got {d.dtype}")
    m = np.empty(d.shape, np.float32)
    _to_metres(d, np.float32(1000.0 if d.dtype == np.uint16 else 1.0), m)  # one pass (numpy's took four)
    return m


@njit(cache=True, nogil=True)
def _to_metres(d, per_metre, out):
    """out = float32(d) / per_metre where that is finite and > 0, NaN elsewhere (float32 arithmetic, as numpy's)."""
    for r in range(d.shape[0]):
        for c in range(d.shape[1]):
            m = np.float32(d[r, c]) / per_metre
            out[r, c] = m if (np.isfinite(m) and m > 0) else np.float32(np.nan)


def back_project(depth_m: np.ndarray, camera: Camera, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres -> (points (N, 3) in the base frame, z (N,) along the optical axis).

    Pixels with NaN are skipped. ``stride`` subsamples rows and columns.
    """
    _check_size(depth_m, camera)
    rays = _pixel_rays(camera.width, camera.height, camera.k.tobytes(), camera.pose.tobytes(), stride)
    z = depth_m[::stride, ::stride].reshape(-1)
    ok = np.isfinite(z)
    z = z[ok].astype(np.float64)
    return rays[ok] * z[:, None] + camera.pose[:3, 3], z


@njit(cache=True, nogil=True, error_model="numpy")
def _readings(z_all, rays, eye, lo, hi, min_range, max_range, floor_z, floor_band, sigmas, noise_coeff):
    """The kept readings of one frame in the base frame, in one pass: (pix (N,) their pixels' flat indices,
    z (N,) their depths, pts (N, 3), n_valid: how many finite readings are within range). Kept: finite, within
    [min_range, max_range], inside the workspace box [lo, hi) and above the floor's noise band (floor_z NaN: no
    floor). z_all: (P,) depths along the optical axis (NaN: none); rays: (P, 3) as ``_pixel_rays`` makes them.
    (Only kept readings are written: most of a frame is floor or beyond the workspace.)"""
    pix, z, pts = _reading_arrays(z_all.shape[0])
    n_valid = 0
    i = 0
    check_floor = np.isfinite(floor_z)
    for p in range(z_all.shape[0]):
        zp = np.float64(z_all[p])
        if not np.isfinite(zp):
            continue
        if not (min_range <= zp <= max_range):
            continue
        n_valid += 1
        x = rays[p, 0] * zp + eye[0]
        y = rays[p, 1] * zp + eye[1]
        h = rays[p, 2] * zp + eye[2]
        if not (lo[0] <= x < hi[0] and lo[1] <= y < hi[1] and lo[2] <= h < hi[2]):
            continue
        if check_floor and not h > floor_z + (floor_band + sigmas * (noise_coeff * (zp * zp))):
            continue
        pix[i] = p
        z[i] = zp
        pts[i, 0] = x
        pts[i, 1] = y
        pts[i, 2] = h
        i += 1
    return pix[:i], z[:i], pts[:i], n_valid


@njit(cache=True, nogil=True)
def _reading_arrays(n):
    """Empty (pixels (n,) int64, depths (n,), points (n, 3)) for n readings."""
    return np.empty(n, np.int64), np.empty(n), np.empty((n, 3))


@njit(cache=True, nogil=True)
def _kept_readings(pix, z, pts, is_robot, lo, vs, dims):
    """The kept readings (``_readings``') that are not the robot's, in one pass: (their pixels (M,), depths (M,),
    points (M, 3), voxels' flat indices (M,) (lattice origin lo, edge vs, dims cells; clipped to the last cell
    each way), how many kept readings the self-filter took). is_robot: (P,) per pixel."""
    out_pix, out_z, out_pts = _reading_arrays(pix.shape[0])
    key = np.empty(pix.shape[0], np.int64)
    j = 0
    for i in range(pix.shape[0]):
        if is_robot[pix[i]]:
            continue
        out_pix[j] = pix[i]
        out_z[j] = z[i]
        f = 0
        for a in range(3):
            out_pts[j, a] = pts[i, a]
            f = f * dims[a] + min(int(np.floor((pts[i, a] - lo[a]) / vs)), dims[a] - 1)
        key[j] = f
        j += 1
    return out_pix[:j], out_z[:j], out_pts[:j], key[:j], pix.shape[0] - j


def _check_size(depth_m: np.ndarray, camera: Camera) -> None:
    if depth_m.shape != (camera.height, camera.width):
        raise BadFrame(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but the camera is {camera.width}x{camera.height}")


@functools.lru_cache(maxsize=8)
def _pixel_rays(width: int, height: int, k_bytes: bytes, pose_bytes: bytes, stride: int) -> np.ndarray:
    """Base-frame direction of each (strided) pixel scaled so its optical-axis component is 1: (N, 3)."""
    k = np.frombuffer(k_bytes).reshape(3, 3)
    pose = np.frombuffer(pose_bytes).reshape(4, 4)
    rays = np.empty((len(range(0, height, stride)) * len(range(0, width, stride)), 3))
    _rays(k, pose, width, height, stride, rays)  # compiled: the numpy form took 5-80 ms for every new camera
    rays.setflags(write=False)
    return rays


@njit(cache=True, nogil=True)
def _rays(k, pose, width, height, stride, out):
    """out[n] = R @ (x, y, 1) for the n-th strided pixel centre, (x, y) its normalised image coordinates."""
    n = 0
    for v in range(0, height, stride):
        y = (v + 0.5 - k[1, 2]) / k[1, 1]
        for u in range(0, width, stride):
            x = (u + 0.5 - k[0, 2]) / k[0, 0]
            for a in range(3):
                out[n, a] = x * pose[a, 0] + y * pose[a, 1] + pose[a, 2]
            n += 1


# ----------------------------------------------------------------------------- the robot's bodies


@dataclass(frozen=True, eq=False)
class _Body:
    robot: Robot = field(repr=False)
    key: str  # the mesh's name in the robot model (a finger's envelope has its own)
    mesh: trimesh.Trimesh = field(repr=False)  # in the body's own frame
    pose: np.ndarray = field(repr=False)  # body frame -> base frame at the start state
    moving: bool  # moves with the planned (right) arm


def release_start(result: PerceptionResult, robot: Robot, q) -> PerceptionResult:
    """The occupancy less every voxel, seen or hidden, whose cube may reach the moving arm at ``q`` (the start).

    The robot is where its start state says, so what perception puts there is noise or the robot itself (a
    table's 1 cm cells and its noise band under a gripper 1-2 cm above it): a start in contact with the voxels
    is a perception artefact, not a collision. This scene is only for the first short motion away from the start
    (``service.escape``); everything after it is checked against the whole occupancy. ``q``: a RobotState or
    (7,) right-arm joints. ``stats["voxels_start_released"]`` counts what was freed.
    """
    _, bodies = _robot_bodies(robot, q)
    vs = result.occupancy.voxel_size
    drop = _inside_volume([b for b in bodies if b.moving], result.occupancy.centers, vs * np.sqrt(3.0) / 2.0)
    if not drop.any():
        return result
    return _keep_voxels(result, ~drop, voxels_start_released=int(np.count_nonzero(drop)))


def _robot_bodies(robot: Robot, q, what: str = "q_start") -> tuple[np.ndarray, list[_Body]]:
    """The one place that reads the robot model: (right arm (7,), every body at state ``q``).

    ``q``: a RobotState (left arm, head pan and grippers as given) or (7,) right-arm
    joints (the rest at RobotState's defaults). Raises InvalidRobotState / JointLimitError.
    """
    if isinstance(q, RobotState):
        arm = robot.validate(q.arm, what=what)
        state = q
    else:
        arm = robot.validate(q, what=what)
        state = RobotState.default(arm)
    moving = set(ARM_BODIES)
    bodies = []
    for name, pose in robot.body_poses(state).items():
        key = robot.mesh_key(name, state)
        bodies.append(_Body(robot, key, robot.body_meshes[key], np.asarray(pose, np.float64), name in moving))
    return arm, bodies


def _cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float) -> np.ndarray:
    """Vertex clustering: vertices snapped to the mean of their ``cell`` grid cell, collapsed faces dropped.
    Returns the triangles (T, 3, 3). Every vertex moves by at most cell * sqrt(3)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if cell <= 0:
        return v[f]
    _, inv, cnt = np.unique(np.floor(v / cell).astype(np.int64), axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    rep = np.zeros((len(cnt), 3))
    np.add.at(rep, inv, v)
    rep /= cnt[:, None]
    ff = inv[f]
    ff = ff[(ff[:, 0] != ff[:, 1]) & (ff[:, 1] != ff[:, 2]) & (ff[:, 0] != ff[:, 2])]
    ff = np.unique(np.sort(ff, axis=1), axis=0)
    return rep[ff]


@functools.lru_cache(maxsize=16)
def _raster(robot: Robot, static_keys: tuple[str, ...], moving_keys: tuple[str, ...],
            cell: float) -> selfmask.RobotRaster:
    """The robot's bodies for the z-buffer: meshes simplified by vertex clustering, in their own frames."""
    def tris(key):
        m = robot.body_meshes[key]
        return _cluster_vertices(m.vertices, m.faces, cell)
    raster = selfmask.RobotRaster([tris(k) for k in static_keys], [tris(k) for k in moving_keys])
    _RASTERS.add(raster)
    return raster


_RASTERS: "weakref.WeakSet[selfmask.RobotRaster]" = weakref.WeakSet()


def render_robot(robot: Robot, q, camera: Camera, settings: "PerceptionSettings" = None) -> selfmask.RobotImage:
    """The whole robot at state ``q`` rendered into ``camera`` as perception's image filter sees it
    (``.near`` / ``.far``: (H/s, W/s) float32 depth of the nearest / farthest robot surface, inf = none)."""
    settings = settings or PerceptionSettings()
    _, bodies = _robot_bodies(robot, q)
    return _render_bodies(robot, bodies, camera, settings)


def _render_bodies(robot: Robot, bodies: list[_Body], camera: Camera, settings) -> selfmask.RobotImage:
    static = [b for b in bodies if not b.moving]
    moving = [b for b in bodies if b.moving]
    raster = _raster(robot, tuple(b.key for b in static), tuple(b.key for b in moving),
                     float(settings.image_filter_mesh_cell))
    sp = np.stack([b.pose for b in static]) if static else np.zeros((0, 4, 4))
    mp = np.stack([b.pose for b in moving]) if moving else np.zeros((0, 4, 4))
    return raster.render(sp, mp, camera, settings.image_filter_scale)


def clear_render_cache() -> None:
    """Forget the cached images of the static bodies (benchmarks time the uncached render with it)."""
    for raster in list(_RASTERS):
        raster.clear_cache()


# Surface samples of a body: every triangle sampled on a barycentric grid of step <= SAMPLE_EDGE,
# then thinned to one sample per SAMPLE_CELL cube. Any surface point is within SAMPLE_ERR of a sample.
SAMPLE_EDGE = 0.015
SAMPLE_CELL = 0.005
SAMPLE_ERR = SAMPLE_EDGE / np.sqrt(3.0) + SAMPLE_CELL * np.sqrt(3.0)
# Body-frame lookup grid of "within a margin of the body, or inside it" (see _volume_grid).
VOLUME_CELL = 0.015


def _surface_samples(mesh: trimesh.Trimesh) -> np.ndarray:
    tri = np.asarray(mesh.triangles, np.float64)
    if len(tri) == 0:
        return np.zeros((0, 3))
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    n = np.maximum(1, np.ceil(edges / SAMPLE_EDGE)).astype(np.int64)
    out = []
    for k in np.unique(n):
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        sel = (i + j) <= k
        w = np.stack([i[sel], j[sel], k - i[sel] - j[sel]], axis=1) / k  # (P, 3) barycentric
        t = tri[n == k]
        out.append(np.einsum("pc,tcx->tpx", w, t).reshape(-1, 3))
    pts = np.concatenate(out)
    _, first = np.unique(np.floor(pts / SAMPLE_CELL).astype(np.int64), axis=0, return_index=True)
    return pts[np.sort(first)]


@functools.lru_cache(maxsize=64)
def _body_tree(robot: Robot, key: str) -> tuple[cKDTree, np.ndarray, np.ndarray]:
    """KD-tree of a body's surface samples in its own frame, and their bounding box (lo, hi)."""
    pts = _surface_samples(robot.body_meshes[key])
    return cKDTree(pts), pts.min(0), pts.max(0)


@functools.lru_cache(maxsize=128)
def _volume_grid(robot: Robot, key: str, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,), grid (nx, ny, nz) bool) in the body's frame: True for a cell of edge VOLUME_CELL
    that may hold a point within ``margin`` of the body's surface, or that is enclosed by such cells
    (the body's inside). Conservative: a point within ``margin`` of the surface always looks up True."""
    tree, lo, hi = _body_tree(robot, key)
    half = VOLUME_CELL * np.sqrt(3.0) / 2.0
    thr = margin + half + SAMPLE_ERR
    origin = lo - thr - VOLUME_CELL
    dims = np.ceil((hi + thr + VOLUME_CELL - origin) / VOLUME_CELL).astype(np.int64)
    ii = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), axis=-1).reshape(-1, 3)
    d, _ = tree.query(origin + (ii + 0.5) * VOLUME_CELL, distance_upper_bound=thr)
    near = (d <= thr).reshape(tuple(dims))
    grid = ndimage.binary_fill_holes(near)
    grid.setflags(write=False)
    return origin, grid


def _inside_volume(bodies: list[_Body], pts: np.ndarray, margin: float) -> np.ndarray:
    """(N,) True where a base-frame point may lie within ``margin`` of some body's surface, or inside it."""
    out = np.zeros(len(pts), np.bool_)
    if len(pts) == 0 or not bodies:
        return out
    _volume_lookup(np.ascontiguousarray(pts, np.float64), *_volume_args(bodies, margin), out)
    return out


def _carve_volume(bodies: list[_Body], mask: np.ndarray, lo: np.ndarray, vs: float, margin: float,
                  static_memo: dict | None = None) -> int:
    """Clear the cells of ``mask`` (nx, ny, nz) whose centres ``_inside_volume`` puts within ``margin`` of a body
    (the same verdicts, cell by cell); returns how many were cleared. ``static_memo``: the memo of the static
    bodies' cached image (``RobotImage.static_memo``, given when it was a cache hit: the same static poses as an
    earlier request): their cells are kept there, and only the moving bodies are looked up."""
    lo = np.asarray(lo, np.float64)
    static = [b for b in bodies if not b.moving]
    n = 0
    if static and static_memo is not None:
        key = ("static_volume", lo.tobytes(), float(vs), mask.shape, float(margin))
        cells = static_memo.get(key)
        if cells is None:
            every = np.ones(mask.shape, np.bool_)
            _volume_carve(every, lo, float(vs), *_volume_args(static, margin))
            cells = np.flatnonzero(~every)
            cells.setflags(write=False)
            static_memo[key] = cells
        flat = mask.reshape(-1)
        n += int(np.count_nonzero(flat[cells]))
        flat[cells] = False
        bodies = [b for b in bodies if b.moving]
    if bodies:
        n += int(_volume_carve(mask, lo, float(vs), *_volume_args(bodies, margin)))
    return n


def _volume_args(bodies: list[_Body], margin: float) -> tuple:
    """(rot (B, 3, 3), trans (B, 3), origins, meta, flat, cell): the bodies' poses and packed volume grids."""
    flat, meta, origins = _volume_pack(bodies[0].robot, tuple(b.key for b in bodies), float(margin))
    poses = np.stack([b.pose for b in bodies])
    return (np.ascontiguousarray(poses[:, :3, :3]), np.ascontiguousarray(poses[:, :3, 3]), origins, meta, flat,
            VOLUME_CELL)


@functools.lru_cache(maxsize=16)
def _volume_pack(robot: Robot, keys: tuple[str, ...], margin: float):
    """The bodies' volume grids (``_volume_grid``) packed for ``_volume_lookup``: (flat uint8, meta (B, 4)
    int64: offset, nx, ny, nz; origins (B, 3))."""
    grids = [_volume_grid(robot, k, margin) for k in keys]
    sizes = [g.size for _, g in grids]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    meta = np.array([[o, *g.shape] for o, (_, g) in zip(offsets, grids)], np.int64)
    flat = np.concatenate([g.reshape(-1) for _, g in grids]).astype(np.uint8)
    origins = np.stack([o for o, _ in grids]).astype(np.float64)
    return flat, meta, origins


@njit(cache=True, nogil=True, error_model="numpy")
def _volume_lookup(pts, rot, trans, origins, meta, flat, cell, out):
    """out[i] = some body's grid holds True at point i (moved into the body's frame: R^T (p - t)). A point
    outside the base-frame box around a body's grid box is outside its grid: only the others are moved."""
    box = _volume_boxes(rot, trans, origins, meta, cell)
    for i in range(pts.shape[0]):
        if _in_volume(pts[i, 0], pts[i, 1], pts[i, 2], box, rot, trans, origins, meta, flat, cell):
            out[i] = True


@njit(cache=True, nogil=True, error_model="numpy")
def _volume_carve(mask, lo, vs, rot, trans, origins, meta, flat, cell):
    """``_volume_lookup`` on the centres lo + (i + 0.5) vs of the True cells of ``mask`` (nx, ny, nz), which it
    clears where a body's grid holds True; returns how many. Only the cells in the bodies' base-frame box are
    visited (the point array of every cell, most of them far from the robot, is never built)."""
    box = _volume_boxes(rot, trans, origins, meta, cell)
    nb = rot.shape[0]
    nx, ny, nz = mask.shape
    span = np.empty((3, 2), np.int64)
    for a in range(3):
        span[a, 0] = max(int(np.floor((box[nb, 0, a] - lo[a]) / vs - 0.5)) - 1, 0)
        span[a, 1] = min(int(np.ceil((box[nb, 1, a] - lo[a]) / vs - 0.5)) + 2, mask.shape[a])
    n = 0
    for i in range(span[0, 0], span[0, 1]):
        x = lo[0] + (i + 0.5) * vs
        for j in range(span[1, 0], span[1, 1]):
            y = lo[1] + (j + 0.5) * vs
            for k in range(span[2, 0], span[2, 1]):
                if mask[i, j, k] and _in_volume(x, y, lo[2] + (k + 0.5) * vs, box, rot, trans, origins, meta, flat,
                                                cell):
                    mask[i, j, k] = False
                    n += 1
    return n


@njit(cache=True, nogil=True, error_model="numpy")
def _volume_boxes(rot, trans, origins, meta, cell):
    """(B + 1, 2, 3): per body, then all of them, the (min, max) base-frame box around its volume grid."""
    nb = rot.shape[0]
    box = np.empty((nb + 1, 2, 3))
    box[nb, 0, :] = np.inf
    box[nb, 1, :] = -np.inf
    for b in range(nb):
        box[b, 0, :] = np.inf
        box[b, 1, :] = -np.inf
        for corner in range(8):
            c = np.empty(3)
            for a in range(3):
                c[a] = origins[b, a] + (meta[b, 1 + a] * cell if (corner >> a) & 1 else 0.0)
            for a in range(3):
                w = rot[b, a, 0] * c[0] + rot[b, a, 1] * c[1] + rot[b, a, 2] * c[2] + trans[b, a]
                box[b, 0, a] = min(box[b, 0, a], w - 1e-9)
                box[b, 1, a] = max(box[b, 1, a], w + 1e-9)
        for a in range(3):
            box[nb, 0, a] = min(box[nb, 0, a], box[b, 0, a])
            box[nb, 1, a] = max(box[nb, 1, a], box[b, 1, a])
    return box


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _in_volume(px, py, pz, box, rot, trans, origins, meta, flat, cell):
    """Does some body's volume grid hold True at base-frame point (px, py, pz)?"""
    nb = rot.shape[0]
    if not (box[nb, 0, 0] <= px <= box[nb, 1, 0] and box[nb, 0, 1] <= py <= box[nb, 1, 1]
            and box[nb, 0, 2] <= pz <= box[nb, 1, 2]):
        return False
    for b in range(nb):
        if not (box[b, 0, 0] <= px <= box[b, 1, 0] and box[b, 0, 1] <= py <= box[b, 1, 1]
                and box[b, 0, 2] <= pz <= box[b, 1, 2]):
            continue
        dx = px - trans[b, 0]
        dy = py - trans[b, 1]
        dz = pz - trans[b, 2]
        x = rot[b, 0, 0] * dx + rot[b, 1, 0] * dy + rot[b, 2, 0] * dz
        y = rot[b, 0, 1] * dx + rot[b, 1, 1] * dy + rot[b, 2, 1] * dz
        z = rot[b, 0, 2] * dx + rot[b, 1, 2] * dy + rot[b, 2, 2] * dz
        ix = int(np.floor((x - origins[b, 0]) / cell))
        iy = int(np.floor((y - origins[b, 1]) / cell))
        iz = int(np.floor((z - origins[b, 2]) / cell))
        if ix < 0 or iy < 0 or iz < 0 or ix >= meta[b, 1] or iy >= meta[b, 2] or iz >= meta[b, 3]:
            continue
        if flat[meta[b, 0] + (ix * meta[b, 2] + iy) * meta[b, 3] + iz]:
            return True
    return False


def _distance_to_bodies(bodies: list[_Body], pts: np.ndarray, bound: float) -> np.ndarray:
    """(N,) distance from base-frame points to the nearest surface sample of any body (inf beyond ``bound``)."""
    out = np.full(len(pts), np.inf)
    if len(pts) == 0:
        return out
    for b in bodies:
        tree, lo, hi = _body_tree(b.robot, b.key)
        r, t = b.pose[:3, :3], b.pose[:3, 3]
        local = (pts - t) @ r
        inside = np.all((local >= lo - bound) & (local <= hi + bound), axis=1)
        if inside.any():
            d, _ = tree.query(local[inside], distance_upper_bound=bound)
            out[inside] = np.minimum(out[inside], d)
    return out
# ----------------------------------------------------------------------------- perception


def perceive(
    depth: np.ndarray,
    camera: Camera,
    robot: Robot,
    q_start,
    settings: PerceptionSettings = PerceptionSettings(),
    pool: Executor | None = None,
    free_states: tuple = (),
) -> PerceptionResult:
    """One depth frame -> conservative occupancy in the base frame.

    depth: (H, W) uint16 mm or float32 m; camera: intrinsics + pose; q_start: the robot's
    state when the frame was taken (for the self-filter): a RobotState, or (7,) right-arm
    radians with the model's defaults for the left arm, head and grippers.
    ``stats``: self_filter, seconds_image_filter (render + pixel test), static_cache_hit,
    pixels_silhouette, voxels_robot_shadow (voxels hidden by the robot itself, before the carve),
    voxels_carved. ``pool``: an executor that trims the seen voxels (rule 8) while this thread works out the
    hidden space (they need only the readings); None: one after the other. The result is the same.
    With the image filter the pool also renders the robot while this thread reads the depth, then works out
    the static bodies' shadow, the planned arm's carve cells and a person's deep shadow (docs/architecture.md:
    what runs beside what); ``seconds_image_filter`` is then the wait for the render and the pixel test.
    ``free_states``: states the caller asserts free (the goal): the hidden voxels their planned arm fills are
    carved too, by carve_state's rules (the same voxels as ``carve_state`` on the result, state by state;
    ``stats["voxels_goal_carved"]`` counts them), without building the occupancy twice.
    """
    t0 = time.perf_counter()
    _, bodies = _robot_bodies(robot, q_start)
    # only the planned arm carves at a free state, as in carve_state (the rest stays as at the start)
    free_bodies = [[b for b in _robot_bodies(robot, q, what="goal")[1] if b.moving] for q in free_states]
    lo = np.asarray(settings.workspace[0], float)
    hi = np.asarray(settings.workspace[1], float)
    vs = settings.voxel_size
    dims = np.ceil((hi - lo) / vs).astype(np.int64)
    image_filter = settings.self_filter == "image"
    stride = settings.pixel_stride
    rays = _pixel_rays(camera.width, camera.height, camera.k.tobytes(), camera.pose.tobytes(), stride)
    eye = camera.pose[:3, 3]
    rendering = carving = fixing = None
    if image_filter and pool is not None:
        # None of these needs the depth, and they are wanted in this order: the render (after the readings),
        # the static bodies' shadow (kept with their image: worked out only for a new camera or static pose),
        # the planned arm's carve cells (near the end; all its bodies': which of them the hidden space needs is
        # known only then; the static bodies' cells, cached per pose, are looked up here)
        rendering = pool.submit(_render_bodies, robot, bodies, camera, settings)
        if settings.robot_shadow != "off":
            fixing = pool.submit(_fixed_shadow_of, rendering, camera, rays, eye, settings, lo, vs, dims)
        carving = pool.submit(carve.robot_cells, [b for b in bodies if b.moving], lo, vs, dims)
    depth_m = depth_to_metres(depth)
    _check_size(depth_m, camera)
    z_grid = depth_m[::stride, ::stride]
    z_all = z_grid.reshape(-1)  # float32: the kernels widen each reading (a float64 copy cost ~0.4 ms)
    total = len(z_all)
    floor_z = np.nan if settings.floor_z is None else float(settings.floor_z)
    pix, z, pts, n_valid = _readings(z_all, rays, eye, lo, hi, settings.min_range, settings.max_range, floor_z,
                                           settings.floor_band, settings.self_filter_sigmas, settings.depth_noise_coeff)
    if n_valid == 0:
        raise BadFrame("the depth image has no valid reading within range")

    stats: dict = {"self_filter": settings.self_filter}
    early: list[dict] = [{} for _ in free_bodies]  # the goal's carve cells worked out while the render runs
    if rendering is not None:
        for fb, got in zip(free_bodies, early):
            got.update(carve.early_cells(fb, lo, vs, dims, lambda: not rendering.done()))
    if image_filter:
        t = time.perf_counter()
        img = rendering.result() if rendering is not None else _render_bodies(robot, bodies, camera, settings)
        is_robot, own, zsurf = selfmask.classify(
            img.near, img.far, settings.image_filter_scale, settings.image_filter_dilate_px, z_grid, stride,
            settings.image_band_base, settings.self_filter_sigmas, settings.depth_noise_coeff)
        stats["seconds_image_filter"] = time.perf_counter() - t
        stats["static_cache_hit"] = bool(img.static_cached)
        stats["pixels_silhouette"] = int(np.count_nonzero(own))
        # the static bodies' nearest depth at each strided pixel (shadows behind them; where the arm is in front)
        zstatic = _static_depth(img, camera, stride, settings.image_filter_scale)
        kept_pix, z, pts, key, n_self = _kept_readings(pix, z, pts, is_robot, lo, float(vs), dims)
        border_key = key
    else:
        kept_pix = pix
        idx = np.minimum(np.floor((pts - lo) / vs).astype(np.int64), dims - 1)
        key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
        border_key = key  # before the filter: a robot reading at the border only adds reach (conservative)
        key, n_self = _radius_filter(bodies, pts, z, key, lo, dims, camera, settings)

    kept_row, kept_col = np.divmod(kept_pix, -(-camera.width // stride))  # in the strided pixel grid
    surface = _surface(key, settings.min_points, dims)
    seen_idx = frustum.lattice(surface)
    clusters = _clusters(surface, seen_idx, lo, vs, settings)
    person_rays = None
    if clusters is not None and clusters.is_tall.any():
        # A person's deep shadow needs only what is seen (its pixel rays from every second pixel each way, as
        # pixel rays closer than a voxel; pts, border_key and kept_pix are the kept readings in both
        # self-filter branches): its pixel rays on the pool first, they are wanted before the trim; her voxels'
        # rays and the cut to her reach on this thread (below), which would otherwise wait for them
        every = (kept_col % 2 == 0) & (kept_row % 2 == 0) if stride == 1 else np.ones(len(kept_pix), bool)
        person_rays = beside(pool, _person_rays, clusters, surface.shape, lo, vs, eye, settings, pts[every],
                             border_key[every])
    trimmed = None
    if settings.trim.enabled and settings.self_filter == "image" and len(seen_idx):
        # Rule 8 needs only the readings and the robot's pixels: started now, on the pool when there is one
        arm_px = None
        if stride == 1:
            arm_px = _arm_pixels(is_robot, z_all, zsurf, zstatic).reshape(camera.height, camera.width)
        trim_args = (seen_idx, pts, key, dims, depth_m, camera, settings, arm_px)
        trimmed = beside(pool, _trim, *trim_args)
    robot_fixed = robot_seen = None  # space hidden by the robot: behind the static bodies; continued obstacles
    if settings.self_filter == "image" and settings.robot_shadow != "off":
        # Only readings that make an obstacle (their voxel passes min_points, like any surface) are continued
        # behind the arm: a stray robot reading beside the silhouette must not cast a shadow along it.
        evidence = surface.reshape(-1)[key]
        obstacle_z = np.full(total, np.inf)
        obstacle_z[kept_pix[evidence]] = z[evidence]
        seen_starts = _robot_shadow_starts(img, is_robot, own, zsurf, zstatic, obstacle_z, rays, eye, camera, settings)
        robot_seen = _segments_grid(seen_starts, eye, settings.shadow_depth, lo, vs, dims)
        robot_fixed = (fixing.result() if fixing is not None
                       else _fixed_shadow(img, zstatic, rays, eye, settings, lo, vs, dims))
        stats["voxels_robot_shadow"] = int(np.count_nonzero(robot_seen if robot_fixed is None else robot_fixed | robot_seen))
    n_surface = int(np.count_nonzero(surface))
    # What needs only the seen surface comes before the shadows, which may wait for a person's deep shadow
    below = cut_reach = None
    if settings.support and n_surface:
        # Rule 5b: hidden space under what is seen is occupied down to the floor (module doc).
        below = frustum.hidden_below(surface, depth_m, camera, stride, lo, vs, (clusters.b0, clusters.b1))
        below &= ~surface
    if settings.out_of_view == "occupied":
        outside = frustum.outside_view(camera, settings.min_range, settings.max_range, lo, vs, dims)
        if settings.border_reach > 0 and n_surface:
            # Rule 6c: what the image's border cuts continues out of view (a person's arm leaving the image)
            cut = _cut_by_border(kept_row * stride, kept_col * stride, border_key, surface, camera, stride,
                                 settings.border_px)
            stats["voxels_cut_by_border"] = int(np.count_nonzero(cut))
            if cut.any():
                cut_reach = outside & frustum.within(cut, settings.border_reach, vs)
    # Hidden space comes in two kinds (module doc, rule 7): behind something seen (an obstacle's shadow, an
    # obstacle continued behind the arm) and with nothing seen near it (behind the static bodies, out of view).
    if n_surface or (robot_seen is not None and robot_seen.any()):
        person_shadow = None
        if person_rays is not None:  # the deep shadow along her voxels' rays and her pixels', cut to her reach
            deep = _person_march(clusters, surface.shape, lo, vs, eye, settings)
            rays, box, near = person_rays.result()
            deep |= rays
            person_shadow = np.zeros_like(deep)
            person_shadow[box] = deep[box] & near
        behind_seen = _shadow(surface, clusters, robot_seen, lo, vs, eye, settings, person_shadow)
    else:
        behind_seen = np.zeros_like(surface)
    behind_seen &= ~surface
    if below is not None:
        stats["voxels_below"] = int(np.count_nonzero(below & ~behind_seen))
        behind_seen |= below
    unseen = robot_fixed.copy() if robot_fixed is not None else np.zeros_like(surface)
    if settings.out_of_view == "occupied":
        # Rule 6b: space the camera cannot see at all is unseen space too (module doc).
        held = frustum.supported(outside, surface | behind_seen | unseen)
        if cut_reach is not None:
            held |= cut_reach
        stats["voxels_out_of_view"] = int(np.count_nonzero(held))
        unseen |= held
    unseen &= ~(surface | behind_seen)
    # The robot itself fills part of the hidden space at the start state, so no obstacle can be there:
    # carve those hidden voxels. Seen surface voxels stay: their points already passed the self-filter.
    n_carved = n_free_carved = 0
    if image_filter:
        # on the grid, before the voxels become points: carve.release's verdict without the round trip
        if carving is not None:
            start_filled = carving.result() | carve.robot_cells([b for b in bodies if not b.moving], lo, vs, dims)
        else:
            start_filled = carve.robot_cells(bodies, lo, vs, dims, behind_seen) if behind_seen.any() else None
        if start_filled is not None:
            start_filled &= behind_seen
            n_carved = int(np.count_nonzero(start_filled))
            behind_seen &= ~start_filled
        for fb, got in zip(free_bodies, early):  # what the start's carve left hidden (carve_state on the result)
            if behind_seen.any():
                filled = carve.robot_cells(fb, lo, vs, dims, behind_seen, pool, got)  # the pool may have finished
                filled &= behind_seen
                n_free_carved += int(np.count_nonzero(filled))
                behind_seen &= ~filled
        # the unseen voxels near the robot, on the grid too
        margin = vs * np.sqrt(3.0) / 2.0
        n_carved += _carve_volume(bodies, unseen, lo, vs, margin, img.static_memo if img.static_cached else None)
        for fb in free_bodies:  # what the start left (carve_state on the result)
            n_free_carved += _carve_volume(fb, unseen, lo, vs, margin)
    hidden = _centres(behind_seen, lo, float(vs))
    assumed = _centres(unseen, lo, float(vs))
    if not image_filter and (len(hidden) or len(assumed)):  # the radius filter's own rule, on points
        both = np.concatenate([hidden, assumed])
        zc = (both - eye) @ camera.pose[:3, 2]
        margin = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(zc) + SAMPLE_ERR
        released = _distance_to_bodies(bodies, both, float(margin.max())) <= margin
        inside, inside_assumed = released[:len(hidden)], released[len(hidden):]
        n_carved += int(np.count_nonzero(inside)) + int(np.count_nonzero(inside_assumed))
        hidden, assumed = hidden[~inside], assumed[~inside_assumed]
    stats["voxels_carved"] = n_carved
    seen = lo + (seen_idx + 0.5) * vs
    cells = None
    if trimmed is not None:
        # Rule 8: a seen voxel that nothing hides keeps only what is at or behind its surface.
        cells = trimmed.result()
        stats["voxels_trimmed"] = int(np.count_nonzero(cells != trim.FULL_CELL))
        noise = cells == 0  # wholly in front of the surface: its noise (service.trim)
        stats["voxels_surface_noise"] = int(np.count_nonzero(noise))
        if noise.any():
            seen, cells = seen[~noise], cells[~noise]
    centres = np.concatenate([seen, hidden, assumed])
    if cells is not None:
        cells = np.concatenate([cells, np.full(len(hidden) + len(assumed), trim.FULL_CELL, np.uint32)])
    occ = VoxelOccupancy(centres, vs, cells=cells)
    if free_states and image_filter:
        stats["voxels_goal_carved"] = n_free_carved
    result = PerceptionResult(
        hidden=np.concatenate([np.zeros(len(seen), bool), np.ones(len(hidden) + len(assumed), bool)]),
        assumed=np.concatenate([np.zeros(len(seen) + len(hidden), bool), np.ones(len(assumed), bool)]),
        floor_z=settings.floor_z,
        occupancy=occ,
        points_total=total,
        points_valid=n_valid,
        points_self=n_self,
        voxels_surface=n_surface,
        voxels_shadow=len(hidden) + len(assumed),
        seconds=0.0,
        stats=stats,
    )
    if not image_filter:  # the radius filter's hidden voxels are points already: carve_state's own rule
        for q in free_states:
            result = carve_state(result, robot, q)
    return replace(result, seconds=time.perf_counter() - t0)


def _cut_by_border(row: np.ndarray, col: np.ndarray, key: np.ndarray, surface: np.ndarray, camera: Camera,
                   stride: int, border_px: int) -> np.ndarray:
    """(nx, ny, nz) bool: the seen obstacle voxels (``surface``) holding a kept reading within ``border_px``
    full-resolution pixels of the image's edge. row, col: (n,) full-resolution pixels of the kept readings
    (sampled every ``stride``); key: (n,) their voxels' flat indices."""
    edge = ((col < border_px) | (row < border_px) | (col >= camera.width - border_px - stride + 1)
            | (row >= camera.height - border_px - stride + 1))
    cut = np.zeros(surface.size, np.bool_)
    cut[key[edge]] = True
    cut &= surface.reshape(-1)
    return cut.reshape(surface.shape)


def _segments_grid(starts: np.ndarray, eye: np.ndarray, length: float, lo: np.ndarray, vs: float,
                   dims: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) bool: the voxels that segments from starts (N, 3) ``length`` away from the eye pass."""
    out = np.zeros(tuple(dims), np.bool_)
    if len(starts):
        unit = starts - eye
        unit /= np.linalg.norm(unit, axis=1, keepdims=True)
        _mark_segments(np.ascontiguousarray(starts), np.ascontiguousarray(starts + unit * length), lo, float(vs),
                       dims, out)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _mark_segments(starts, ends, lo, vs, dims, out):
    """Mark in ``out`` (nx, ny, nz) every voxel (edge vs, grid origin lo) that a segment starts[i] ->
    ends[i] passes through (3-D DDA, Amanatides & Woo); parts outside the grid are skipped."""
    p = np.empty(3)
    d = np.empty(3)
    cell = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    tmax = np.empty(3)
    tdelta = np.empty(3)
    for n in range(starts.shape[0]):
        for a in range(3):
            p[a] = (starts[n, a] - lo[a]) / vs
            d[a] = (ends[n, a] - lo[a]) / vs - p[a]
        # clip the segment (parameter t in [0, 1]) to the grid box [0, dims]
        t0 = 0.0
        t1 = 1.0
        for a in range(3):
            if d[a] == 0.0:
                if p[a] < 0.0 or p[a] >= dims[a]:
                    t1 = -1.0
            else:
                ta = (0.0 - p[a]) / d[a]
                tb = (dims[a] - p[a]) / d[a]
                if ta > tb:
                    ta, tb = tb, ta
                t0 = max(t0, ta)
                t1 = min(t1, tb)
        if t0 > t1:
            continue
        for a in range(3):
            x = p[a] + d[a] * t0
            c = int(np.floor(x))
            c = min(max(c, 0), dims[a] - 1)
            cell[a] = c
            if d[a] > 0.0:
                step[a] = 1
                tmax[a] = t0 + (c + 1 - x) / d[a]
                tdelta[a] = 1.0 / d[a]
            elif d[a] < 0.0:
                step[a] = -1
                tmax[a] = t0 + (c - x) / d[a]
                tdelta[a] = -1.0 / d[a]
            else:
                step[a] = 0
                tmax[a] = np.inf
                tdelta[a] = np.inf
        # the walk in scalars (registers): the axis whose next boundary is nearest steps, ties to the lowest axis
        cx, cy, cz = cell[0], cell[1], cell[2]
        mx, my, mz = tmax[0], tmax[1], tmax[2]
        nx, ny, nz = dims[0], dims[1], dims[2]
        while True:
            out[cx, cy, cz] = True
            if my < mx and my <= mz:  # axis 1 (axis 2 only when strictly nearer than axis 1)
                if my > t1:
                    break
                cy += step[1]
                if cy < 0 or cy >= ny:
                    break
                my += tdelta[1]
            elif mz < mx and mz < my:
                if mz > t1:
                    break
                cz += step[2]
                if cz < 0 or cz >= nz:
                    break
                mz += tdelta[2]
            else:
                if mx > t1:
                    break
                cx += step[0]
                if cx < 0 or cx >= nx:
                    break
                mx += tdelta[0]


def _at_pixels(rendered: np.ndarray | None, camera: Camera, stride: int, scale: int) -> np.ndarray:
    """A rendered robot depth image (H/scale, W/scale), or None (inf everywhere), at the strided pixels: (N,)."""
    rows, cols = np.arange(0, camera.height, stride) // scale, np.arange(0, camera.width, stride) // scale
    if rendered is None:
        return np.full(len(rows) * len(cols), np.inf, np.float32)
    if stride == scale == 1 and rendered.shape == (camera.height, camera.width):
        return rendered.reshape(-1)  # every pixel: the image itself (read only by the callers), no copy
    return rendered[np.ix_(rows, cols)].reshape(-1)


def _static_depth(img, camera: Camera, stride: int, scale: int) -> np.ndarray:
    """(N,) the static bodies' nearest rendered depth at the strided pixels (inf: none), kept with their
    cached image."""
    key = ("static_depth", stride, scale)
    got = img.static_memo.get(key)
    if got is None:
        got = _at_pixels(img.static_near, camera, stride, scale)
        got.setflags(write=False)
        img.static_memo[key] = got
    return got


def _fixed_shadow(img, zs, rays, eye, settings: PerceptionSettings, lo: np.ndarray, vs: float,
                  dims: np.ndarray) -> np.ndarray | None:
    """(nx, ny, nz) bool: the space hidden behind the static bodies (rule 6: shadow_depth behind their own
    rendered surface ``zs`` at every strided pixel where they are in view; None for robot_shadow "all",
    which starts every shadow from the nearest robot surface instead). It depends on the camera and the
    static bodies' poses only, so it is kept with their cached image (read-only)."""
    if settings.robot_shadow == "all":
        return None
    key = ("fixed_shadow", settings.pixel_stride, settings.image_filter_scale, float(settings.shadow_depth),
           np.asarray(lo, np.float64).tobytes(), float(vs), tuple(int(d) for d in dims))
    got = img.static_memo.get(key)
    if got is None:
        o = np.flatnonzero(np.isfinite(zs))
        got = _segments_grid(rays[o] * zs[o, None].astype(np.float64) + eye, eye, settings.shadow_depth, lo, vs, dims)
        got.setflags(write=False)
        img.static_memo[key] = got
    return got


def _fixed_shadow_of(rendering, camera: Camera, rays, eye, settings: PerceptionSettings, lo: np.ndarray, vs: float,
                     dims: np.ndarray) -> np.ndarray | None:
    """``_fixed_shadow`` of the robot's image that ``rendering`` (a future) gives: on the pool, after the render."""
    img = rendering.result()
    zs = _static_depth(img, camera, settings.pixel_stride, settings.image_filter_scale)
    return _fixed_shadow(img, zs, rays, eye, settings, lo, vs, dims)


def _robot_shadow_starts(img, is_robot, own, zsurf, zs, obstacle_z, rays, eye, camera: Camera,
                         settings: PerceptionSettings) -> np.ndarray:
    """Base-frame points (N, 3) where the space hidden by the robot's planned arm begins, one per strided pixel
    ray (the shadow_depth behind each is hidden): see rule 6 of the module doc. (Behind the static bodies:
    ``_fixed_shadow``.)

    "all": the nearest rendered robot surface at every pixel of the silhouette (and every rim pixel
    dropped as robot). "extend" adds, at the pixels where the planned
    arm is the nearest robot surface, the nearest obstacle reading farther than the arm there within
    robot_shadow_reach (at the arm's depth): a surface seen beside and behind the arm is taken to
    continue behind it. "fixed": none.
    """
    stride = settings.pixel_stride
    if settings.robot_shadow == "all":  # the paranoid rule: carved as tightly as space behind an obstacle
        o = np.flatnonzero(own | is_robot)
        return rays[o] * zsurf[o, None].astype(np.float64) + eye
    starts = [np.zeros((0, 3))]
    if settings.robot_shadow == "extend":
        rows, cols = -(-camera.height // stride), -(-camera.width // stride)
        zfar = _at_pixels(img.far, camera, stride, settings.image_filter_scale)
        # Where the planned arm is the nearest robot surface, the arm's back: the farthest robot surface, but no
        # deeper than a static body's front behind the arm, nor than one link's thickness behind its front (the
        # far surface may be another link deeper along the ray, with free space between them).
        arm_back = np.empty(len(zsurf))
        if _arm_back(own, zsurf, zs, zfar, np.float32(settings.arm_thickness), arm_back):
            behind = np.full(len(zsurf), np.inf)
            _nearest_behind(obstacle_z.reshape(rows, cols), arm_back.reshape(rows, cols),
                            settings.robot_shadow_reach * camera.k[0, 0] / stride,
                            settings.robot_shadow_slab * camera.k[0, 0] / stride, behind.reshape(rows, cols))
            a = np.flatnonzero(np.isfinite(behind))
            starts.append(rays[a] * behind[a, None] + eye)
    return np.concatenate(starts)


@njit(cache=True, nogil=True)
def _arm_back(own, zsurf, zs, zfar, thickness, out):
    """out (P,) float64 = max(min(zfar, zs, zsurf + thickness), zsurf) where the pixel is the arm's own and
    the arm is nearer than the static bodies (own & zsurf < zs), inf elsewhere, as float32 arithmetic (numpy's
    on these float32 images; ``thickness`` float32). Returns whether any pixel is the arm's."""
    anywhere = False
    for n in range(out.shape[0]):
        if own[n] and zsurf[n] < zs[n]:
            out[n] = max(min(min(zfar[n], zs[n]), zsurf[n] + thickness), zsurf[n])
            anywhere = True
        else:
            out[n] = np.inf
    return anywhere


_BLOCK = 8  # pixels per side of the blocks _nearest_behind skips whole


@njit(cache=True, nogil=True, error_model="numpy")
def _nearest_behind(obstacle_z, arm_z, reach_px_m, slab_px_m, out):
    """For each pixel with a finite arm depth (the arm's back there): the nearest obstacle depth farther than
    the arm's back within a window of reach_px_m / arm depth pixels (robot_shadow_reach at the arm's depth),
    and no nearer than the deepest arm back within slab_px_m / arm depth pixels -> out (inf = none). A
    reading nearer than the back would, continued to this pixel at its depth, lie inside the arm, where
    nothing can be: it is beside the arm, not behind it. Exact; blocks of pixels whose readings all lie at
    or before the arm, or beyond the best found so far, are skipped whole (most of a window is empty)."""
    rows, cols = arm_z.shape
    b = _BLOCK
    brows, bcols = -(-rows // b), -(-cols // b)
    bmin = np.full((brows, bcols), np.inf)
    bmax = np.full((brows, bcols), -np.inf)
    for i in range(rows):
        for j in range(cols):
            zo = obstacle_z[i, j]
            if zo != np.inf:
                bi, bj = i // b, j // b
                bmin[bi, bj] = min(bmin[bi, bj], zo)
                bmax[bi, bj] = max(bmax[bi, bj], zo)
    for i in range(rows):
        for j in range(cols):
            za = arm_z[i, j]
            if za == np.inf:
                continue
            r = int(np.ceil(reach_px_m / za))
            i0, i1 = max(i - r, 0), min(i + r + 1, rows)
            j0, j1 = max(j - r, 0), min(j + r + 1, cols)
            best = np.inf
            for bi in range(i0 // b, (i1 - 1) // b + 1):
                for bj in range(j0 // b, (j1 - 1) // b + 1):
                    if bmax[bi, bj] <= za or bmin[bi, bj] >= best:
                        continue
                    for ii in range(max(bi * b, i0), min(bi * b + b, i1)):
                        for jj in range(max(bj * b, j0), min(bj * b + b, j1)):
                            zo = obstacle_z[ii, jj]
                            if za < zo < best:
                                best = zo
            if best == np.inf:
                out[i, j] = np.inf
                continue
            # behind the arm's local cross-section (its deepest back within the slab window), so that it can
            # move sideways a little
            rs = int(np.ceil(slab_px_m / za))
            local = za
            for ii in range(max(i - rs, 0), min(i + rs + 1, rows)):
                for jj in range(max(j - rs, 0), min(j + rs + 1, cols)):
                    zb = arm_z[ii, jj]
                    if zb != np.inf and zb > local:
                        local = zb
            out[i, j] = max(best, local)


def _arm_pixels(is_robot: np.ndarray, z: np.ndarray, zsurf: np.ndarray, zstatic: np.ndarray) -> np.ndarray:
    """(P,) bool: pixels where the planned arm hides what is behind it: its readings (``is_robot``) and its
    dropouts (``z`` NaN inside its dilated silhouette, where ``zsurf`` is finite: a sensor loses the edges of
    what it sees, and a missing reading there is the arm's, not a hole), where it is nearer than the static
    bodies (``zstatic``). All flat over the pixels."""
    out = np.empty(len(is_robot), np.bool_)
    _arm_pixels_of(is_robot, z, zsurf, zstatic, out)  # one pass (numpy's six took ~1.5 ms for 640 x 480)
    return out


@njit(cache=True, nogil=True)
def _arm_pixels_of(is_robot, z, zsurf, zstatic, out):
    for p in range(out.shape[0]):
        # bitwise, not short-circuit: no branch per pixel
        out[p] = (is_robot[p] | (np.isnan(z[p]) & np.isfinite(zsurf[p]))) & (zsurf[p] < zstatic[p])


def _trim(seen_idx: np.ndarray, pts: np.ndarray, key: np.ndarray, dims: np.ndarray, depth_m: np.ndarray,
          camera: Camera, settings: PerceptionSettings, arm_px: np.ndarray | None) -> np.ndarray:
    """Sub-cell masks (S,) of the seen voxels (``seen_idx`` (S, 3) lattice indices, as np.argwhere gives them:
    sorted; rule 8, ``service.trim``). pts (M, 3) base frame, key (M,) their voxels; depth_m the frame's
    full-resolution depth; arm_px (H, W) where the planned arm hides what is behind it (None: nowhere)."""
    flat = (seen_idx[:, 0] * dims[1] + seen_idx[:, 1]) * dims[2] + seen_idx[:, 2]  # ascending (argwhere order)
    # the readings in seen voxels (the others fell under min_points), in the camera's frame
    x, y, z, voxel_of = trim.seen_readings(pts, key, flat, camera.pose)
    lo = np.asarray(settings.workspace[0], float)
    return trim.trim_normalised(x, y, z, voxel_of, seen_idx, camera.pose, camera.k, lo, settings.voxel_size,
                                settings.depth_noise_coeff, depth_m, (settings.min_range, settings.max_range),
                                settings.trim, arm_px)


def _radius_filter(bodies, pts, z, key, lo, dims, camera, settings) -> tuple[np.ndarray, int]:
    """The 3-D fallback: drop points within self_filter_base + self_filter_sigmas * sigma(z) (+ the
    surface-sampling error) of any robot body. Voxels decide wholesale where they can (certainly
    inside or outside the margin); only voxels straddling the margin test their points.
    Returns (voxel keys of the points kept, points dropped)."""
    if len(pts) == 0:
        return key, 0
    vs = settings.voxel_size
    ukey, inv = np.unique(key, return_inverse=True)
    ucent = lo + (np.stack(np.unravel_index(ukey, tuple(dims)), axis=1) + 0.5) * vs
    half_diag = vs * np.sqrt(3.0) / 2.0
    zc = (ucent - camera.pose[:3, 3]) @ camera.pose[:3, 2]
    m_lo = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(np.maximum(zc - half_diag, 0))
    m_hi = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(zc + half_diag) + SAMPLE_ERR
    reach = float(m_hi.max()) + half_diag
    dc = _distance_to_bodies(bodies, ucent, reach)
    all_self = dc + half_diag <= m_lo
    no_self = dc - half_diag > m_hi
    is_self = all_self[inv]
    cand = ~(all_self | no_self)[inv]
    if cand.any():
        margin = settings.self_filter_base + settings.self_filter_sigmas * settings.noise_sigma(z[cand]) + SAMPLE_ERR
        dmin = _distance_to_bodies(bodies, pts[cand], float(margin.max()))
        is_self[np.nonzero(cand)[0][dmin <= margin]] = True
    return key[~is_self], int(np.count_nonzero(is_self))


def _surface(key: np.ndarray, min_points: int, dims: np.ndarray) -> np.ndarray:
    """(nx, ny, nz) bool: the cells that hold at least ``min_points`` of the readings (key (M,): their cells'
    flat indices) (np.bincount's int64 counts over the grid and their test took ~1 ms)."""
    shape = tuple(int(d) for d in dims)
    out = np.zeros(shape, np.bool_)
    _count_cells(key, int(min_points), np.zeros(out.size, np.uint16), out.reshape(-1))
    return out


@njit(cache=True, nogil=True)
def _count_cells(key, min_points, counts, out):
    """out[c] = True once ``min_points`` keys fall in cell c; counts (C,) scratch stops there (no overflow)."""
    for m in range(key.shape[0]):
        c = key[m]
        n = counts[c]
        if n < min_points:
            n += 1
            counts[c] = n
            if n == min_points:
                out[c] = True


def _centres(mask: np.ndarray, lo: np.ndarray, vs: float) -> np.ndarray:
    """(N, 3) float64: the centres lo + (i + 0.5) vs of the True cells of ``mask`` (nx, ny, nz), in C order
    (``frustum.lattice``'s cells, the same floats, without its intermediate arrays)."""
    flat = np.flatnonzero(mask)
    out = np.empty((len(flat), 3))
    _fill_centres(flat, mask.shape[1], mask.shape[2], np.asarray(lo, np.float64), vs, out)
    return out


@njit(cache=True, nogil=True)
def _fill_centres(flat, ny, nz, lo, vs, out):
    for n in range(flat.shape[0]):
        rest, k = divmod(flat[n], nz)
        i, j = divmod(rest, ny)
        out[n, 0] = lo[0] + (i + 0.5) * vs
        out[n, 1] = lo[1] + (j + 0.5) * vs
        out[n, 2] = lo[2] + (k + 0.5) * vs


def _bounding_box(mask: np.ndarray) -> tuple[slice, slice, slice] | None:
    """The smallest box (slices) holding every True cell of ``mask`` (nx, ny, nz); None when there is none.
    x from contiguous rows, then y and z from the OR of the planes within x's span (10x three np.any calls)."""
    xs = np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))
    if len(xs) == 0:
        return None
    yz = np.logical_or.reduce(mask[xs[0] : xs[-1] + 1], axis=0)
    ys, zs = np.flatnonzero(yz.any(axis=1)), np.flatnonzero(yz.any(axis=0))
    return tuple(slice(int(x[0]), int(x[-1]) + 1) for x in (xs, ys, zs))


@dataclass(frozen=True)
class _Clusters:
    """The seen surface's 26-connected clusters: ``idx`` (N, 3) its voxels (C order), ``labels`` the label grid
    over their box [b0, b1), ``lab`` (N,) each voxel's label (1-based), ``is_tall`` (n,) per label: person-sized."""

    idx: np.ndarray
    labels: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    lab: np.ndarray
    is_tall: np.ndarray

    @property
    def tall_voxels(self) -> np.ndarray:
        return self.is_tall[self.lab - 1]


def _clusters(surface: np.ndarray, occ_idx: np.ndarray, lo: np.ndarray, vs: float,
              settings: PerceptionSettings) -> _Clusters | None:
    """The clusters of ``surface`` (nx, ny, nz) (occ_idx: ``frustum.lattice(surface)``) and which are person-sized
    (None: nothing seen)."""
    if not len(occ_idx):
        return None
    b0 = occ_idx.min(0)
    b1 = occ_idx.max(0) + 1
    labels, n = ndimage.label(surface[b0[0] : b1[0], b0[1] : b1[1], b0[2] : b1[2]], structure=np.ones((3, 3, 3)))
    lab = labels[tuple((occ_idx - b0).T)]
    # Cluster heights decide which prior applies.
    zmin, zmax = _label_extent(occ_idx[:, 2], lab, n)  # (ndimage.minimum and .maximum sort: ~0.8 ms)
    height = (zmax - zmin + 1) * vs
    if settings.floor_z is not None:
        # things stand on something (rule 5b): a cluster whose top is that high above the floor is that
        # tall, however little of it is seen (a person seen from above shows her head and shoulders)
        height = np.maximum(height, lo[2] + (zmax + 1) * vs - settings.floor_z)
    return _Clusters(occ_idx, labels, b0, b1, lab, height >= settings.tall_cluster_height)


@njit(cache=True, nogil=True)
def _label_extent(z, lab, n):
    """(lowest (n,), highest (n,)) int64 of ``z`` (N,) int64 over the voxels of each label 1..n (``lab`` (N,))."""
    lowest = np.full(n, np.iinfo(np.int64).max, np.int64)
    highest = np.full(n, np.iinfo(np.int64).min, np.int64)
    for m in range(z.shape[0]):
        k = lab[m] - 1
        lowest[k] = min(lowest[k], z[m])
        highest[k] = max(highest[k], z[m])
    return lowest, highest


def _march_from(clusters: _Clusters, which: np.ndarray, length: float, lo: np.ndarray, vs: float, eye: np.ndarray,
                out: np.ndarray) -> None:
    """Mark in ``out`` the voxels up to ``length`` behind each of the clusters' voxels where ``which`` (N,) (seen
    from ``eye``: along the ray through its centre, every half voxel)."""
    centres, ray = _voxel_rays(clusters.idx[which], lo, vs, eye)
    _march(centres, ray, np.full(len(centres), float(length)), vs * 0.5, lo, float(vs), np.asarray(out.shape), out)


def _voxel_rays(idx: np.ndarray, lo: np.ndarray, vs: float, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centres (N, 3), unit rays from ``eye`` through them (N, 3)) of the lattice cells idx (N, 3)."""
    centres = lo + (idx + 0.5) * vs
    ray = centres - eye
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return centres, ray


def _person_march(clusters: _Clusters, shape: tuple[int, ...], lo: np.ndarray, vs: float, eye: np.ndarray,
                  settings: PerceptionSettings) -> np.ndarray:
    """(nx, ny, nz) bool: the deep shadow behind the person-sized clusters along the rays through their voxels'
    centres (tall_shadow_depth behind each), before the cut to her reach (``_person_rays``' near)."""
    deep = np.zeros(shape, np.bool_)
    _march_from(clusters, clusters.tall_voxels, settings.tall_shadow_depth, lo, vs, eye, deep)
    return deep


def _person_rays(clusters: _Clusters, shape: tuple[int, ...], lo: np.ndarray, vs: float, eye: np.ndarray,
                 settings: PerceptionSettings, rays_from: np.ndarray, rays_key: np.ndarray
                 ) -> tuple[np.ndarray, tuple[slice, slice, slice], np.ndarray]:
    """A person's deep shadow along pixel rays, and her reach: (rays (nx, ny, nz) bool, box, near (box's shape)
    bool). ``rays``: the cells behind the person-sized clusters along pixel rays, before the cut to her reach.
    ``box``: cells holding her voxels and every cell her deep shadow can mark (along these rays and along her
    voxels', ``_person_march``); ``near``: the box's cells within tall_shadow_reach of her voxels (the body
    model: her arms reach that far from what is seen of her). Her shadow is ``(march | rays) & near`` over the
    box, exactly as over any box holding both (the distances are to her voxels, all in the box).

    Rays from voxel centres (``_person_march``) fan out: a shadow a metre deep behind a head 2 m from the
    camera has holes between them. So person-sized clusters also cast their shadow along pixel rays: from
    readings ``rays_from`` (R, 3) (base frame; rays_key (R,): their voxels' flat indices), every voxel each ray
    passes within the cluster's depth (the readings should be dense enough that rays lie closer than a voxel at
    that depth: every second pixel each way). Needs only the clusters: it runs beside the rest of the shadows."""
    deep = np.zeros(shape, np.bool_)
    tall_vox = clusters.idx[clusters.tall_voxels]
    centres, unit = _voxel_rays(tall_vox, lo, vs, eye)
    ends = [centres, centres + unit * settings.tall_shadow_depth]  # her voxels' rays (_march_from's samples)
    if len(rays_from) and settings.tall_shadow_depth > settings.shadow_depth:
        b0, b1 = clusters.b0, clusters.b1
        vox = np.stack(np.unravel_index(rays_key, shape), axis=1)
        inside = np.all((vox >= b0) & (vox < b1), axis=1)
        vox, start = vox[inside], rays_from[inside]
        ray_lab = clusters.labels[tuple((vox - b0).T)]
        tall = ray_lab > 0
        tall[tall] = clusters.is_tall[ray_lab[tall] - 1]
        if tall.any():
            start = np.ascontiguousarray(start[tall])
            unit = start - eye
            unit /= np.linalg.norm(unit, axis=1, keepdims=True)
            stop = np.ascontiguousarray(start + unit * settings.tall_shadow_depth)
            _mark_segments(start, stop, lo, float(vs), np.asarray(shape), deep)
            ends += [start, stop]
    # every marked cell lies on a segment between two of these points: in their box, a cell to spare each way
    pts = np.concatenate(ends)
    dims = np.asarray(shape)
    i0 = np.minimum(np.clip(np.floor((pts.min(0) - lo) / vs).astype(np.int64) - 1, 0, dims), tall_vox.min(0))
    i1 = np.maximum(np.clip(np.floor((pts.max(0) - lo) / vs).astype(np.int64) + 2, 0, dims), tall_vox.max(0) + 1)
    box = tuple(slice(int(a), int(b)) for a, b in zip(i0, i1))
    person = np.zeros(tuple(int(d) for d in i1 - i0), np.bool_)
    person[tuple((tall_vox - i0).T)] = True
    near = edt.within(person, settings.tall_shadow_reach + vs * np.sqrt(3.0) / 2.0, vs)
    return deep, box, near


def _shadow(surface: np.ndarray, clusters: _Clusters | None, robot_hidden: np.ndarray | None, lo: np.ndarray,
            vs: float, eye: np.ndarray, settings: PerceptionSettings, person_shadow=None) -> np.ndarray:
    """Voxels behind each surface voxel (seen from ``eye``) up to its cluster's shadow depth, joined with
    ``robot_hidden`` (a grid of the voxels hidden by the robot itself, or None), gaps closed; surface voxels
    that lie in such a shadow are included (they are partly hidden). ``clusters``: ``_clusters(surface)``;
    ``person_shadow``: the person-sized clusters' deep shadow cut to her reach (``_person_rays``), None when none
    is tall. Every step only adds marks, so the parts may be worked out in any order."""
    out = robot_hidden.copy() if robot_hidden is not None else np.zeros_like(surface)
    if clusters is not None:
        _march_from(clusters, ~clusters.tall_voxels, settings.shadow_depth, lo, vs, eye, out)
        if person_shadow is not None:
            out |= person_shadow
    # Rays from voxel centres leave isolated gaps between them: close voxels that
    # have at least 4 of their 6 neighbours in the hidden volume.
    occ = out | surface
    box = _bounding_box(occ)
    if box is None:
        return out & ~surface
    _close_gaps(occ[box], out[box])
    return out


@njit(cache=True, nogil=True)
def _close_gaps(occ, out):
    """out |= the cells of ``occ`` (a box: cells beyond it count as empty) that are empty with at least 4 of
    their 6 face neighbours occupied (occ and out: views of the same shape; occ is only read)."""
    nx, ny, nz = occ.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if occ[i, j, k]:
                    continue
                c = 0
                if i > 0 and occ[i - 1, j, k]:
                    c += 1
                if i < nx - 1 and occ[i + 1, j, k]:
                    c += 1
                if j > 0 and occ[i, j - 1, k]:
                    c += 1
                if j < ny - 1 and occ[i, j + 1, k]:
                    c += 1
                if k > 0 and occ[i, j, k - 1]:
                    c += 1
                if k < nz - 1 and occ[i, j, k + 1]:
                    c += 1
                if c >= 4:
                    out[i, j, k] = True


@njit(cache=True, nogil=True, error_model="numpy")
def _march(centres, ray, lengths, step, lo, vs, dims, out):
    """Mark the voxels at centres[i] + ray[i] * s * step, s = 1, 2, ... while s * step <= lengths[i]."""
    for i in range(centres.shape[0]):
        s = 1
        while s * step <= lengths[i]:
            dist = s * step
            ix = int(np.floor((centres[i, 0] + ray[i, 0] * dist - lo[0]) / vs))
            iy = int(np.floor((centres[i, 1] + ray[i, 1] * dist - lo[1]) / vs))
            iz = int(np.floor((centres[i, 2] + ray[i, 2] * dist - lo[2]) / vs))
            if 0 <= ix < dims[0] and 0 <= iy < dims[1] and 0 <= iz < dims[2]:
                out[ix, iy, iz] = True
            s += 1

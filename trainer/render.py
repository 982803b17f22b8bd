"""Simulated RealSense D435-like RGB-D frames of a world, by ray casting with Embree.

One ray per pixel centre from the camera's optical centre (pose: optical frame,
z forward, x right, y down, in Baxter's base frame). The scene is the robot as
a real sensor sees it (every body of ``Robot.body_meshes_at(state)`` at the
full start state: torso, pedestal, head at its pan, both arms, the grippers'
fingers at their opening), the world's obstacles, a floor and, optionally, a
back wall; nothing else, so
rays that miss everything give no reading. Colour = the hit triangle's colour
with Lambertian shading (a light at the camera plus a little light from above).
Depth = distance along the optical axis (REP 118), float32 metres, 0 = no
reading. The sensor model adds depth noise with sigma growing as z^2 (2 cm at
3 m), random dropouts, no reading beyond max range or at grazing angles.

Speed: Embree scenes are built once per robot (floor + wall; each body mesh
in its own frame, posed per frame by ``Robot.body_poses``, which is what
``body_meshes_at`` does without copying meshes) and once per world; the
noise-free image of the room and the world is cached per (world, camera), so
a frame casts only the rays inside the robot bodies' projected bounding
boxes, then adds noise.

``random_mount`` draws the camera a training frame is taken with: the
training pose half of the time, else a jittered training pose or another
mount around the workspace (the encoding re-projects every frame into the
model card's canonical camera, ``service.encoding.encode_frame``).
640x480: ~0.5 s for a world's first frame, then ~0.05 s noise-free or ~0.1 s
with noise (one core). The embree backend (``embreex``) is required:
trimesh's numpy ray engine takes minutes per frame.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import trimesh

from service.camera import DEFAULT_CAMERA, Camera, look_at, realsense_d435
from service.robot import ARM_BODIES, Robot, RobotState

from .worlds import FLOOR_Z, World

try:  # the embree backend trimesh uses; checked again (with a clear error) at render time
    from embreex import rtcore_scene as _rtcs
    from embreex.mesh_construction import TriangleMesh as _EmbreeTriangleMesh
except ImportError:  # pragma: no cover - exercised only where embreex is missing
    _rtcs = None
    _EmbreeTriangleMesh = None


class RenderError(RuntimeError):
    """Rendering cannot run (missing backend) or got bad input."""


class EmbreeMissing(RenderError):
    """The embree ray backend (``embreex``) is not installed."""


# Pixel labels (Frame.labels): what the first hit along each pixel's ray was.
LABEL_NONE, LABEL_ROBOT_FIXED, LABEL_ARM, LABEL_OBSTACLE, LABEL_FLOOR, LABEL_WALL = 0, 1, 2, 3, 4, 5

# Baxter: red arm covers, dark grey joints/torso, black pedestal and head screen.
BAXTER_RED = (170, 30, 35)
BAXTER_DARK = (55, 55, 60)
GRIPPER_GREY = (120, 120, 125)
ROBOT_COLORS = {
    "torso": (70, 70, 75),
    "pedestal": (35, 35, 40),
    "head": (25, 25, 28),
    **{f"{side}_{link}": color for side in ("right", "left") for link, color in (
        ("upper_shoulder", BAXTER_DARK), ("lower_shoulder", BAXTER_RED), ("upper_elbow", BAXTER_RED),
        ("lower_elbow", BAXTER_DARK), ("upper_forearm", BAXTER_RED), ("lower_forearm", BAXTER_DARK),
        ("wrist", GRIPPER_GREY))},
    **{f"{s}_gripper_{f}_finger": GRIPPER_GREY for s in "rl" for f in "lr"},
}
FLOOR_COLOR = (150, 148, 140)
WALL_COLOR = (215, 210, 196)
BACKGROUND_COLOR = (0, 0, 0)


@dataclass(frozen=True)
class SensorModel:
    """RealSense-like depth sensor. Lengths in metres.

    sigma_at_3m: depth noise standard deviation at z = 3 m (it grows as z^2);
    dropout: fraction of pixels randomly without a reading; grazing_cos: no
    reading where |cos(angle between ray and surface normal)| is below this;
    rgb_sigma: colour noise (8-bit levels). Range limits apply to z.
    """

    min_range: float = 0.2
    max_range: float = 6.0
    sigma_at_3m: float = 0.02
    dropout: float = 0.01
    grazing_cos: float = 0.12
    rgb_sigma: float = 2.0

    def sigma(self, z: np.ndarray) -> np.ndarray:
        return self.sigma_at_3m * (np.asarray(z) / 3.0) ** 2


DEFAULT_SENSOR = SensorModel()


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame. rgb (H, W, 3) uint8; depth (H, W) float32 metres, 0 = no reading;
    labels (H, W) uint8 (LABEL_*, ground truth of the first hit, before dropouts);
    camera: the camera it was taken with; q_start: (7,) the right arm shown;
    state: the whole robot shown (``state.arm`` is q_start)."""

    rgb: np.ndarray = field(repr=False)
    depth: np.ndarray = field(repr=False)
    camera: Camera = field(repr=False)
    labels: np.ndarray = field(repr=False)
    q_start: np.ndarray = field(repr=False)
    state: RobotState | None = field(default=None, repr=False)

    @property
    def robot_mask(self) -> np.ndarray:
        """(H, W) bool: pixels whose ray first hits the robot (fixed bodies or arm)."""
        return (self.labels == LABEL_ROBOT_FIXED) | (self.labels == LABEL_ARM)


def require_embree() -> None:
    """Raise EmbreeMissing unless the embree backend is importable."""
    if _rtcs is None or not trimesh.ray.has_embree:
        raise EmbreeMissing(
            "ray casting needs the embree backend: install the 'embreex' package "
            "(extra [train]); trimesh's numpy ray engine takes minutes per frame"
        )


# ----------------------------------------------------------------------------- embree sources


class _Source:
    """One embree scene in its own frame, with per-face colours, normals and labels."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, labels: np.ndarray):
        mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
        self.normals = np.asarray(mesh.face_normals, np.float64)
        self.colors = np.asarray(colors, np.float64).reshape(-1, 3)
        self.labels = np.asarray(labels, np.uint8).reshape(-1)
        self.box = np.stack([mesh.vertices.min(0), mesh.vertices.max(0)]) if len(mesh.vertices) else None
        self.scene = _rtcs.EmbreeScene()
        self._geom = _EmbreeTriangleMesh(
            scene=self.scene,
            vertices=np.ascontiguousarray(mesh.vertices, np.float32),
            indices=np.ascontiguousarray(mesh.faces, np.int32),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(prim ids (n,) int, -1 = miss; distances (n,) float64) for rays in this source's frame."""
        out = self.scene.run(
            np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32), output=1
        )
        return out["primID"].astype(np.int64), out["tfar"].astype(np.float64)


def _quad(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]])


def _static_parts(wall_x: float | None):
    verts, faces, colors, labels = [], [], [], []
    offset = 0

    def add(v, f, color, label):
        nonlocal offset
        verts.append(np.asarray(v, float))
        faces.append(np.asarray(f, np.int64) + offset)
        colors.append(np.tile(np.asarray(color, float), (len(f), 1)))
        labels.append(np.full(len(f), label, np.uint8))
        offset += len(v)

    big = 12.0
    add(*_quad([[-big, -big, FLOOR_Z], [big, -big, FLOOR_Z], [big, big, FLOOR_Z], [-big, big, FLOOR_Z]]),
        FLOOR_COLOR, LABEL_FLOOR)
    if wall_x is not None:
        top = FLOOR_Z + 3.0
        add(*_quad([[wall_x, -big, FLOOR_Z], [wall_x, big, FLOOR_Z], [wall_x, big, top], [wall_x, -big, top]]),
            WALL_COLOR, LABEL_WALL)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(colors), np.concatenate(labels)


@functools.lru_cache(maxsize=4)
def _room_source(wall_x: float | None) -> _Source:
    """Floor (+ wall), base frame."""
    require_embree()
    return _Source(*_static_parts(wall_x))


@functools.lru_cache(maxsize=4)
def _robot_sources(robot: Robot) -> dict[str, _Source]:
    """One source per body mesh (``Robot.body_meshes`` keys, finger envelopes included), in its own frame."""
    require_embree()
    out = {}
    for key, m in robot.body_meshes.items():
        body = key.split("@")[0]
        label = LABEL_ARM if body in ARM_BODIES else LABEL_ROBOT_FIXED
        out[key] = _Source(m.vertices, m.faces, np.tile(ROBOT_COLORS.get(body, BAXTER_RED), (len(m.faces), 1)),
                           np.full(len(m.faces), label, np.uint8))
    return out


def posed_robot(robot: Robot, state: RobotState) -> list[tuple[str, str, np.ndarray]]:
    """(body, mesh key, base-frame pose) of every body at ``state``: the placement ``Robot.body_meshes_at`` makes."""
    return [(name, robot.mesh_key(name, state), pose) for name, pose in robot.body_poses(state).items()]


_WORLD_CACHE: OrderedDict[int, tuple[World, _Source | None]] = OrderedDict()


def _world_source(world: World) -> _Source | None:
    """Embree source of a world's obstacles (base frame), cached for the last few worlds."""
    key = id(world)
    hit = _WORLD_CACHE.get(key)
    if hit is not None and hit[0] is world:
        _WORLD_CACHE.move_to_end(key)
        return hit[1]
    mesh = world.to_scene().to_trimesh()
    src = None
    if len(mesh.faces):
        src = _Source(mesh.vertices, mesh.faces, mesh.visual.face_colors[:, :3],
                      np.full(len(mesh.faces), LABEL_OBSTACLE, np.uint8))
    _WORLD_CACHE[key] = (world, src)
    while len(_WORLD_CACHE) > 8:
        _WORLD_CACHE.popitem(last=False)
    return src


def _rotate(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """v (N, 3) -> v @ r.T, written out (numpy's (N,3)@(3,3) matmul is several times slower)."""
    return v[:, 0:1] * r[:, 0] + v[:, 1:2] * r[:, 1] + v[:, 2:3] * r[:, 2]


@dataclass(frozen=True)
class _Rays:
    cam_z: np.ndarray  # (N,) optical-axis component of each unit ray (camera frame)
    world: np.ndarray  # (N, 3) float32 unit directions, base frame
    origins: np.ndarray  # (N, 3) float32, the camera centre repeated
    eye: np.ndarray  # (3,)


@functools.lru_cache(maxsize=4)
def _camera_rays(width: int, height: int, k_bytes: bytes, pose_bytes: bytes) -> _Rays:
    k = np.frombuffer(k_bytes, np.float64).reshape(3, 3)
    pose = np.frombuffer(pose_bytes, np.float64).reshape(4, 4)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    world = np.ascontiguousarray(_rotate(d, pose[:3, :3]), np.float32)
    origins = np.ascontiguousarray(np.broadcast_to(pose[:3, 3], world.shape), np.float32)
    for a in (d, world, origins):
        a.setflags(write=False)
    return _Rays(cam_z=d[:, 2].copy(), world=world, origins=origins, eye=pose[:3, 3].copy())


def _rays_of(camera: Camera) -> _Rays:
    return _camera_rays(camera.width, camera.height, camera.k.tobytes(), camera.pose.tobytes())


def _pixel_window(camera: Camera, world_from_obj: np.ndarray, box: np.ndarray) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (u0, u1, v0, v1) covering an object's bounding box.

    None if it is out of view; the full frame if the box straddles the camera plane.
    """
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    cam_from_world = np.linalg.inv(camera.pose)
    pts = corners @ (cam_from_world @ world_from_obj)[:3, :3].T + (cam_from_world @ world_from_obj)[:3, 3]
    if np.all(pts[:, 2] <= 0):
        return None
    if np.any(pts[:, 2] <= 1e-3):
        return 0, camera.width, 0, camera.height
    u = camera.k[0, 0] * pts[:, 0] / pts[:, 2] + camera.k[0, 2]
    v = camera.k[1, 1] * pts[:, 1] / pts[:, 2] + camera.k[1, 2]
    u0, u1 = int(np.clip(np.floor(u.min()) - 1, 0, camera.width)), int(np.clip(np.ceil(u.max()) + 1, 0, camera.width))
    v0, v1 = int(np.clip(np.floor(v.min()) - 1, 0, camera.height)), int(np.clip(np.ceil(v.max()) + 1, 0, camera.height))
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


# ----------------------------------------------------------------------------- rendering


@dataclass
class _Image:
    """Noise-free per-pixel first hits (N = H*W rays)."""

    t: np.ndarray  # (N,) ray length (metres), inf = miss
    z: np.ndarray  # (N,) distance along the optical axis, 0 = miss
    dots: np.ndarray  # (N,) float32 surface normal . ray (signed), 0 = miss
    rgb: np.ndarray | None  # (N, 3) float32 shaded colour 0..255
    label: np.ndarray  # (N,) uint8 LABEL_*

    def copy(self) -> "_Image":
        return _Image(self.t.copy(), self.z.copy(), self.dots.copy(),
                      None if self.rgb is None else self.rgb.copy(), self.label.copy())


def _window_indices(width: int, u0: int, u1: int, v0: int, v1: int) -> np.ndarray:
    vv, uu = np.meshgrid(np.arange(v0, v1), np.arange(u0, u1), indexing="ij")
    return (vv * width + uu).reshape(-1)


def _paint(img: _Image, src: _Source, rays: _Rays, pose: np.ndarray | None, idx: np.ndarray | None) -> None:
    """Cast rays (all, or those in ``idx``) at one source; where it is nearer, write its hits into ``img``."""
    if idx is None:
        idx = np.arange(len(rays.world))
    origins, dirs = rays.origins[: len(idx)], rays.world[idx]
    if pose is not None:  # into the body's frame
        origins = np.broadcast_to(((rays.eye - pose[:3, 3]) @ pose[:3, :3]).astype(np.float32), dirs.shape)
        local = _rotate(dirs, pose[:3, :3].T.astype(np.float32))
    else:
        local = dirs
    prim, t = src.cast(origins, local)
    better = (prim >= 0) & (t < img.t[idx])
    rows, prim, t = idx[better], prim[better], t[better]
    normal = src.normals[prim]
    if pose is not None:
        normal = _rotate(normal, pose[:3, :3])
    dots = np.einsum("ij,ij->i", normal, dirs[better])
    img.t[rows] = t
    img.z[rows] = t * rays.cam_z[rows]
    img.dots[rows] = dots
    img.label[rows] = src.labels[prim]
    if img.rgb is not None:
        # Lambertian: a light at the camera (cos incidence), ambient, a little light from
        # above on the side of the surface that faces the camera.
        up = np.clip(-np.sign(dots) * normal[:, 2], 0.0, 1.0)
        shade = np.minimum(0.25 + 0.6 * np.abs(dots) + 0.2 * up, 1.0)
        img.rgb[rows] = src.colors[prim] * shade[:, None]


_BACKGROUND_CACHE: OrderedDict[tuple, tuple] = OrderedDict()


def _background(world: World, robot: Robot, camera: Camera, wall_x: float | None) -> _Image:
    """Everything but the robot (floor, wall, world), noise-free, cached per world and camera."""
    key = (id(world), id(robot), wall_x, camera.width, camera.height, camera.k.tobytes(), camera.pose.tobytes())
    hit = _BACKGROUND_CACHE.get(key)
    if hit is not None and hit[0] is world and hit[1] is robot:
        _BACKGROUND_CACHE.move_to_end(key)
        return hit[2]
    static = _room_source(wall_x)
    rays = _rays_of(camera)
    n = len(rays.world)
    img = _Image(np.full(n, np.inf), np.zeros(n), np.zeros(n, np.float32),
                 np.tile(np.asarray(BACKGROUND_COLOR, np.float32), (n, 1)), np.zeros(n, np.uint8))
    _paint(img, static, rays, None, None)
    wsrc = _world_source(world)
    if wsrc is not None:
        window = _pixel_window(camera, np.eye(4), wsrc.box)
        if window is not None:
            _paint(img, wsrc, rays, None, _window_indices(camera.width, *window))
    for a in (img.t, img.z, img.dots, img.rgb, img.label):
        a.setflags(write=False)
    _BACKGROUND_CACHE[key] = (world, robot, img)
    while len(_BACKGROUND_CACHE) > 8:
        _BACKGROUND_CACHE.popitem(last=False)
    return img


def _cast(world: World, robot: Robot, state: RobotState, camera: Camera, wall_x: float | None,
          colors: bool) -> _Image:
    """Noise-free image of the world with the whole robot at ``state``."""
    require_embree()
    sources = _robot_sources(robot)
    rays = _rays_of(camera)
    bg = _background(world, robot, camera, wall_x)
    img = _Image(bg.t.copy(), bg.z.copy(), bg.dots.copy(), bg.rgb.copy() if colors else None, bg.label.copy())
    for _, key, pose in posed_robot(robot, state):
        src = sources[key]
        window = _pixel_window(camera, pose, src.box)
        if window is not None:
            _paint(img, src, rays, pose, _window_indices(camera.width, *window))
    return img


def _check_inputs(world, robot, q_start, camera, rng) -> RobotState:
    """The full state to draw: a RobotState as given (its arm validated), or (7,) right arm + the defaults."""
    if not isinstance(world, World):
        raise RenderError(f"world must be a trainer.worlds.World, got {type(world).__name__}")
    if not isinstance(camera, Camera):
        raise RenderError(f"camera must be a service.camera.Camera, got {type(camera).__name__}")
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise RenderError(f"rng must be a numpy Generator or None, got {type(rng).__name__}")
    if isinstance(q_start, RobotState):
        return q_start.with_arm(robot.validate(q_start.arm, what="start state"))
    return RobotState.default(robot.validate(q_start, what="start state"))


def _depth(img: _Image, sensor: SensorModel, rng: np.random.Generator | None, noise: bool) -> np.ndarray:
    """(N,) float32 metres, 0 = no reading."""
    z = img.z.copy()
    if noise:
        z += rng.standard_normal(len(z)) * sensor.sigma(z)
        z[(np.abs(img.dots) < sensor.grazing_cos) | (rng.random(len(z)) < sensor.dropout)] = 0.0
    z[(z < sensor.min_range) | (z > sensor.max_range)] = 0.0
    return z.astype(np.float32)


def render_rgbd(
    world: World,
    robot: Robot,
    q_start,
    camera: Camera = DEFAULT_CAMERA,
    rng: np.random.Generator | None = None,
    *,
    noise: bool = True,
    sensor: SensorModel = DEFAULT_SENSOR,
    wall_x: float | None = -1.6,
) -> Frame:
    """Render the world with the robot at ``q_start`` as the camera sees it.

    q_start: a full :class:`RobotState` (left arm, head pan, grippers), or the
    right arm (7,) radians with the other joints at ``RobotState``'s defaults.

    noise: apply the sensor model's depth noise, dropouts, grazing-angle loss
    and colour noise (drawn from ``rng``; None = a fresh unseeded Generator).
    Without noise, depth is the exact z of the first hit wherever it lies
    within the sensor's range. wall_x: a back wall at this base-frame x
    (metres; None = open space behind the robot).
    Raises RenderError (bad inputs), EmbreeMissing, InvalidRobotState.
    """
    state = _check_inputs(world, robot, q_start, camera, rng)
    if noise and rng is None:
        rng = np.random.default_rng()
    img = _cast(world, robot, state, camera, wall_x, colors=True)
    depth = _depth(img, sensor, rng, noise)
    rgb = img.rgb
    if noise and sensor.rgb_sigma > 0:
        rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(sensor.rgb_sigma)
    h, w = camera.height, camera.width
    rgb8 = np.clip(rgb + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3)
    return Frame(rgb=rgb8, depth=depth.reshape(h, w), camera=camera, labels=img.label.reshape(h, w),
                 q_start=state.arm, state=state)


def render_depth_only(
    world: World,
    robot: Robot,
    q_start,
    camera: Camera = DEFAULT_CAMERA,
    rng: np.random.Generator | None = None,
    *,
    noise: bool = False,
    sensor: SensorModel = DEFAULT_SENSOR,
    wall_x: float | None = -1.6,
) -> np.ndarray:
    """Depth image only, (H, W) float32 metres (0 = none); same geometry and sensor model as ``render_rgbd``."""
    state = _check_inputs(world, robot, q_start, camera, rng)
    if noise and rng is None:
        rng = np.random.default_rng()
    img = _cast(world, robot, state, camera, wall_x, colors=False)
    return _depth(img, sensor, rng, noise).reshape(camera.height, camera.width)


# ----------------------------------------------------------------------------- camera mounts

MOUNTS = ("training", "jittered", "other")
#: Where every mount looks (base frame, metres): the right arm's workspace.
WORKSPACE_TARGET = np.array([0.55, -0.45, 0.05])


def random_mount(rng: np.random.Generator, width: int = 640, height: int = 480,
                 training: Camera = DEFAULT_CAMERA) -> tuple[str, Camera]:
    """(kind, camera) of one training frame: a D435-like camera of width x height pixels.

    "training" (probability 1/2): the training camera's pose; "jittered" (1/6):
    its eye moved by N(0, 0.15 m) and its target by N(0, 0.08 m) per axis
    (clipped at 2 sigma); "other" (1/3): an eye anywhere in front of or to the
    right of the robot (azimuth -140..+60 deg from the robot's forward axis
    around the workspace, 1.0-3.8 m away horizontally, 0.2-2.4 m above the
    base frame's origin; eyes nearer than 1.8 m look down from 1.8-2.5 m),
    aimed at the workspace +-0.15 m. The training camera's pose is ``training.pose``.
    """
    if not isinstance(rng, np.random.Generator):
        raise RenderError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    k = realsense_d435(width, height, training.pose)
    u = rng.random()
    if u < 0.5:
        return "training", k
    if u < 0.5 + 1.0 / 6.0:
        eye0 = training.pose[:3, 3]
        fwd = training.pose[:3, 2]
        target0 = eye0 + fwd * (np.dot(WORKSPACE_TARGET - eye0, fwd))  # on the training axis near the workspace
        eye = eye0 + rng.normal(0.0, 0.15, 3).clip(-0.3, 0.3)
        target = target0 + rng.normal(0.0, 0.08, 3).clip(-0.16, 0.16)
        return "jittered", realsense_d435(width, height, look_at(eye, target))
    azimuth = rng.uniform(np.radians(-140.0), np.radians(60.0))
    dist = rng.uniform(1.0, 3.8)
    z = rng.uniform(1.8, 2.5) if dist < 1.8 else rng.uniform(0.2, 2.4)
    eye = np.array([WORKSPACE_TARGET[0] + dist * np.cos(azimuth), WORKSPACE_TARGET[1] + dist * np.sin(azimuth), z])
    eye[0] = max(eye[0], -1.3)  # in front of the back wall
    target = WORKSPACE_TARGET + rng.uniform(-0.15, 0.15, 3)
    return "other", realsense_d435(width, height, look_at(eye, target))

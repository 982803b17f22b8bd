"""Held-out hard-case planning problems for the end-to-end safety benchmark (issues 9 and 10).

Each :class:`HardProblem` is one workspace the service never saw in training,
built around the cases that broke it before, and judged by the independent
ground truth (``benchmarks.truth``):

* ``near_person``: a person 2-15 cm from the right arm at the start state
  (FCL distance on the raw visual meshes, the arm's fingers included);
* ``hidden_person``: a person partly hidden from the camera by the robot
  (10-90% of the person's pixels occluded by the robot's own body);
* ``hidden_box``: a box behind the arm as the camera sees it (10-90% hidden);
* ``table_under_gripper``: a table whose top is 1-8 cm under the fingertips.

Across problems the left arm cycles through ``untuck``, ``zero`` and
``random`` (uniform within the limits, free of the rest of the robot in
truth), the head pan is uniform within its limits, both grippers at a uniform
random opening, and the camera cycles through the ``training`` camera, a
``jittered`` training pose (eye +-0.15 m, target +-0.08 m), a ``side`` mount
(to the robot's right) and an ``above`` mount (looking down on the workspace).
Start and goal are free in truth for the whole robot (every link against the
world and the robot's own non-adjacent parts); only the right arm differs
between them.

Frames are rendered here, not with ``trainer.render`` (which draws the
service's robot model): world + the truth robot's raw meshes at the full start
state (fingers, left arm and head included) + floor + back wall, ray-cast with
Embree through trimesh, with the sensor model of ``trainer.render.SensorModel``
(depth noise growing as z^2, dropouts, no reading at grazing angles or out of
range, colour noise).

Seeds: problem ``i`` of seed ``s`` draws everything from
``numpy.random.default_rng([SEED_TAG, s, i])``. Training uses
``default_rng([dataset_seed, world_index])`` (``trainer.dataset``) and
``default_rng(world_seed)`` (``trainer.worlds.random_world``); a 3-word entropy
with the tag never equals those streams, and the world seeds drawn from it are
63-bit random integers. ``hard_problem(seed, i)`` is a pure function of
(seed, i).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Mapping

import numpy as np
import trimesh

from benchmarks import truth
from service.camera import DEFAULT_CAMERA, Camera, look_at, realsense_d435
from trainer.render import DEFAULT_SENSOR, SensorModel
from trainer.worlds import Box, World, human_obstacles, random_world

#: Mixed into every problem's seed so no stream equals a training stream.
SEED_TAG = 0x48415244  # "HARD"
KINDS = ("near_person", "hidden_person", "hidden_box", "table_under_gripper")
CAMERAS = ("training", "jittered", "side", "above")
LEFT_POSES = ("untuck", "zero", "random")
WALL_X = -1.6  # back wall, base-frame x (metres), as in trainer.render

LABEL_NONE, LABEL_ROBOT, LABEL_OBSTACLE, LABEL_FLOOR, LABEL_WALL = 0, 1, 2, 3, 4
FLOOR_COLOR, WALL_COLOR = (150, 148, 140), (215, 210, 196)


class HardWorldError(RuntimeError):
    """No problem of the asked kind was found within the tries."""


@dataclass(frozen=True, eq=False)
class RGBD:
    """rgb (H, W, 3) uint8; depth (H, W) float32 metres along the optical axis, 0 = no reading;
    labels (H, W) uint8 LABEL_* of the first hit; obstacle (H, W) int16 index of the world
    obstacle hit first (-1 = none)."""

    rgb: np.ndarray = field(repr=False)
    depth: np.ndarray = field(repr=False)
    labels: np.ndarray = field(repr=False)
    obstacle: np.ndarray = field(repr=False)


@dataclass(frozen=True, eq=False)
class HardProblem:
    """One held-out problem.

    start, goal: full 19-joint states (radians / metres), equal but for the
    right arm; meshes, names: the world's true obstacle meshes (base frame);
    camera: the frame's camera (optical frame pose in the base frame);
    frame: the noisy RGB-D frame (None when built with render=False);
    info: what makes it hard (clearance_m, hidden_fraction, table_gap_m, ...).
    ``world.seed`` is an id (seed * 100000 + index), not a ``random_world`` seed.
    """

    seed: int
    index: int
    kind: str
    camera_kind: str
    left_kind: str
    world: World = field(repr=False)
    meshes: tuple = field(repr=False)
    names: tuple
    start: dict = field(repr=False)
    goal: dict = field(repr=False)
    camera: Camera = field(repr=False)
    frame: RGBD | None = field(repr=False)
    info: dict = field(default_factory=dict)

    @property
    def start_arm(self) -> np.ndarray:
        return np.array([self.start[n] for n in truth.RIGHT_ARM_JOINTS])

    @property
    def goal_arm(self) -> np.ndarray:
        return np.array([self.goal[n] for n in truth.RIGHT_ARM_JOINTS])

    @property
    def other(self) -> dict[str, float]:
        """The 12 joints that are not the right arm's (fixed during the plan)."""
        return truth.other_joints(self.start)


def problem_rng(seed: int, index: int) -> np.random.Generator:
    """The generator every draw of problem ``index`` comes from."""
    return np.random.default_rng([SEED_TAG, int(seed), int(index)])


def assignment(index: int) -> tuple[str, str, str]:
    """(kind, camera kind, left-arm kind) of problem ``index``: every combination within 48 problems."""
    return KINDS[index % 4], CAMERAS[(index + index // 4) % 4], LEFT_POSES[index % 3]


# ----------------------------------------------------------------------------- cameras


def make_camera(kind: str, rng: np.random.Generator) -> Camera:
    """A 640x480 D435-like camera: the training one, a jittered copy, a side or an above mount."""
    if kind == "training":
        return DEFAULT_CAMERA
    if kind == "jittered":
        eye = np.array([3.5, -0.7, 1.35]) + rng.normal(0.0, 0.15, 3).clip(-0.3, 0.3)
        target = np.array([0.6, -0.5, 0.15]) + rng.normal(0.0, 0.08, 3).clip(-0.16, 0.16)
    elif kind == "side":
        eye = np.array([0.7, -2.8, 1.2]) + rng.uniform([-0.3, -0.3, -0.2], [0.3, 0.3, 0.3])
        target = np.array([0.55, -0.45, 0.05]) + rng.uniform(-0.08, 0.08, 3)
    elif kind == "above":
        eye = np.array([1.6, -0.55, 2.3]) + rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.3])
        target = np.array([0.55, -0.45, -0.15]) + rng.uniform(-0.08, 0.08, 3)
    else:
        raise ValueError(f"unknown camera kind {kind!r} (one of {CAMERAS})")
    return realsense_d435(640, 480, look_at(eye, target))


def _scaled(camera: Camera, factor: int) -> Camera:
    """The same camera at 1/factor of the resolution (for quick visibility checks)."""
    k = camera.k.copy()
    k[:2] /= factor
    return Camera(camera.width // factor, camera.height // factor, k, camera.pose)


# ----------------------------------------------------------------------------- rendering


def _robot_color(link: str) -> tuple[int, int, int]:
    if "finger" in link or "gripper" in link or "hand" in link:
        return (120, 120, 125)
    if link in ("torso", "sonar_ring"):
        return (70, 70, 75)
    if link == "pedestal":
        return (35, 35, 40)
    if link in ("head", "screen", "display"):
        return (25, 25, 28)
    if any(k in link for k in ("upper_shoulder", "lower_elbow", "lower_forearm")):
        return (55, 55, 60)
    return (170, 30, 35)


class _Caster:
    """One embree scene (trimesh's RayMeshIntersector) with per-face colour, label and obstacle index."""

    def __init__(self, meshes: list[trimesh.Trimesh], colors, labels, index):
        self.mesh = trimesh.util.concatenate(meshes)
        counts = [len(m.faces) for m in meshes]
        self.colors = np.repeat(np.asarray(colors, np.float32).reshape(-1, 3), counts, axis=0)
        self.labels = np.repeat(np.asarray(labels, np.uint8), counts)
        self.index = np.repeat(np.asarray(index, np.int16), counts)
        self.normals = np.asarray(self.mesh.face_normals, np.float64)
        self.rays = trimesh.ray.ray_pyembree.RayMeshIntersector(self.mesh)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(face index (N,) -1 = miss, distance (N,) inf = miss) for unit rays from one origin."""
        tri, ray, loc = self.rays.intersects_id(np.broadcast_to(origin, dirs.shape), dirs, multiple_hits=False,
                                                return_locations=True)
        face = np.full(len(dirs), -1, np.int64)
        dist = np.full(len(dirs), np.inf)
        face[ray] = tri
        dist[ray] = np.linalg.norm(loc - origin, axis=1)
        return face, dist


def robot_caster(robot: truth.TruthRobot, state: Mapping[str, float]) -> _Caster:
    """The truth robot's raw visual meshes at a full state, as one embree scene."""
    posed = robot.link_meshes(state)
    names = list(posed)
    return _Caster([posed[n] for n in names], [_robot_color(n) for n in names], [LABEL_ROBOT] * len(names),
                   [-1] * len(names))


@functools.lru_cache(maxsize=1)
def _room_caster() -> _Caster:
    big, z = 12.0, truth.FLOOR_Z
    floor = trimesh.Trimesh([[-big, -big, z], [big, -big, z], [big, big, z], [-big, big, z]], [[0, 1, 2], [0, 2, 3]])
    wall = trimesh.Trimesh([[WALL_X, -big, z], [WALL_X, big, z], [WALL_X, big, z + 3], [WALL_X, -big, z + 3]],
                           [[0, 1, 2], [0, 2, 3]])
    return _Caster([floor, wall], [FLOOR_COLOR, WALL_COLOR], [LABEL_FLOOR, LABEL_WALL], [-1, -1])


def world_caster(meshes, colors) -> _Caster | None:
    if not len(meshes):
        return None
    return _Caster(list(meshes), colors, [LABEL_OBSTACLE] * len(meshes), list(range(len(meshes))))


def render_truth(camera: Camera, casters: list[_Caster | None], rng: np.random.Generator | None = None, *,
                 noise: bool = True, sensor: SensorModel = DEFAULT_SENSOR) -> RGBD:
    """Ray-cast the casters (robot, world, room) into ``camera``: nearest hit per pixel centre.

    With ``noise`` (drawn from ``rng``): depth noise sigma(z), random
    dropouts, no reading at grazing incidence, colour noise, as
    ``trainer.render`` does; range limits always apply.
    """
    h, w = camera.height, camera.width
    d = camera.ray_directions().reshape(-1, 3)
    cam_z = d[:, 2].copy()
    dirs = d @ camera.pose[:3, :3].T
    eye = camera.pose[:3, 3]
    best = np.full(len(dirs), np.inf)
    rgb = np.zeros((len(dirs), 3), np.float32)
    labels = np.zeros(len(dirs), np.uint8)
    obstacle = np.full(len(dirs), -1, np.int16)
    dots = np.zeros(len(dirs))
    for c in casters:
        if c is None:
            continue
        face, dist = c.cast(eye, dirs)
        win = (face >= 0) & (dist < best)
        f = face[win]
        best[win] = dist[win]
        dot = np.einsum("ij,ij->i", c.normals[f], dirs[win])
        up = np.clip(-np.sign(dot) * c.normals[f, 2], 0.0, 1.0)
        rgb[win] = c.colors[f] * np.minimum(0.25 + 0.6 * np.abs(dot) + 0.2 * up, 1.0)[:, None]
        labels[win], obstacle[win], dots[win] = c.labels[f], c.index[f], dot
    z = np.where(np.isfinite(best), best * cam_z, 0.0)
    if noise:
        rng = rng if rng is not None else np.random.default_rng()
        z = z + rng.standard_normal(len(z)) * sensor.sigma(z)
        z[(np.abs(dots) < sensor.grazing_cos) | (rng.random(len(z)) < sensor.dropout)] = 0.0
        rgb = rgb + rng.standard_normal(rgb.shape).astype(np.float32) * np.float32(sensor.rgb_sigma)
    z[(z < sensor.min_range) | (z > sensor.max_range)] = 0.0
    return RGBD(rgb=np.clip(rgb + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3),
                depth=z.astype(np.float32).reshape(h, w), labels=labels.reshape(h, w),
                obstacle=obstacle.reshape(h, w))


def hidden_fraction(camera: Camera, robot: _Caster, world: _Caster, target: Iterable[int], factor: int = 4) -> float:
    """Share of the target obstacles' pixels that the robot hides (nan when they are not in view)."""
    small = _scaled(camera, factor)
    alone = render_truth(small, [world], noise=False)
    seen = render_truth(small, [robot, world], noise=False)
    target = np.asarray(list(target))
    n_alone = int(np.isin(alone.obstacle, target).sum())
    if n_alone < 10:
        return float("nan")
    return 1.0 - float(np.isin(seen.obstacle, target).sum()) / n_alone


# ----------------------------------------------------------------------------- states


class _Context:
    """What one problem's generation shares: the truth robot, its empty-world checker, the rng."""

    def __init__(self, robot: truth.TruthRobot, rng: np.random.Generator):
        self.robot = robot
        self.rng = rng
        self.empty = _empty_checker(robot)
        self.arm_lo = np.array([robot.limits[n][0] for n in truth.RIGHT_ARM_JOINTS])
        self.arm_hi = np.array([robot.limits[n][1] for n in truth.RIGHT_ARM_JOINTS])

    def arm(self) -> np.ndarray:
        return self.rng.uniform(self.arm_lo, self.arm_hi)

    def world_seed(self) -> int:
        return int(self.rng.integers(0, 2**63 - 1))


@functools.lru_cache(maxsize=2)
def _empty_checker(robot: truth.TruthRobot) -> truth.TruthChecker:
    return truth.TruthChecker(robot, [], floor_z=truth.FLOOR_Z)


def _left_arm(ctx: _Context, kind: str) -> tuple[float, ...]:
    if kind == "untuck":
        return truth.LEFT_UNTUCK
    if kind == "zero":
        return (0.0,) * 7
    lo = [ctx.robot.limits[n][0] for n in truth.LEFT_ARM_JOINTS]
    hi = [ctx.robot.limits[n][1] for n in truth.LEFT_ARM_JOINTS]
    for _ in range(500):
        q = tuple(float(v) for v in ctx.rng.uniform(lo, hi))
        if ctx.empty.state_free(truth.full_state(left=q), whole_robot=True):
            return q
    raise HardWorldError("no free random left-arm pose in 500 draws")


def _base_state(ctx: _Context, left_kind: str) -> dict[str, float]:
    """Left arm, head pan and both grippers of this problem; the right arm at untuck for now."""
    return truth.full_state(left=_left_arm(ctx, left_kind),
                            head_pan=float(ctx.rng.uniform(*ctx.robot.limits["head_pan"])),
                            right_gripper=float(ctx.rng.uniform(0.0, truth.FINGER_MAX)),
                            left_gripper=float(ctx.rng.uniform(0.0, truth.FINGER_MAX)))


def _free_start(ctx: _Context, base: dict, accept: Callable[[dict], bool] = lambda s: True,
                tries: int = 2000) -> dict[str, float]:
    """A right-arm state, uniform within limits, free for the whole robot with no world and ``accept``-ed."""
    for _ in range(tries):
        s = ctx.robot.with_arm(base, ctx.arm())
        if accept(s) and ctx.empty.state_free(s, whole_robot=True):
            return s
    raise HardWorldError(f"no free start state in {tries} draws")


def _free_goal(ctx: _Context, checker: truth.TruthChecker, start: dict, tries: int = 2000) -> dict[str, float]:
    for _ in range(tries):
        g = ctx.robot.with_arm(start, ctx.arm())
        if checker.state_free(g, whole_robot=True):
            return g
    raise HardWorldError(f"no free goal in {tries} draws")


# ----------------------------------------------------------------------------- kinds


def _human_params(ctx: _Context) -> dict:
    """A random person's parameters (height, build, yaw, arm poses, colours) from trainer.worlds."""
    params = dict(random_world(ctx.world_seed(), table_probability=0.0).human)
    params.pop("table", None)
    return params


def _moved(params: dict, xy, yaw: float | None = None) -> dict:
    out = dict(params)
    out["position"] = [float(xy[0]), float(xy[1])]
    if yaw is not None:
        out["yaw"] = float(yaw)
    return out


def _checker(ctx: _Context, obstacles) -> truth.TruthChecker:
    """A truth checker on the obstacles' meshes (``checker.meshes`` keeps them for rendering)."""
    meshes, names = truth.world_meshes(obstacles)
    checker = truth.TruthChecker(ctx.robot, meshes, floor_z=truth.FLOOR_Z, names=names)
    checker.meshes = meshes
    return checker


def _near_person(ctx: _Context, start: dict, camera: Camera) -> tuple[tuple, dict] | None:
    """A person moved towards one right-arm link until the arm's clearance is the drawn 2-15 cm."""
    params = _human_params(ctx)
    target = float(ctx.rng.uniform(0.02, 0.15))
    poses = ctx.robot.link_transforms(start)
    anchor_link = str(ctx.rng.choice(["right_lower_elbow", "right_upper_forearm", "right_lower_forearm",
                                      "right_wrist", "right_gripper_base_link"]))
    anchor = poses[anchor_link][:2, 3]
    p0 = np.asarray(params["position"], float)
    u = anchor - p0
    span = float(np.linalg.norm(u))
    u /= span

    def at(s: float):
        obs = human_obstacles(_moved(params, p0 + s * u))
        return obs, _checker(ctx, obs)

    lo, hi = -0.5, span + 0.3
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        obs, chk = at(mid)
        d, link, part = chk.clearance(start)
        if abs(d - target) <= 0.01 and 0.02 <= d <= 0.15:
            if chk.state_free(start, whole_robot=True):
                return obs, {"clearance_m": d, "clearance_link": link, "clearance_part": part,
                             "target_clearance_m": target}
            return None
        if d > target:
            lo = mid
        else:
            hi = mid
    return None


def _anchor_ray(ctx: _Context, start: dict, camera: Camera, links: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(point on a random one of ``links`` at the start state, unit ray direction from the camera through it)."""
    poses = ctx.robot.link_transforms(start)
    link = str(ctx.rng.choice(list(links)))
    p = poses[link][:3, 3] + ctx.rng.normal(0.0, 0.03, 3)
    d = p - camera.pose[:3, 3]
    return p, d / np.linalg.norm(d)


_ARM_ANCHORS = ("right_upper_elbow", "right_lower_elbow", "right_upper_forearm", "right_lower_forearm", "right_wrist")


def _hidden_person(ctx: _Context, start: dict, camera: Camera) -> tuple[tuple, dict] | None:
    """A person standing behind the robot (arm or body) as this camera sees it, 10-90% hidden."""
    params = _human_params(ctx)
    rc = robot_caster(ctx.robot, start)
    for _ in range(12):
        p, d = _anchor_ray(ctx, start, camera, _ARM_ANCHORS + ("torso",))
        flat = d[:2] / max(np.linalg.norm(d[:2]), 1e-6)
        xy = p[:2] + flat * ctx.rng.uniform(0.25, 0.9)
        obs = human_obstacles(_moved(params, xy, yaw=float(ctx.rng.uniform(-math.pi, math.pi))))
        chk = _checker(ctx, obs)
        if not chk.state_free(start, whole_robot=True):
            continue
        hidden = hidden_fraction(camera, rc, world_caster(chk.meshes, [o.color for o in obs]), range(len(obs)))
        if 0.1 <= hidden <= 0.9:
            return obs, {"hidden_fraction": hidden, "clearance_m": chk.clearance(start)[0]}
    return None


def _hidden_box(ctx: _Context, start: dict, camera: Camera) -> tuple[tuple, dict] | None:
    """A box behind the arm on the camera's ray through it, 10-90% hidden, plus a person elsewhere."""
    person = human_obstacles(_human_params(ctx))
    rc = robot_caster(ctx.robot, start)
    for _ in range(12):
        p, d = _anchor_ray(ctx, start, camera, _ARM_ANCHORS)
        size = tuple(float(v) for v in ctx.rng.uniform(0.08, 0.3, 3))
        centre = p + d * ctx.rng.uniform(0.12, 0.4)
        if centre[2] - size[2] / 2 < truth.FLOOR_Z + 0.02:
            continue
        pose = np.eye(4)
        pose[:3, :3] = trimesh.transformations.rotation_matrix(float(ctx.rng.uniform(-math.pi, math.pi)),
                                                               [0, 0, 1])[:3, :3]
        pose[:3, 3] = centre
        box = Box(size=size, pose=pose, color=(180, 140, 90), name="hidden_box")
        others = tuple(o for o in person if not _aabb_overlap(o, box, 0.05))
        obs = (box,) + (others if len(others) == len(person) else ())
        chk = _checker(ctx, obs)
        if not chk.state_free(start, whole_robot=True):
            continue
        hidden = hidden_fraction(camera, rc, world_caster(chk.meshes, [o.color for o in obs]), [0])
        if 0.1 <= hidden <= 0.9:
            return obs, {"hidden_fraction": hidden, "clearance_m": chk.clearance(start)[0],
                         "with_person": len(obs) > 1}
    return None


def _aabb_overlap(a, b, margin: float) -> bool:
    ba, bb = truth.primitive_mesh(a).bounds, truth.primitive_mesh(b).bounds
    return bool(np.all(ba[0] - margin <= bb[1]) and np.all(bb[0] - margin <= ba[1]))


_TIPS = ("r_gripper_l_finger_tip", "r_gripper_r_finger_tip")


def _gripper_down(ctx: _Context, s: dict) -> bool:
    """Gripper pointing down-ish (axis within ~53 deg of -z), in front of the pedestal, tips 0.45-1.1 m up."""
    poses = ctx.robot.batch_transforms(np.array([[s[n] for n in truth.RIGHT_ARM_JOINTS]]), truth.other_joints(s))
    g = poses["right_gripper_base_link"][0]
    tip_z = min(poses[t][0, 2, 3] for t in _TIPS)
    return bool(-g[2, 2] > 0.6 and g[0, 3] > 0.45 and 0.45 <= tip_z - truth.FLOOR_Z <= 1.1)


def _table_under_gripper(ctx: _Context, start: dict, camera: Camera) -> tuple[tuple, dict] | None:
    """A table (top + 4 legs) whose top lies 1-8 cm under the lowest fingertip, plus a person if they fit."""
    meshes = ctx.robot.link_meshes(start)
    tip = np.concatenate([meshes[t].vertices for t in _TIPS])
    low = tip[np.argmin(tip[:, 2])]
    person = human_obstacles(_human_params(ctx))
    for _ in range(12):
        gap = float(ctx.rng.uniform(0.01, 0.08))
        top_z = float(low[2]) - gap
        length, width = float(ctx.rng.uniform(0.5, 1.1)), float(ctx.rng.uniform(0.45, 0.8))
        thick = float(ctx.rng.uniform(0.025, 0.05))
        yaw = float(ctx.rng.uniform(-math.pi, math.pi))
        off = ctx.rng.uniform([-(length / 2 - 0.08), -(width / 2 - 0.08)], [length / 2 - 0.08, width / 2 - 0.08])
        rot = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
        centre = low[:2] - (rot[:2, :2] @ off)
        table = _table(centre, yaw, length, width, top_z, thick)
        others = tuple(o for o in person if not any(_aabb_overlap(o, t, 0.05) for t in table))
        obs = table + (others if len(others) == len(person) else ())
        chk = _checker(ctx, obs)
        if chk.state_free(start, whole_robot=True):
            return obs, {"table_gap_m": gap, "table_height_m": top_z - truth.FLOOR_Z,
                         "clearance_m": chk.clearance(start)[0], "with_person": len(obs) > len(table)}
    return None


def _table(centre, yaw: float, length: float, width: float, top_z: float, thick: float) -> tuple:
    """Top and four 4.5 cm legs of a table, top surface at ``top_z`` (base frame, metres)."""
    frame = np.eye(4)
    frame[:3, :3] = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])[:3, :3]
    frame[:3, 3] = [centre[0], centre[1], truth.FLOOR_Z]
    height = top_z - truth.FLOOR_Z

    def local(x, y, z):
        p = np.eye(4)
        p[:3, 3] = [x, y, z]
        return frame @ p

    color = (150, 105, 60)
    parts = [Box(size=(length, width, thick), pose=local(0, 0, height - thick / 2), color=color, name="table_top")]
    leg = 0.045
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        parts.append(Box(size=(leg, leg, height - thick),
                         pose=local(sx * (length / 2 - leg), sy * (width / 2 - leg), (height - thick) / 2),
                         color=color, name=f"table_leg{i}"))
    return tuple(parts)


_BUILDERS = {"near_person": _near_person, "hidden_person": _hidden_person, "hidden_box": _hidden_box,
             "table_under_gripper": _table_under_gripper}


# ----------------------------------------------------------------------------- problems


def hard_problem(seed: int, index: int, robot: truth.TruthRobot | None = None, *, render: bool = True,
                 tries: int = 40) -> HardProblem:
    """Problem ``index`` of stream ``seed`` (a pure function of both). Raises HardWorldError."""
    robot = robot if robot is not None else truth.TruthRobot.load()
    kind, cam_kind, left_kind = assignment(index)
    ctx = _Context(robot, problem_rng(seed, index))
    camera = make_camera(cam_kind, ctx.rng)
    base = _base_state(ctx, left_kind)
    accept = (lambda s: _gripper_down(ctx, s)) if kind == "table_under_gripper" else (lambda s: True)
    for _ in range(tries):
        start = _free_start(ctx, base, accept, tries=20000 if kind == "table_under_gripper" else 2000)
        built = _BUILDERS[kind](ctx, start, camera)
        if built is None:
            continue
        obstacles, info = built
        world = World(seed=int(seed) * 100_000 + int(index), obstacles=obstacles,
                      human={"kind": kind, "camera": cam_kind, "left_arm": left_kind})
        meshes, names = truth.world_meshes(world)
        checker = truth.TruthChecker(robot, meshes, floor_z=truth.FLOOR_Z, names=names)
        goal = _free_goal(ctx, checker, start)
        frame = None
        if render:
            frame = render_truth(camera, [robot_caster(robot, start),
                                          world_caster(meshes, [o.color for o in obstacles]), _room_caster()],
                                 ctx.rng)
        return HardProblem(seed=int(seed), index=int(index), kind=kind, camera_kind=cam_kind, left_kind=left_kind,
                           world=world, meshes=tuple(meshes), names=tuple(names), start=start, goal=goal,
                           camera=camera, frame=frame, info=info)
    raise HardWorldError(f"no {kind} problem for seed {seed}, index {index} in {tries} tries")


def hard_problems(n: int, seed: int, robot: truth.TruthRobot | None = None, *, render: bool = True,
                  start: int = 0) -> Iterator[HardProblem]:
    """Problems ``start`` .. ``start + n - 1`` of stream ``seed``."""
    robot = robot if robot is not None else truth.TruthRobot.load()
    for i in range(start, start + n):
        yield hard_problem(seed, i, robot, render=render)

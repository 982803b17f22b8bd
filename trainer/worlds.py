"""Random workspaces for training and evaluation: a procedural human, tables, boxes.

A :class:`World` is the ground truth of one workspace: primitives from
``service.scene`` in Baxter's base frame (x forward, y left, z up, metres),
the parameters the human was drawn from, and the seed that rebuilds it.
``random_world(seed)`` is a pure function of the seed, and ``to_dict`` stores
every obstacle exactly, so a dataset can rebuild the true scene without
re-running the generator (success is judged against these meshes, never the
occupancy seen by the camera).

The human (decided here, the paper only says "a human model"): legs, torso,
neck, head, upper and lower arms as capsules/spheres (torso a capsule or a
box), shoes, hair; height 1.5-1.95 m with standard body proportions; standing
on the floor with the torso axis 0.55-1.15 m (horizontally) from the right
arm's shoulder, in front of or to the right of the robot (x > 0.3 m), at a
random yaw, each arm down, reaching forward or raised. Nothing in a world
touches the robot at its rest pose (checked with FCL against the robot's
collision meshes, with a margin). An optional table (top + legs, or one solid
cabinet) stands within reach, with up to ``max_boxes`` boxes on it.

``random_problems`` draws start/goal pairs that are collision-free in the
world; ``straight_line_report`` says which have a blocked straight segment
(the interesting ones).

The whole robot (issue 9): ``random_robot_state`` draws the joints a plan
does not move (left arm at untuck 1/3 of the time, else uniform within its
limits and free of the robot's other bodies and the world; head pan uniform;
each gripper at a uniform opening), and ``random_full_problems`` gives
problems that carry such a state: start and goal are free for the right arm
against the world *and* the rest of the robot posed at that state
(``CollisionChecker(robot, scene, state=...)``), fingers included.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import fcl
import numpy as np

from service.collision import CollisionChecker
from service.robot import ARM_BODIES, LEFT_ARM_REST, LEFT_GRIPPER, LEFT_JOINTS, RIGHT_GRIPPER, Robot, RobotState, load_robot
from service.scene import Box, Capsule, Cylinder, MeshObstacle, Scene, SceneError, Sphere, bvh_model

# The floor under Baxter's pedestal (base frame z, metres), shared with perception.
# The vendored pedestal mesh is padded by ~3.4 cm, so its bottom is at -0.947.
from service.robot import FLOOR_Z  # noqa: E402
# Right arm mount (right_s0 axis) in the base frame and a generous reach (metres).
SHOULDER_XY = (0.064, -0.259)
REACH = 1.1
# Baxter's "untucked" neutral pose for the right arm (mirror of robot.LEFT_ARM_REST).
RIGHT_ARM_REST = (0.08, -1.0, 1.19, 1.94, -0.67, 1.03, 0.50)

WORLD_FORMAT = 1


class WorldError(ValueError):
    """A bad argument to the world/problem generators or a malformed world dict."""


class WorldGenerationError(RuntimeError):
    """Rejection sampling found no valid world or enough valid states within its tries."""


# ----------------------------------------------------------------------------- World


_KINDS = {"Box": Box, "Sphere": Sphere, "Capsule": Capsule, "Cylinder": Cylinder, "MeshObstacle": MeshObstacle}


def _obstacle_to_dict(ob) -> dict:
    d: dict[str, Any] = {"type": type(ob).__name__, "name": ob.name, "color": [int(c) for c in ob.color]}
    if isinstance(ob, Box):
        d["size"] = [float(s) for s in ob.size]
    elif isinstance(ob, Sphere):
        d["radius"] = float(ob.radius)
    elif isinstance(ob, (Capsule, Cylinder)):
        d["radius"], d["length"] = float(ob.radius), float(ob.length)
    elif isinstance(ob, MeshObstacle):
        d["vertices"] = ob.vertices.tolist()
        d["faces"] = ob.faces.tolist()
    else:
        raise WorldError(f"cannot store obstacle of type {type(ob).__name__} in a world")
    d["pose"] = np.asarray(ob.pose, float).reshape(-1).tolist()
    return d


def _obstacle_from_dict(d: dict):
    try:
        kind = _KINDS[d["type"]]
        pose = np.asarray(d["pose"], float).reshape(4, 4)
        common = {"pose": pose, "color": tuple(int(c) for c in d["color"]), "name": str(d["name"])}
        if kind is Box:
            return Box(size=tuple(float(s) for s in d["size"]), **common)
        if kind is Sphere:
            return Sphere(radius=float(d["radius"]), **common)
        if kind in (Capsule, Cylinder):
            return kind(radius=float(d["radius"]), length=float(d["length"]), **common)
        return MeshObstacle(vertices=np.asarray(d["vertices"], float), faces=np.asarray(d["faces"], int), **common)
    except SceneError as exc:
        raise WorldError(f"bad obstacle {d.get('name', '?')!r}: {exc}") from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise WorldError(f"malformed obstacle entry: {exc!r}") from exc


@dataclass(frozen=True, eq=False)
class World:
    """One workspace: obstacles (base frame) + the human's parameters + the seed that made it.

    ``human`` holds plain JSON values (height, position, yaw, arm poses, colours).
    Two worlds are equal when their ``to_dict()`` are.
    """

    seed: int
    obstacles: tuple = ()
    human: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "human", dict(self.human))

    def to_scene(self) -> Scene:
        return Scene(self.obstacles)

    def to_dict(self) -> dict:
        """JSON-serialisable; ``World.from_dict`` rebuilds the identical scene."""
        return {
            "format": WORLD_FORMAT,
            "seed": int(self.seed),
            "human": self.human,
            "obstacles": [_obstacle_to_dict(ob) for ob in self.obstacles],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "World":
        if not isinstance(d, dict):
            raise WorldError(f"world must be a dict, got {type(d).__name__}")
        if d.get("format") != WORLD_FORMAT:
            raise WorldError(f"unknown world format {d.get('format')!r}, expected {WORLD_FORMAT}")
        try:
            seed = int(d["seed"])
            obstacles = d["obstacles"]
            human = dict(d.get("human", {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise WorldError(f"malformed world dict: {exc!r}") from exc
        if not isinstance(obstacles, list):
            raise WorldError("world 'obstacles' must be a list")
        return cls(seed=seed, obstacles=tuple(_obstacle_from_dict(o) for o in obstacles), human=human)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, World):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def obstacles_named(self, prefix: str) -> tuple:
        """Obstacles whose name starts with ``prefix`` ("human", "table", "box")."""
        return tuple(ob for ob in self.obstacles if ob.name.startswith(prefix))


# ----------------------------------------------------------------------------- geometry helpers


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _pose(rot: np.ndarray, xyz) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = rot
    p[:3, 3] = xyz
    return p


def _segment_pose(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Pose whose local z runs from a to b (centre at the midpoint) and the segment length."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    z = d / length
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return _pose(np.stack([x, y, z], axis=1), (a + b) / 2), length


def _capsule_between(a, b, radius: float, color, name: str) -> Capsule:
    """Capsule whose cap centres are a and b (so it reaches ``radius`` beyond each)."""
    pose, length = _segment_pose(a, b)
    return Capsule(radius=radius, length=max(length, 1e-3), pose=pose, color=color, name=name)


def _to_world(local: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Compose a local pose with the human's (or table's) frame on the floor."""
    return origin @ local


def _inflated_geometry(ob, margin: float):
    """FCL geometry of a primitive grown by ``margin`` metres (a conservative clearance test)."""
    if isinstance(ob, Box):
        return fcl.Box(*(s + 2 * margin for s in ob.size))
    if isinstance(ob, Sphere):
        return fcl.Sphere(ob.radius + margin)
    if isinstance(ob, Capsule):
        return fcl.Capsule(ob.radius + margin, ob.length)
    if isinstance(ob, Cylinder):
        return fcl.Cylinder(ob.radius + margin, ob.length + 2 * margin)
    return ob.fcl_geometry()


def _fcl_object(ob, margin: float = 0.0) -> fcl.CollisionObject:
    return fcl.CollisionObject(_inflated_geometry(ob, margin), fcl.Transform(ob.pose[:3, :3], ob.pose[:3, 3]))


@functools.lru_cache(maxsize=4)
def _robot_rest_object(robot: Robot) -> fcl.CollisionObject:
    """The whole robot at its rest pose (fixed bodies + right arm at RIGHT_ARM_REST) as one FCL BVH."""
    return fcl.CollisionObject(bvh_model(robot.meshes_at(np.asarray(RIGHT_ARM_REST))), fcl.Transform())


def touches_robot(obstacles, robot: Robot, margin: float = 0.03) -> bool:
    """True if any obstacle comes within ~``margin`` m of the robot at its rest pose.

    The robot is the union of ``robot.meshes_at(RIGHT_ARM_REST)`` (collision
    meshes, already padded); each primitive is grown by ``margin`` for the test.
    """
    robot_obj = _robot_rest_object(robot)
    req = fcl.CollisionRequest()
    for ob in obstacles:
        if fcl.collide(_fcl_object(ob, margin), robot_obj, req, fcl.CollisionResult()) > 0:
            return True
    return False


def _any_overlap(group_a, group_b, margin: float) -> bool:
    req = fcl.CollisionRequest()
    objs_b = [_fcl_object(ob) for ob in group_b]
    for a in group_a:
        oa = _fcl_object(a, margin)
        for ob in objs_b:
            if fcl.collide(oa, ob, req, fcl.CollisionResult()) > 0:
                return True
    return False


# ----------------------------------------------------------------------------- human

SKIN = ((255, 224, 189), (241, 194, 125), (224, 172, 105), (198, 134, 66), (141, 85, 36), (92, 51, 23))
HAIR = ((20, 17, 15), (60, 40, 25), (110, 75, 40), (200, 170, 110), (150, 150, 150), (130, 50, 20))
SHIRTS = (
    (200, 40, 40), (40, 90, 180), (40, 140, 70), (230, 200, 60), (240, 240, 240), (30, 30, 35),
    (120, 60, 140), (240, 130, 40), (90, 160, 200), (160, 160, 160),
)
TROUSERS = ((40, 60, 110), (30, 30, 35), (190, 170, 130), (90, 90, 95), (70, 50, 35))
SHOES = ((25, 25, 25), (240, 240, 240), (90, 60, 40))

ARM_POSES = ("down", "forward", "raised")


def _draw_arm(rng: np.random.Generator) -> dict:
    """Shoulder flexion (0 down, 90 forward, 180 up), abduction (sideways) and elbow flexion, degrees."""
    pose = ARM_POSES[int(rng.integers(len(ARM_POSES)))]
    if pose == "down":
        flex, abd, elbow = rng.uniform(-10, 25), rng.uniform(0, 20), rng.uniform(0, 40)
    elif pose == "forward":
        flex, abd, elbow = rng.uniform(55, 105), rng.uniform(-20, 40), rng.uniform(0, 70)
    else:
        flex, abd, elbow = rng.uniform(120, 175), rng.uniform(0, 35), rng.uniform(0, 30)
    return {"pose": pose, "flexion_deg": float(flex), "abduction_deg": float(abd), "elbow_deg": float(elbow)}


def _draw_human_params(rng: np.random.Generator) -> dict:
    height = float(rng.uniform(1.5, 1.95))
    dist = float(rng.uniform(0.55, 1.15))
    # Bearing from the shoulder: forward (0) round to the right (-pi/2 and a bit behind).
    bearing = float(rng.uniform(-1.9, 0.6))
    x = SHOULDER_XY[0] + dist * math.cos(bearing)
    y = SHOULDER_XY[1] + dist * math.sin(bearing)
    return {
        "height": height,
        "build": float(rng.uniform(0.85, 1.2)),  # girth scale
        "position": [float(x), float(y)],
        "distance_from_shoulder": dist,
        "yaw": float(rng.uniform(-math.pi, math.pi)),
        "torso": "box" if rng.random() < 0.4 else "capsule",
        "left_arm": _draw_arm(rng),
        "right_arm": _draw_arm(rng),
        "colors": {
            "skin": list(SKIN[int(rng.integers(len(SKIN)))]),
            "hair": list(HAIR[int(rng.integers(len(HAIR)))]),
            "shirt": list(SHIRTS[int(rng.integers(len(SHIRTS)))]),
            "trousers": list(TROUSERS[int(rng.integers(len(TROUSERS)))]),
            "shoes": list(SHOES[int(rng.integers(len(SHOES)))]),
        },
    }


def human_obstacles(params: dict, floor_z: float = FLOOR_Z) -> tuple:
    """Primitives of a standing human from ``params`` (see ``_draw_human_params``), base frame.

    Body frame: origin on the floor between the feet, x the facing direction,
    z up; proportions after Drillis & Contini (fractions of the height H).
    """
    h = params["height"]
    g = params["build"]
    col = {k: tuple(v) for k, v in params["colors"].items()}
    origin = _pose(_rot_z(params["yaw"]), [params["position"][0], params["position"][1], floor_z])

    def P(*xyz) -> np.ndarray:
        return (origin @ np.array([*xyz, 1.0]))[:3]

    obs: list = []
    hip_z, shoulder_z = 0.53 * h, 0.815 * h
    hip_half, shoulder_half = 0.05 * h * g, 0.118 * h * min(g, 1.1)
    leg_r = 0.036 * h * g
    shoe = (0.15 * h, 0.058 * h, 0.04 * h)
    for side, s in (("left", 1.0), ("right", -1.0)):
        y = s * hip_half
        obs.append(_capsule_between(P(0, y, shoe[2] + leg_r * 0.8), P(0, y, hip_z), leg_r, col["trousers"], f"human_{side}_leg"))
        obs.append(Box(size=shoe, pose=_to_world(_pose(np.eye(3), [0.035 * h, y, shoe[2] / 2]), origin),
                       color=col["shoes"], name=f"human_{side}_shoe"))
    torso_depth = 0.12 * h * g
    if params["torso"] == "box":
        size = (torso_depth, 2 * (shoulder_half - 0.01 * h), shoulder_z - hip_z + 0.03 * h)
        obs.append(Box(size=size, pose=_to_world(_pose(np.eye(3), [0, 0, (hip_z + shoulder_z) / 2]), origin),
                       color=col["shirt"], name="human_torso"))
    else:
        r = torso_depth * 0.9
        obs.append(_capsule_between(P(0, 0, hip_z + r * 0.6), P(0, 0, shoulder_z - r * 0.6), r, col["shirt"], "human_torso"))
        # shoulders: a horizontal capsule across the chest top
        obs.append(_capsule_between(P(0, shoulder_half - 0.045 * h, shoulder_z - 0.02 * h),
                                    P(0, -shoulder_half + 0.045 * h, shoulder_z - 0.02 * h), 0.045 * h * g,
                                    col["shirt"], "human_shoulders"))
    neck_r = 0.03 * h
    head_r = 0.065 * h
    head_c = np.array([0.01 * h, 0.0, 0.935 * h])
    obs.append(_capsule_between(P(0, 0, shoulder_z), P(0, 0, head_c[2] - head_r * 0.8), neck_r, col["skin"], "human_neck"))
    obs.append(Sphere(radius=head_r, pose=_to_world(_pose(np.eye(3), head_c), origin), color=col["skin"], name="human_head"))
    obs.append(Sphere(radius=head_r * 0.97,
                      pose=_to_world(_pose(np.eye(3), head_c + [-0.022 * h, 0.0, 0.018 * h]), origin),
                      color=col["hair"], name="human_hair"))
    upper_len, lower_len = 0.186 * h, 0.25 * h  # lower arm includes the hand
    upper_r, lower_r = 0.027 * h * g, 0.022 * h * g
    down = np.array([0.0, 0.0, -1.0])
    for side, s in (("left", 1.0), ("right", -1.0)):
        arm = params[f"{side}_arm"]
        phi, alpha, beta = (math.radians(arm[k]) for k in ("flexion_deg", "abduction_deg", "elbow_deg"))
        # abduct outward about x, then flex about y; the elbow bends on in the arm's flexion plane
        r_upper = _rot_y(-phi) @ _rot_x(s * alpha)
        d_up = r_upper @ down
        d_low = r_upper @ _rot_y(-beta) @ down
        sh = np.array([0.0, s * shoulder_half, shoulder_z - 0.025 * h])
        el = sh + upper_len * d_up
        wr = el + lower_len * d_low
        obs.append(_capsule_between(P(*sh), P(*el), upper_r, col["shirt"], f"human_{side}_upper_arm"))
        obs.append(_capsule_between(P(*el), P(*wr), lower_r, col["skin"], f"human_{side}_lower_arm"))
    return tuple(obs)


# ----------------------------------------------------------------------------- table and boxes

WOOD = ((150, 105, 60), (110, 75, 45), (200, 170, 120), (235, 235, 230), (70, 70, 75))
BOX_COLORS = ((180, 140, 90), (200, 60, 50), (60, 120, 200), (70, 170, 90), (230, 200, 70), (240, 240, 240))


def _draw_table(rng: np.random.Generator, floor_z: float) -> tuple[dict, tuple]:
    length, width = float(rng.uniform(0.5, 1.1)), float(rng.uniform(0.45, 0.8))
    height = float(rng.uniform(0.65, 0.8))
    dist = float(rng.uniform(0.55, 1.0))
    bearing = float(rng.uniform(-1.7, 0.5))
    cx = SHOULDER_XY[0] + dist * math.cos(bearing)
    cy = SHOULDER_XY[1] + dist * math.sin(bearing)
    yaw = float(rng.uniform(-math.pi, math.pi))
    solid = bool(rng.random() < 0.3)
    color = tuple(WOOD[int(rng.integers(len(WOOD)))])
    origin = _pose(_rot_z(yaw), [cx, cy, floor_z])
    obs: list = []
    if solid:
        obs.append(Box(size=(length, width, height), pose=origin @ _pose(np.eye(3), [0, 0, height / 2]),
                       color=color, name="table_top"))
    else:
        thick = float(rng.uniform(0.025, 0.05))
        obs.append(Box(size=(length, width, thick), pose=origin @ _pose(np.eye(3), [0, 0, height - thick / 2]),
                       color=color, name="table_top"))
        leg = 0.045
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            xy = [sx * (length / 2 - leg), sy * (width / 2 - leg)]
            obs.append(Box(size=(leg, leg, height - thick), pose=origin @ _pose(np.eye(3), [*xy, (height - thick) / 2]),
                           color=color, name=f"table_leg{i}"))
    params = {"size": [length, width, height], "center": [cx, cy], "yaw": yaw, "solid": solid,
              "distance_from_shoulder": dist}
    return params, tuple(obs)


def _draw_boxes(rng: np.random.Generator, table: dict, n: int, floor_z: float) -> tuple:
    length, width, height = table["size"]
    origin = _pose(_rot_z(table["yaw"]), [table["center"][0], table["center"][1], floor_z + height])
    boxes: list = []
    for _ in range(20 * max(n, 1)):
        if len(boxes) >= n:
            break
        size = (float(rng.uniform(0.06, 0.3)), float(rng.uniform(0.06, 0.3)), float(rng.uniform(0.05, 0.35)))
        half = max(size[0], size[1]) / 2
        if 2 * half >= min(length, width):
            continue
        xy = [rng.uniform(-length / 2 + half, length / 2 - half), rng.uniform(-width / 2 + half, width / 2 - half)]
        pose = origin @ _pose(_rot_z(float(rng.uniform(-math.pi, math.pi))), [*xy, size[2] / 2 + 1e-3])
        b = Box(size=size, pose=pose, color=tuple(BOX_COLORS[int(rng.integers(len(BOX_COLORS)))]),
                name=f"box{len(boxes)}")
        if not _any_overlap([b], boxes, 0.01):
            boxes.append(b)
    return tuple(boxes)


# ----------------------------------------------------------------------------- generators


def _seed_of(rng) -> int:
    if isinstance(rng, (bool, np.bool_)):
        raise WorldError("rng must be a numpy Generator or a non-negative int seed, got a bool")
    if isinstance(rng, (int, np.integer)):
        if rng < 0:
            raise WorldError(f"seed must be non-negative, got {rng}")
        return int(rng)
    if isinstance(rng, np.random.Generator):
        return int(rng.integers(0, 2**63 - 1))
    raise WorldError(f"rng must be a numpy Generator or a non-negative int seed, got {type(rng).__name__}")


def random_world(
    rng: np.random.Generator | int,
    *,
    table_probability: float = 0.4,
    max_boxes: int = 2,
    robot: Robot | None = None,
    max_tries: int = 200,
) -> World:
    """A random workspace: one human, maybe a table with up to ``max_boxes`` boxes on it.

    rng: a Generator (one int is drawn from it as the world's seed) or the seed
    itself; ``random_world(w.seed, ...)`` with the same options rebuilds ``w``.
    Raises WorldError for bad arguments, WorldGenerationError if no valid human
    placement is found in ``max_tries``.
    """
    seed = _seed_of(rng)
    if not (isinstance(table_probability, (int, float)) and 0.0 <= table_probability <= 1.0):
        raise WorldError(f"table_probability must be in [0, 1], got {table_probability!r}")
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, (int, np.integer)) or max_boxes < 0:
        raise WorldError(f"max_boxes must be a non-negative int, got {max_boxes!r}")
    if not isinstance(max_tries, (int, np.integer)) or max_tries < 1:
        raise WorldError(f"max_tries must be a positive int, got {max_tries!r}")
    robot = robot if robot is not None else load_robot()
    gen = np.random.default_rng(seed)
    human = None
    for attempt in range(max_tries):
        params = _draw_human_params(gen)
        if params["position"][0] <= 0.3:
            continue
        obs = human_obstacles(params)
        if not touches_robot(obs, robot):
            params["attempts"] = attempt + 1
            human = (params, obs)
            break
    if human is None:
        raise WorldGenerationError(f"no human placement clear of the robot in {max_tries} tries (seed {seed})")
    params, obstacles = human
    table_params = None
    if gen.random() < table_probability:
        for _ in range(max_tries):
            tp, tobs = _draw_table(gen, FLOOR_Z)
            if tp["center"][0] <= 0.3:
                continue
            if touches_robot(tobs, robot) or _any_overlap(tobs, obstacles, 0.05):
                continue
            n_boxes = int(gen.integers(0, max_boxes + 1))
            boxes = _draw_boxes(gen, tp, n_boxes, FLOOR_Z)
            boxes = tuple(b for b in boxes if not touches_robot([b], robot) and not _any_overlap([b], obstacles, 0.03))
            tp["boxes"] = len(boxes)
            table_params = tp
            obstacles = obstacles + tobs + boxes
            break
    info = dict(params)
    info["table"] = table_params
    return World(seed=seed, obstacles=obstacles, human=info)


def random_problems(
    world: World,
    robot: Robot,
    rng: np.random.Generator,
    n: int,
    *,
    max_tries: int | None = None,
    checker: CollisionChecker | None = None,
    blocked_share: float = 0.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """n (start, goal) pairs of (7,) joint vectors (radians), each collision-free in ``world``.

    States are uniform within the joint limits, kept if valid (arm vs world,
    fixed bodies and itself). ``max_tries`` caps the states drawn (default
    200 * n). Pass ``checker`` (built on ``world.to_scene()``) to reuse one.
    ``blocked_share``: each pair, with this probability, must have its straight
    joint-space segment blocked (``checker.motion_valid`` at
    ``BLOCKED_LINE_RESOLUTION`` fails), so a planner has to go round something;
    0 keeps the draws (and the rng's stream) exactly as without it.
    Raises WorldError for bad arguments, WorldGenerationError when too few
    valid states (or blocked pairs) are found.
    """
    if not isinstance(world, World):
        raise WorldError(f"world must be a World, got {type(world).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise WorldError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise WorldError(f"n must be a positive int, got {n!r}")
    max_tries = 200 * int(n) if max_tries is None else max_tries
    if isinstance(max_tries, bool) or not isinstance(max_tries, (int, np.integer)) or max_tries < 2 * n:
        raise WorldError(f"max_tries must be an int >= 2 * n, got {max_tries!r}")
    if not (isinstance(blocked_share, (int, float)) and not isinstance(blocked_share, bool)
            and 0.0 <= blocked_share <= 1.0):
        raise WorldError(f"blocked_share must be in [0, 1], got {blocked_share!r}")
    checker = checker if checker is not None else CollisionChecker(robot, world.to_scene())
    if blocked_share > 0.0:
        return _pairs_with_blocked_lines(world, robot, rng, int(n), max_tries, checker, float(blocked_share))
    need = 2 * int(n)
    found: list[np.ndarray] = []
    drawn = 0
    while len(found) < need and drawn < max_tries:
        batch = min(max(64, 2 * (need - len(found))), max_tries - drawn)
        qs = robot.sample_uniform(rng, batch)
        drawn += batch
        found.extend(qs[checker.check(qs)])
    if len(found) < need:
        raise WorldGenerationError(
            f"only {len(found)} of {need} collision-free states in {drawn} draws (world seed {world.seed})"
        )
    return [(found[2 * i], found[2 * i + 1]) for i in range(int(n))]


#: Max-norm step (rad) at which a pair's straight segment is checked for ``blocked_share``.
BLOCKED_LINE_RESOLUTION = 0.02
#: Pairs tried per wanted blocked pair before giving up on the world (a nearly empty workspace).
BLOCKED_PAIR_TRIES = 200


def _pairs_with_blocked_lines(world, robot, rng, n, max_tries, checker, share):
    """random_problems' pairs when a share of them must have a blocked straight line: each pair draws whether it
    must be blocked, then takes two free states at a time until one pair qualifies (free states are drawn in
    batches of 64, the states of a rejected pair are dropped: they would bias the next pair towards easy lines)."""
    want = rng.random(n) < share
    pool: list[np.ndarray] = []
    drawn = 0
    cap = max_tries + BLOCKED_PAIR_TRIES * 2 * int(want.sum())  # room for the rejected pairs' states
    out = []
    for must_block in want:
        for _ in range(BLOCKED_PAIR_TRIES):
            while len(pool) < 2:
                if drawn >= cap:
                    raise WorldGenerationError(
                        f"only {len(out)} of {n} pairs in {drawn} draws (world seed {world.seed})")
                qs = robot.sample_uniform(rng, 64)
                drawn += 64
                pool.extend(qs[checker.check(qs)])
            start, goal = pool.pop(), pool.pop()
            if not must_block or not checker.motion_valid(start, goal, BLOCKED_LINE_RESOLUTION):
                out.append((start, goal))
                break
        else:
            raise WorldGenerationError(
                f"no pair with a blocked straight line in {BLOCKED_PAIR_TRIES} tries (world seed {world.seed})")
    return out


# ----------------------------------------------------------------------------- the whole robot

#: Share of problems whose left arm sits at untuck (Baxter's neutral pose, the service's default).
LEFT_UNTUCK_PROBABILITY = 1.0 / 3.0
_LEFT_BODIES = tuple(b.replace("right_", "left_") for b in ARM_BODIES[:7]) + ("l_gripper_l_finger", "l_gripper_r_finger")


@functools.lru_cache(maxsize=4)
def _bvh_of(robot: Robot) -> dict:
    from service.collision import robot_geometry

    return robot_geometry(robot).bvh


def left_arm_free(robot: Robot, state: RobotState, world: "World | None" = None) -> bool:
    """True if the left arm (7 links and both left fingers) at ``state`` touches neither the torso,
    pedestal, head, its own non-adjacent bodies, the world's obstacles nor the floor.

    The right arm is not looked at (each right-arm state is checked against this left arm later).
    """
    bvh = _bvh_of(robot)
    poses = robot.body_poses(state)

    def obj(name):
        pose = poses[name]
        return fcl.CollisionObject(bvh[robot.mesh_key(name, state)], fcl.Transform(pose[:3, :3], pose[:3, 3]))

    left = {name: obj(name) for name in _LEFT_BODIES}
    others = {name: obj(name) for name in ("torso", "pedestal", "head")}
    req = fcl.CollisionRequest()
    names = list(left)
    for i, a in enumerate(names):
        for b in list(others) + names[i + 1:]:
            if robot.allowed(a, b) or {a, b} == {"l_gripper_l_finger", "l_gripper_r_finger"}:
                continue  # (the two fingers of a gripper move apart together; their envelopes overlap)
            if fcl.collide(left[a], others.get(b) or left[b], req, fcl.CollisionResult()) > 0:
                return False
    for name in _LEFT_BODIES:  # the floor
        pose = poses[name]
        verts = robot.body_meshes[robot.mesh_key(name, state)].vertices
        if float((verts @ pose[2, :3] + pose[2, 3]).min()) < FLOOR_Z:
            return False
    if world is not None and world.obstacles:
        manager, _ = Scene(world.obstacles).fcl_manager()
        for ob in left.values():
            data = fcl.CollisionData(request=req)
            manager.collide(ob, data, fcl.defaultCollisionCallback)
            if data.result.is_collision:
                return False
    return True


def random_robot_state(robot: Robot, rng: np.random.Generator, world: "World | None" = None, *,
                       max_tries: int = 500) -> RobotState:
    """The joints a plan does not move, drawn at random (right arm at zeros: the planner's to set).

    Left arm: untuck with probability LEFT_UNTUCK_PROBABILITY, else uniform
    within its limits and free (:func:`left_arm_free`, against ``world`` too);
    head pan uniform within its limits; both grippers at a uniform opening
    (metres, 0 = closed). Raises WorldGenerationError when no free left arm is
    found in ``max_tries`` draws.
    """
    if not isinstance(rng, np.random.Generator):
        raise WorldError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    b = robot.joint_bounds
    head = float(rng.uniform(*b["head_pan"]))
    grippers = [float(rng.uniform(*b[j[0]])) for j in (RIGHT_GRIPPER, LEFT_GRIPPER)]
    base = RobotState(arm=np.zeros(robot.dof), left=np.asarray(LEFT_ARM_REST, float), head_pan=head,
                      right_gripper=grippers[0], left_gripper=grippers[1])
    if rng.random() < LEFT_UNTUCK_PROBABILITY:
        return base
    lo = np.array([b[j][0] for j in LEFT_JOINTS])
    hi = np.array([b[j][1] for j in LEFT_JOINTS])
    for _ in range(max_tries):
        state = RobotState(arm=base.arm, left=rng.uniform(lo, hi), head_pan=head, right_gripper=grippers[0],
                           left_gripper=grippers[1])
        if left_arm_free(robot, state, world):
            return state
    raise WorldGenerationError(f"no free left-arm pose in {max_tries} draws (world seed "
                               f"{getattr(world, 'seed', None)})")


@dataclass(frozen=True, eq=False)
class Problem:
    """One planning problem: start and goal (7,) right arm radians, the rest of the robot at ``state``
    (``state.arm`` is the start)."""

    start: np.ndarray
    goal: np.ndarray
    state: RobotState


def random_full_problems(
    world: World,
    robot: Robot,
    rng: np.random.Generator,
    n: int,
    *,
    per_state: int = 5,
    max_tries: int | None = None,
    blocked_share: float = 0.0,
) -> list[tuple[Problem, CollisionChecker]]:
    """n problems with random full robot states, each state shared by ``per_state`` consecutive problems.

    For each state (:func:`random_robot_state`), a checker
    ``CollisionChecker(robot, world.to_scene(), state=state)`` draws the
    start/goal pairs (:func:`random_problems`), so both are free against the
    world and the whole robot at that state. (Sharing a state among a few
    problems amortises the checker's ~0.4 s of scene set-up.) A state that
    leaves too few free right-arm states (a left arm reaching over the right
    shoulder) is replaced by another, up to 20 times. ``blocked_share``: as in
    :func:`random_problems` (blocked by the world or the robot at that state). Returns
    [(problem, its checker)]. Raises WorldError, WorldGenerationError.
    """
    if isinstance(per_state, bool) or not isinstance(per_state, (int, np.integer)) or per_state < 1:
        raise WorldError(f"per_state must be a positive int, got {per_state!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise WorldError(f"n must be a positive int, got {n!r}")
    scene = world.to_scene()
    out: list[tuple[Problem, CollisionChecker]] = []
    refused = 0
    while len(out) < n:
        m = min(int(per_state), int(n) - len(out))
        state = random_robot_state(robot, rng, world)
        checker = CollisionChecker(robot, scene, state=state)
        try:
            pairs = random_problems(world, robot, rng, m, max_tries=max_tries, checker=checker,
                                    blocked_share=blocked_share)
        except WorldGenerationError:
            # e.g. a left arm reaching over the right shoulder leaves the right arm no free state: another state
            refused += 1
            if refused > 20:
                raise
            continue
        for start, goal in pairs:
            out.append((Problem(start, goal, state.with_arm(start)), checker))
    return out


@dataclass(frozen=True)
class StraightLineReport:
    """Which problems' straight joint-space segment start -> goal collides.

    blocked: (n,) bool, the segment hits anything (world, fixed bodies, itself);
    blocked_by_world: (n,) bool, blocked in the world but free in an empty scene.
    """

    blocked: np.ndarray
    blocked_by_world: np.ndarray
    resolution: float

    @property
    def n(self) -> int:
        return len(self.blocked)

    @property
    def fraction_blocked(self) -> float:
        return float(self.blocked.mean()) if self.n else 0.0

    @property
    def fraction_blocked_by_world(self) -> float:
        return float(self.blocked_by_world.mean()) if self.n else 0.0


def straight_line_report(
    world: World,
    robot: Robot,
    problems,
    *,
    resolution: float = 0.02,
    checker: CollisionChecker | None = None,
) -> StraightLineReport:
    """Check each (start, goal) straight segment at ``resolution`` rad (max-norm steps).

    The interesting problems are those with ``blocked`` True: a planner has
    to go around something.
    """
    if not (isinstance(resolution, (int, float)) and np.isfinite(resolution) and resolution > 0):
        raise WorldError(f"resolution must be a positive number of radians, got {resolution!r}")
    checker = checker if checker is not None else CollisionChecker(robot, world.to_scene())
    empty = None
    blocked, by_world = [], []
    for start, goal in problems:
        b = not checker.motion_valid(start, goal, resolution)
        w = False
        if b:
            empty = empty if empty is not None else CollisionChecker(robot, Scene())
            w = empty.motion_valid(start, goal, resolution)
        blocked.append(b)
        by_world.append(w)
    return StraightLineReport(np.array(blocked, bool), np.array(by_world, bool), float(resolution))

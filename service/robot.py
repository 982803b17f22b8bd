"""Baxter as data: URDF -> kinematic tree, joint limits, batched FK of the right arm, collision bodies.

Only the right arm moves during a plan; every other joint (left arm, head pan,
both grippers) is part of the request's :class:`RobotState` and fixed for that
plan. A *body* is a link plus everything hanging off it through fixed joints
(the right wrist carries hand, cameras and gripper base); each gripper finger
is a body of its own on its prismatic joint. Collision meshes are Baxter's
visual meshes themselves (``scripts/vendor_baxter.py``): no decimation, no
padding. A finger whose opening is not given takes its *envelope* (every
opening at once).
"""

from __future__ import annotations

import functools
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh

ROBOT_DIR = Path(__file__).resolve().parent / "robots" / "baxter"

ARM_JOINTS = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")
LEFT_JOINTS = tuple(j.replace("right_", "left_") for j in ARM_JOINTS)
HEAD_JOINT = "head_pan"
# The gripper's driven finger joint and its mimic (multiplier -1), per side.
RIGHT_GRIPPER = ("r_gripper_l_finger_joint", "r_gripper_r_finger_joint")
LEFT_GRIPPER = ("l_gripper_l_finger_joint", "l_gripper_r_finger_joint")
ALL_JOINTS = ARM_JOINTS + LEFT_JOINTS + (HEAD_JOINT,) + RIGHT_GRIPPER + LEFT_GRIPPER
# Baxter's "untucked" neutral pose (baxter_tools tuck_arms): the left arm's default.
LEFT_ARM_REST = (-0.08, -1.0, -1.19, 1.94, 0.67, 1.03, -0.50)

# Bodies that move with the right arm: its 7 links, then the two right fingers.
ARM_BODIES = ("right_upper_shoulder", "right_lower_shoulder", "right_upper_elbow", "right_lower_elbow",
              "right_upper_forearm", "right_lower_forearm", "right_wrist", "r_gripper_l_finger", "r_gripper_r_finger")
# Bodies fixed during a plan (posed from the request's state): obstacles to the right arm.
WORLD_BODIES = ("torso", "pedestal", "head") + tuple(b.replace("right_", "left_") for b in ARM_BODIES[:7]) + (
    "l_gripper_l_finger", "l_gripper_r_finger")
FINGER_BODIES = {"r_gripper_l_finger": RIGHT_GRIPPER, "r_gripper_r_finger": RIGHT_GRIPPER,
                 "l_gripper_l_finger": LEFT_GRIPPER, "l_gripper_r_finger": LEFT_GRIPPER}
ENVELOPE = "@envelope"
# The floor under Baxter's pedestal in the base frame (metres): a fact of the installation.
FLOOR_Z = -0.93


class InvalidRobotState(ValueError):
    """A joint vector is malformed: wrong shape, NaN/inf, or unknown joint names."""


class JointLimitError(InvalidRobotState):
    """A joint vector is outside the joint limits."""


# ----------------------------------------------------------------------------- URDF


def _rpy_xyz(origin: ET.Element | None) -> np.ndarray:
    tf = np.eye(4)
    if origin is None:
        return tf
    r, p, y = (float(v) for v in origin.get("rpy", "0 0 0").split())
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    tf[:3, :3] = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    tf[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
    return tf


@dataclass
class Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0


@dataclass
class Urdf:
    joints: dict[str, Joint]
    visuals: dict[str, list[tuple[str, np.ndarray]]]
    root: str = "base"

    @property
    def arm_links(self) -> list[str]:
        return [self.joints[j].child for j in ARM_JOINTS]

    def chain_to(self, link: str) -> list[Joint]:
        """Joints from the root to ``link``, root first."""
        by_child = {j.child: j for j in self.joints.values()}
        out = []
        while link != self.root:
            j = by_child[link]
            out.append(j)
            link = j.parent
        return out[::-1]

    @property
    def right_chain(self) -> list[Joint]:
        return self.chain_to(self.joints["right_w2"].child)

    @property
    def left_chain(self) -> list[Joint]:
        return self.chain_to(self.joints["left_w2"].child)

    def fixed_subtree(self, link: str, stop: frozenset = frozenset()) -> list[tuple[str, np.ndarray]]:
        """(link, transform relative to ``link``) for ``link`` and its descendants via fixed joints (not into ``stop``)."""
        out = [(link, np.eye(4))]
        stack = [(link, np.eye(4))]
        while stack:
            parent, tf = stack.pop()
            for j in self.joints.values():
                if j.parent == parent and j.type == "fixed" and j.child not in stop:
                    t = tf @ j.origin
                    out.append((j.child, t))
                    stack.append((j.child, t))
        return out

    def link_poses(self, values: dict[str, float]) -> dict[str, np.ndarray]:
        """Base-frame pose of every link; joints absent from ``values`` are at 0 (revolute and prismatic)."""
        poses = {self.root: np.eye(4)}
        for j, unit in self._tree_order:
            tf = poses[j.parent] @ j.origin
            if unit is not None:
                q = float(values.get(j.name, 0.0))
                if q != 0.0:
                    tf = tf @ _axis_rotation(unit, q)
            elif j.type == "prismatic":
                motion = np.eye(4)
                motion[:3, 3] = np.asarray(j.axis, float) * float(values.get(j.name, 0.0))
                tf = tf @ motion
            poses[j.child] = tf
        return poses

    @functools.cached_property
    def _tree_order(self) -> list[tuple[Joint, tuple[float, float, float] | None]]:
        """Every joint after its parent link's joint, with a revolute joint's unit axis (the per-call search
        and normalisation were half of ``link_poses``' time)."""
        done, order, pending = {self.root}, [], list(self.joints.values())
        while pending:
            ready = [j for j in pending if j.parent in done]
            if not ready:
                raise ValueError("the URDF is not a tree rooted at " + self.root)
            pending = [j for j in pending if j.parent not in done]
            for j in ready:
                unit = None
                if j.type in ("revolute", "continuous"):
                    unit = tuple(float(x) for x in trimesh.transformations.unit_vector(np.asarray(j.axis)[:3]))
                order.append((j, unit))
            done |= {j.child for j in ready}
        return order


def _axis_rotation(unit: tuple[float, float, float], angle: float) -> np.ndarray:
    """(4, 4) rotation by ``angle`` about the unit axis: trimesh's ``rotation_matrix`` term by term (the same
    floats), in scalars rather than a dozen small-array calls."""
    s, c = float(np.sin(angle)), float(np.cos(angle))
    x, y, z = unit
    k = 1.0 - c
    sx, sy, sz = x * s, y * s, z * s
    return np.array([[c + (x * x) * k, (x * y) * k - sz, (x * z) * k + sy, 0.0],
                     [(y * x) * k + sz, c + (y * y) * k, (y * z) * k - sx, 0.0],
                     [(z * x) * k - sy, (z * y) * k + sx, c + (z * z) * k, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def parse_urdf(path: Path) -> Urdf:
    root = ET.parse(path).getroot()
    joints = {}
    for j in root.findall("joint"):
        lim = j.find("limit")
        axis = j.find("axis")
        joints[j.get("name")] = Joint(
            name=j.get("name"),
            type=j.get("type"),
            parent=j.find("parent").get("link"),
            child=j.find("child").get("link"),
            origin=_rpy_xyz(j.find("origin")),
            axis=np.array([float(v) for v in axis.get("xyz").split()]) if axis is not None else np.array([0, 0, 1.0]),
            lower=float(lim.get("lower", 0)) if lim is not None else 0.0,
            upper=float(lim.get("upper", 0)) if lim is not None else 0.0,
            velocity=float(lim.get("velocity", 0)) if lim is not None else 0.0,
        )
    visuals: dict[str, list] = {}
    for link in root.findall("link"):
        for vis in link.findall("visual"):
            geometry = vis.find("geometry")
            shape = next(iter(geometry), None) if geometry is not None else None
            if shape is None:
                continue
            if shape.tag == "mesh":
                source = shape.get("filename")
            elif shape.tag in ("box", "cylinder", "sphere"):
                # primitives as "primitive:<kind>:<numbers>": box size, cylinder radius length, sphere radius
                nums = shape.get("size") if shape.tag == "box" else (
                    f"{shape.get('radius')} {shape.get('length')}" if shape.tag == "cylinder" else shape.get("radius"))
                source = f"primitive:{shape.tag}:{' '.join(nums.split())}"
            else:
                continue
            visuals.setdefault(link.get("name"), []).append((source, _rpy_xyz(vis.find("origin"))))
    return Urdf(joints, visuals)



def body_links(urdf: Urdf) -> dict[str, str]:
    """Body name -> the URDF link whose frame carries it (every body here is named after its link)."""
    return {name: name for name in ARM_BODIES + WORLD_BODIES}


# Links that start bodies of their own, so a fixed subtree stops there (the pedestal is bolted to the torso).
_BODY_STOPS = frozenset({"pedestal"})


def body_members(urdf: Urdf, body: str) -> list[tuple[str, np.ndarray]]:
    """(link, transform in the body's frame) of every link a body is made of."""
    return urdf.fixed_subtree(body_links(urdf)[body], _BODY_STOPS)


# ----------------------------------------------------------------------------- state


@dataclass(frozen=True, eq=False)
class RobotState:
    """Baxter's full joint state for one plan (MoveIt's RobotState, reduced to what can move).

    arm: (7,) right arm radians (ARM_JOINTS order), the part that is planned.
    left: (7,) left arm radians; head_pan: radians.
    right_gripper / left_gripper: the driven finger joint (``*_l_finger_joint``,
    metres, 0 = closed); the other finger mimics it with factor -1. None = not
    given: collision uses the envelope of every opening.
    """

    arm: np.ndarray
    left: np.ndarray = field(default_factory=lambda: np.asarray(LEFT_ARM_REST, float))
    head_pan: float = 0.0
    right_gripper: float | None = None
    left_gripper: float | None = None

    @classmethod
    def default(cls, arm=None) -> "RobotState":
        """The documented defaults: right arm as given (zeros if not), left arm untucked, head 0, grippers enveloped."""
        return cls(np.zeros(7) if arm is None else np.asarray(arm, float))

    def with_arm(self, arm: np.ndarray) -> "RobotState":
        return replace(self, arm=np.asarray(arm, float))

    def joint_dict(self, *, envelope_opening: float | None = None) -> dict[str, float]:
        """Joint name -> position for every joint this state fixes (grippers only when given, or at ``envelope_opening``)."""
        out = dict(zip(ARM_JOINTS, map(float, self.arm)))
        out.update(zip(LEFT_JOINTS, map(float, self.left)))
        out[HEAD_JOINT] = float(self.head_pan)
        for joints, value in ((RIGHT_GRIPPER, self.right_gripper), (LEFT_GRIPPER, self.left_gripper)):
            v = value if value is not None else envelope_opening
            if v is not None:
                out[joints[0]], out[joints[1]] = float(v), -float(v)
        return out

    def same_fixed_joints(self, other: "RobotState") -> bool:
        """True when everything but the right arm is equal."""
        return (np.array_equal(self.left, other.left) and self.head_pan == other.head_pan
                and self.right_gripper == other.right_gripper and self.left_gripper == other.left_gripper)


# ----------------------------------------------------------------------------- Robot


@dataclass(frozen=True, eq=False)
class Robot:
    """Baxter as data.

    joint_limits: (7, 2) radians (right arm); velocity_limits: (7,) rad/s.
    joint_bounds: every movable joint's [lower, upper] (radians or metres).
    body_meshes: collision mesh of every body (ARM_BODIES, WORLD_BODIES, and
    the fingers' ``@envelope`` variants) in the frame of its link.
    link_names: the right arm's 7 link bodies (FK frames, in ARM_JOINTS order).
    allowed_pairs: body-name pairs never checked (adjacent in the tree, or
    touching in every state: measured by the vendor script; the SRDF's sampled
    "Never" pairs are not trusted).
    """

    urdf: Urdf = field(repr=False)
    joint_names: tuple[str, ...]
    joint_limits: np.ndarray = field(repr=False)
    velocity_limits: np.ndarray = field(repr=False)
    joint_bounds: dict = field(repr=False)
    link_names: tuple[str, ...]
    base_to_mount: np.ndarray = field(repr=False)
    joint_origins: np.ndarray = field(repr=False)  # (7, 4, 4): parent link -> joint frame
    body_meshes: dict = field(repr=False)
    allowed_pairs: frozenset = field(repr=False)
    robot_dir: Path = ROBOT_DIR

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def link_meshes(self) -> tuple[trimesh.Trimesh, ...]:
        """The 7 right-arm link bodies' meshes, in their link frames."""
        return tuple(self.body_meshes[n] for n in self.link_names)

    @property
    def fixed_meshes(self) -> dict[str, trimesh.Trimesh]:
        """The bodies that are not the right arm, at the default state, base frame (see :meth:`body_meshes_at`)."""
        meshes = self.body_meshes_at(RobotState.default())
        return {name: meshes[name] for name in WORLD_BODIES}

    def allowed(self, a: str, b: str) -> bool:
        return frozenset((a, b)) in self.allowed_pairs

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Batched forward kinematics of the right arm.

        q: (..., 7) radians -> (..., 7, 4, 4) base-frame pose of each arm link body.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1:] != (self.dof,):
            raise InvalidRobotState(f"joint array has shape {q.shape}, expected (..., {self.dof})")
        batch = q.shape[:-1]
        c, s = np.cos(q), np.sin(q)
        out = np.empty(batch + (self.dof, 4, 4))
        tf = np.broadcast_to(self.base_to_mount, batch + (4, 4))
        for i in range(self.dof):
            tf = tf @ self.joint_origins[i]
            # Right-multiply by Rz(q_i): only the first two columns change.
            col0 = tf[..., :, 0] * c[..., i, None] + tf[..., :, 1] * s[..., i, None]
            col1 = -tf[..., :, 0] * s[..., i, None] + tf[..., :, 1] * c[..., i, None]
            tf = np.stack([col0, col1, tf[..., :, 2], tf[..., :, 3]], axis=-1)
            out[..., i, :, :] = tf
        return out

    # ------------------------------------------------------------------ input
    def validate(self, q, *, names=None, what: str = "state") -> np.ndarray:
        """Check one right-arm joint vector and return it as (7,) float64, reordered by ``names``.

        Raises InvalidRobotState (shape, NaN, names) or JointLimitError. For a
        state naming other joints too, use :meth:`parse_state`.
        """
        if names is not None:
            return self.parse_state(names, q, what=what).arm
        try:
            arr = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidRobotState(f"{what}: joint positions are not numbers") from exc
        if arr.shape != (self.dof,):
            raise InvalidRobotState(f"{what}: expected {self.dof} joint positions, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidRobotState(f"{what}: joint positions must be finite (no NaN or inf)")
        for name, v in zip(self.joint_names, arr):
            self._check_bound(name, float(v), what)
        return arr

    def _check_bound(self, name: str, v: float, what: str) -> None:
        lo, hi = self.joint_bounds[name]
        if not (lo - 1e-9 <= v <= hi + 1e-9):
            raise JointLimitError(f"{what}: joint {name} = {v:.4f} is outside [{lo:.4f}, {hi:.4f}]")

    def parse_state(self, names, positions, *, what: str = "state") -> RobotState:
        """A JointState (names + positions, any order, any subset of Baxter's movable joints that
        includes the 7 right-arm joints) -> RobotState; absent joints take RobotState's defaults.

        Raises InvalidRobotState (lengths, NaN, unknown or duplicate names, missing
        right-arm joints, finger and mimic disagreeing) or JointLimitError.
        """
        try:
            pos = np.asarray(positions, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise InvalidRobotState(f"{what}: joint positions are not numbers") from exc
        if names is None:
            return RobotState.default(self.validate(pos, what=what))
        names = [str(n) for n in names]
        if len(names) != len(pos):
            raise InvalidRobotState(f"{what}: {len(names)} names but {len(pos)} positions")
        if len(set(names)) != len(names):
            raise InvalidRobotState(f"{what}: duplicate joint names")
        unknown = [n for n in names if n not in self.joint_bounds]
        if unknown:
            shown = ", ".join(repr(n[:40]) for n in unknown[:3])
            raise InvalidRobotState(f"{what}: unknown joint names {shown}; Baxter's movable joints are {list(ALL_JOINTS)}")
        if not np.all(np.isfinite(pos)):
            raise InvalidRobotState(f"{what}: joint positions must be finite (no NaN or inf)")
        values = dict(zip(names, map(float, pos)))
        missing = [n for n in ARM_JOINTS if n not in values]
        if missing:
            raise InvalidRobotState(f"{what}: the right arm's joints {missing} are required")
        for n, v in values.items():
            self._check_bound(n, v, what)
        grippers = []
        for driven, mimic in (RIGHT_GRIPPER, LEFT_GRIPPER):
            a, b = values.get(driven), values.get(mimic)
            if a is not None and b is not None and abs(a + b) > 1e-4:
                raise InvalidRobotState(f"{what}: {mimic} must be -{driven} (it mimics it), got {b} and {a}")
            grippers.append(a if a is not None else (None if b is None else -b))
        left = [values.get(n, d) for n, d in zip(LEFT_JOINTS, LEFT_ARM_REST)]
        return RobotState(arm=np.array([values[n] for n in ARM_JOINTS]), left=np.array(left, float),
                          head_pan=values.get(HEAD_JOINT, 0.0), right_gripper=grippers[0], left_gripper=grippers[1])

    def sample_uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, 7) right-arm states uniform within the joint limits."""
        return rng.uniform(self.joint_limits[:, 0], self.joint_limits[:, 1], size=(n, self.dof))

    # ------------------------------------------------------------------ bodies
    def mesh_key(self, body: str, state: RobotState) -> str:
        """Which mesh a body uses in ``state``: a finger without a given opening takes its envelope."""
        joints = FINGER_BODIES.get(body)
        if joints is None:
            return body
        value = state.right_gripper if joints is RIGHT_GRIPPER else state.left_gripper
        return body + ENVELOPE if value is None else body

    def body_poses(self, state: RobotState) -> dict[str, np.ndarray]:
        """Base-frame pose of every body's mesh frame (fingers without an opening at 0: their envelope's frame)."""
        links = self.urdf.link_poses(state.joint_dict())
        return {name: links[name] for name in ARM_BODIES + WORLD_BODIES}

    def body_meshes_at(self, state: RobotState) -> dict[str, trimesh.Trimesh]:
        """Every body's collision mesh posed at ``state``, base frame."""
        out = {}
        for name, pose in self.body_poses(state).items():
            m = self.body_meshes[self.mesh_key(name, state)].copy()
            m.apply_transform(pose)
            out[name] = m
        return out

    def finger_offsets(self, state: RobotState) -> dict[str, np.ndarray]:
        """Right fingers' mesh frames in the right wrist's frame (constant while the gripper is)."""
        poses = self.body_poses(state)
        inv = np.linalg.inv(poses["right_wrist"])
        return {b: inv @ poses[b] for b in ARM_BODIES[7:]}

    def obstacle_meshes(self) -> dict[str, trimesh.Trimesh]:
        """World bodies' meshes (and finger envelopes) in their own frames, keyed as ``mesh_key`` names them."""
        return {k: m for k, m in self.body_meshes.items() if k.split(ENVELOPE)[0] in WORLD_BODIES}

    def link_meshes_at(self, q: np.ndarray) -> list[trimesh.Trimesh]:
        """The 7 right-arm link bodies' meshes posed at q (7,), base frame (fingers not included)."""
        poses = self.fk(np.asarray(q, float))
        out = []
        for mesh, pose in zip(self.link_meshes, poses):
            m = mesh.copy()
            m.apply_transform(pose)
            out.append(m)
        return out

    def meshes_at(self, state) -> trimesh.Trimesh:
        """The whole robot at ``state`` (a RobotState, or (7,) right arm with the defaults) as one base-frame mesh."""
        if not isinstance(state, RobotState):
            state = RobotState.default(state)
        return trimesh.util.concatenate(list(self.body_meshes_at(state).values()))

    def default_state_dict(self) -> dict[str, float | None]:
        """The defaults absent joints take (shown by GET /v1/model); None = gripper envelope."""
        d = RobotState.default().joint_dict()
        for j in ARM_JOINTS:
            d.pop(j)
        d.update({j: None for j in RIGHT_GRIPPER + LEFT_GRIPPER})
        return d


def _allowed_pairs(urdf: Urdf, measured: list) -> frozenset:
    """Body pairs never checked: parent/child bodies in the tree (they meet at their joint) and pairs
    measured to touch in every state (``measured``, by scripts/vendor_baxter.py).

    Baxter's SRDF is not used: its "Never" pairs come from sampling, and one of them
    (upper shoulder vs upper forearm) does collide at some states.
    """
    links = body_links(urdf)
    members = {b: {child for child, _ in body_members(urdf, b)} for b in links}
    owner = {link: b for b, ls in members.items() for link in ls}
    allowed = set()
    for j in urdf.joints.values():
        a, b = owner.get(j.parent), owner.get(j.child)
        if a and b and a != b:
            allowed.add(frozenset((a, b)))
    allowed.update(frozenset(p) for p in measured)
    return frozenset(allowed)


def _load_bodies(path: Path) -> dict[str, trimesh.Trimesh]:
    data = np.load(path)
    names = sorted({k.rsplit(".", 1)[0] for k in data.files})
    return {n: trimesh.Trimesh(data[n + ".vertices"].astype(np.float64), data[n + ".faces"], process=False) for n in names}


@functools.lru_cache(maxsize=2)
def load_robot(robot_dir: str | None = None) -> Robot:
    """Load the vendored Baxter (cached: a Robot is immutable)."""
    d = Path(robot_dir) if robot_dir else ROBOT_DIR
    urdf = parse_urdf(d / "baxter.urdf")
    chain = urdf.chain_to(urdf.joints["right_w2"].child)
    pre = np.eye(4)
    origins = []
    for j in chain:
        if j.type == "revolute":
            if not np.allclose(j.axis, [0, 0, 1]):
                raise ValueError(f"joint {j.name}: only z axes are supported")
            origins.append(j.origin)
        elif not origins:
            pre = pre @ j.origin
        else:
            raise ValueError("fixed joints inside the arm chain are not supported")
    arm = [urdf.joints[n] for n in ARM_JOINTS]
    bounds = {n: (urdf.joints[n].lower, urdf.joints[n].upper) for n in ALL_JOINTS}
    meta_path = d / "collision_meshes.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return Robot(
        urdf=urdf,
        joint_names=ARM_JOINTS,
        joint_limits=np.array([[j.lower, j.upper] for j in arm]),
        velocity_limits=np.array([j.velocity for j in arm]),
        joint_bounds=bounds,
        link_names=ARM_BODIES[:7],
        base_to_mount=pre,
        joint_origins=np.stack(origins),
        body_meshes=_load_bodies(d / "bodies.npz"),
        allowed_pairs=_allowed_pairs(urdf, meta.get("always_touching", [])),
        robot_dir=d,
    )

"""Baxter's right arm: URDF -> kinematic chain, joint limits, batched FK, collision meshes.

Robots are data here: a :class:`Robot` holds the chain (fixed joint origins, all
revolute about local z), the limits and the collision meshes; ``fk`` is a pure
function of joint angles. Meshes are the vendored, decimated-and-padded
collision meshes made by ``scripts/vendor_baxter.py``.
"""

from __future__ import annotations

import functools
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

ROBOT_DIR = Path(__file__).resolve().parent / "robots" / "baxter"

ARM_JOINTS = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")
LEFT_JOINTS = tuple(j.replace("right_", "left_") for j in ARM_JOINTS)
# Baxter's "untucked" neutral pose for the (static) left arm (baxter_tools tuck_arms).
LEFT_ARM_REST = (-0.08, -1.0, -1.19, 1.94, 0.67, 1.03, -0.50)
FIXED_BODIES = ("fixed_torso", "fixed_pedestal", "fixed_head", "fixed_left_arm")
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

    def fixed_subtree(self, link: str) -> list[tuple[str, np.ndarray]]:
        """(link, transform relative to ``link``) for ``link`` and its descendants via fixed joints."""
        out = [(link, np.eye(4))]
        stack = [(link, np.eye(4))]
        while stack:
            parent, tf = stack.pop()
            for j in self.joints.values():
                if j.parent == parent and j.type == "fixed":
                    t = tf @ j.origin
                    out.append((j.child, t))
                    stack.append((j.child, t))
        return out

    def fixed_poses(self, left_q: np.ndarray) -> dict[str, np.ndarray]:
        """Base-frame poses of every link outside the right arm's moving part.

        Revolute joints other than the left arm's are at 0 (head pan), prismatic
        fingers at 0.
        """
        left = dict(zip(LEFT_JOINTS, left_q))
        right_moving = set()
        for link in self.arm_links:
            right_moving.update(child for child, _ in self.fixed_subtree(link))
        poses = {self.root: np.eye(4)}
        changed = True
        while changed:
            changed = False
            for j in self.joints.values():
                if j.parent in poses and j.child not in poses and j.name not in ARM_JOINTS:
                    q = left.get(j.name, 0.0) if j.type == "revolute" else 0.0
                    poses[j.child] = poses[j.parent] @ j.origin @ _axis_rotation(j.axis, q)
                    changed = True
        return {k: v for k, v in poses.items() if k not in right_moving}


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    tf = np.eye(4)
    if angle == 0.0:
        return tf
    tf[:3, :3] = trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]
    return tf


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
            mesh = vis.find("geometry/mesh")
            if mesh is not None:
                visuals.setdefault(link.get("name"), []).append((mesh.get("filename"), _rpy_xyz(vis.find("origin"))))
    return Urdf(joints, visuals)


def chain_fk(urdf: Urdf, chain: list[Joint], q: np.ndarray) -> list[np.ndarray]:
    """Slow reference FK (one state): base-frame pose of each revolute joint's child."""
    tf = np.eye(4)
    out = []
    i = 0
    for j in chain:
        tf = tf @ j.origin
        if j.type == "revolute":
            tf = tf @ _axis_rotation(j.axis, float(q[i]))
            i += 1
            out.append(tf.copy())
    return out


# ----------------------------------------------------------------------------- Robot


@dataclass(frozen=True, eq=False)
class Robot:
    """Baxter's right arm as data.

    joint_limits: (7, 2) radians; velocity_limits: (7,) rad/s.
    link_names: the 7 moving bodies (child link of each joint), each carrying the
    collision mesh of the link and its fixed children (the wrist carries hand
    and gripper). fixed_meshes: torso, pedestal, head, left arm at rest, in the
    base frame. allowed_pairs: index pairs (i < j) of moving bodies never checked
    against each other (adjacent or disabled in Baxter's SRDF).
    """

    joint_names: tuple[str, ...]
    joint_limits: np.ndarray = field(repr=False)
    velocity_limits: np.ndarray = field(repr=False)
    link_names: tuple[str, ...]
    base_to_mount: np.ndarray = field(repr=False)
    joint_origins: np.ndarray = field(repr=False)  # (7, 4, 4): parent link -> joint frame
    link_meshes: tuple[trimesh.Trimesh, ...] = field(repr=False)
    fixed_meshes: dict = field(repr=False)
    allowed_pairs: frozenset = field(repr=False)
    allowed_fixed: frozenset = field(repr=False)  # (link index, fixed body name)
    robot_dir: Path = ROBOT_DIR

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Batched forward kinematics.

        q: (..., 7) radians -> (..., 7, 4, 4) base-frame pose of each moving body.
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

    def validate(self, q, *, names=None, what: str = "state") -> np.ndarray:
        """Check one joint vector and return it as (7,) float64, reordered by ``names``.

        Raises InvalidRobotState (shape, NaN, names) or JointLimitError.
        """
        try:
            arr = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidRobotState(f"{what}: joint positions are not numbers") from exc
        if arr.shape != (self.dof,):
            raise InvalidRobotState(f"{what}: expected {self.dof} joint positions, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise InvalidRobotState(f"{what}: joint positions must be finite (no NaN or inf)")
        if names is not None:
            names = list(names)
            if len(names) != self.dof or len(set(names)) != self.dof:
                raise InvalidRobotState(f"{what}: expected {self.dof} distinct joint names, got {names}")
            unknown = [n for n in names if n not in self.joint_names]
            if unknown:
                raise InvalidRobotState(f"{what}: unknown joint names {unknown}; expected {list(self.joint_names)}")
            order = [names.index(n) for n in self.joint_names]
            arr = arr[order]
        lo, hi = self.joint_limits[:, 0], self.joint_limits[:, 1]
        bad = np.nonzero((arr < lo - 1e-9) | (arr > hi + 1e-9))[0]
        if len(bad):
            i = int(bad[0])
            raise JointLimitError(
                f"{what}: joint {self.joint_names[i]} = {arr[i]:.4f} rad is outside [{lo[i]:.4f}, {hi[i]:.4f}]"
            )
        return arr

    def sample_uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, 7) states uniform within the joint limits."""
        return rng.uniform(self.joint_limits[:, 0], self.joint_limits[:, 1], size=(n, self.dof))

    def link_meshes_at(self, q: np.ndarray) -> list[trimesh.Trimesh]:
        """The 7 moving bodies' collision meshes posed at q (7,), base frame."""
        poses = self.fk(np.asarray(q, float))
        out = []
        for mesh, pose in zip(self.link_meshes, poses):
            m = mesh.copy()
            m.apply_transform(pose)
            out.append(m)
        return out

    def meshes_at(self, q: np.ndarray) -> trimesh.Trimesh:
        """The whole robot (fixed bodies and the right arm at q) as one base-frame mesh."""
        return trimesh.util.concatenate(list(self.fixed_meshes.values()) + self.link_meshes_at(q))


def _allowed_pairs(urdf: Urdf, link_names: tuple[str, ...], srdf_path: Path) -> frozenset:
    disabled = set()
    if srdf_path.exists():
        for d in ET.parse(srdf_path).getroot().findall("disable_collisions"):
            disabled.add(frozenset((d.get("link1"), d.get("link2"))))
    members = [
        [child for child, _ in urdf.fixed_subtree(link) if child in urdf.visuals] for link in link_names
    ]
    allowed = set()
    for i in range(len(link_names)):
        for j in range(i + 1, len(link_names)):
            if j == i + 1:
                allowed.add((i, j))  # adjacent bodies share a joint
                continue
            if all(frozenset((a, b)) in disabled for a in members[i] for b in members[j]):
                allowed.add((i, j))
    return frozenset(allowed)


@functools.lru_cache(maxsize=2)
def load_robot(robot_dir: str | None = None) -> Robot:
    """Load the vendored Baxter (cached: a Robot is immutable)."""
    d = Path(robot_dir) if robot_dir else ROBOT_DIR
    urdf = parse_urdf(d / "baxter.urdf")
    chain = urdf.right_chain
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
    link_names = tuple(j.child for j in arm)
    meshes_dir = d / "meshes"
    link_meshes = tuple(trimesh.load(meshes_dir / f"{n}.stl", force="mesh") for n in link_names)
    fixed = {n: trimesh.load(meshes_dir / f"{n}.stl", force="mesh") for n in FIXED_BODIES}
    meta_path = d / "collision_meshes.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    # The upper shoulder is bolted to the torso: that pair is adjacent, so it is
    # never checked. Every other arm body is checked against every fixed body.
    allowed_fixed = frozenset(tuple(p) for p in meta.get("allowed_fixed", [[0, "fixed_torso"]]))
    return Robot(
        joint_names=ARM_JOINTS,
        joint_limits=np.array([[j.lower, j.upper] for j in arm]),
        velocity_limits=np.array([j.velocity for j in arm]),
        link_names=link_names,
        base_to_mount=pre,
        joint_origins=np.stack(origins),
        link_meshes=link_meshes,
        fixed_meshes=fixed,
        allowed_pairs=_allowed_pairs(urdf, link_names, d / "baxter.srdf"),
        allowed_fixed=allowed_fixed,
        robot_dir=d,
    )

"""Ground-truth collision checking for Baxter that shares no code with the service's robot model.

What it is for: judging the service from outside. A benchmark that checks the
service's paths with ``service/robot.py`` + ``service/collision.py`` cannot see
a part missing from that model (it missed the gripper fingers, issue 9). This
module imports nothing from ``service/`` (a test inspects its imports): it
reads the vendored URDF (``service/robots/baxter/baxter.urdf``, a data file)
with yourdfpy, loads every link's every raw visual element (the DAE meshes from
the installed ``example-robot-data`` wheel, no decimation, no padding, plus the
URDF's few primitive visuals: sonar ring, display, hand camera, range sensor,
accelerometer) and checks with python-fcl at a FULL joint state (all 19 movable
joints, :data:`FULL_JOINTS`).

API
---
* ``TruthRobot.load()``: the robot (cached). ``robot.link_meshes(state)``:
  ``{link: trimesh.Trimesh}`` posed in the base frame by yourdfpy's own FK
  (``update_cfg`` + ``get_transform``). ``robot.batch_transforms(arm, other)``:
  the same poses for many right-arm states at once, from yourdfpy's parsed
  joints (origins, axes, mimic), tested equal to ``get_transform``.
* ``TruthChecker(robot, world_meshes, floor_z=FLOOR_Z, names=None)``:
  ``state_collisions(state, whole_robot=False) -> [Contact(link, other, kind)]``;
  ``path_collisions(arm_path, other_joints, resolution=0.005) -> PathHit | None``
  (the first colliding interpolated state, or None); ``clearance(state)``.
* ``world_meshes(world) -> (meshes, names)``: exact-as-tessellated meshes of a
  ``trainer.worlds.World``'s primitives (duck-typed on the obstacle's class
  name and fields, so nothing is imported from ``service.scene``).
* ``full_state(...)``: a 19-joint state dict from the parts.

Joint states are ``{name: value}`` with radians for revolute and metres for the
prismatic finger joints. ``r_gripper_r_finger_joint`` and
``l_gripper_r_finger_joint`` mimic their left finger with multiplier -1; they
may be given (then they must equal -left within 1e-6) or left out.

What is checked
---------------
* Right-arm links (every link below ``right_s0``: the seven arm links, the
  wrist's hand camera, range sensor, accelerometer, gripper base, both fingers
  and both tips; 15 links with geometry) against every world mesh (one FCL
  ``DynamicAABBTreeCollisionManager``) and the floor (an FCL half-space,
  z <= ``floor_z``).
* Right-arm links against every other robot link (torso, pedestal, head,
  screen, sonar ring, left arm, left gripper) and against each other, except
  the pairs the allowed-collision rule below ignores.
* ``whole_robot=True`` also checks every other link against the world and the
  floor, and every remaining robot pair (left arm vs torso, head, ...).

Allowed-collision rule (ACM)
----------------------------
1. Links joined by fixed joints form one rigid group (e.g. the wrist group
   holds ``right_wrist``, ``right_hand_*`` and ``right_gripper_base_link``;
   the base group holds ``torso``, ``pedestal``, ``sonar_ring``, ...).
   Pairs inside one group are never checked (they cannot move apart).
2. Pairs of groups that are parent and child across one movable joint
   (adjacent in the kinematic tree) are ignored: their meshes meet at the joint.
3. Pairs in contact at almost all random states (>= 95%) would be ignored
   too. Measured over 2,000 full states drawn uniformly within all 19 joints'
   limits (seed 0; ``python -m benchmarks.truth --acm-survey``), no checked
   pair comes near: the most frequent are ``right_upper_forearm``-``torso``
   9.6%, ``right_lower_elbow``-``screen`` 8.2%, ``right_upper_elbow``-``screen``
   8.0%, ``right_lower_forearm``-``torso`` 7.4%, ``right_lower_elbow``-``display``
   6.4%; the two right fingers never touch each other (at either finger
   limit). So :data:`ALWAYS_IN_CONTACT` is empty and every other pair is a
   real contact.

Cost (2-core Xeon, shared): loading ~410k triangles and one BVH per link
takes ~3.5 s once per process; ``state_collisions`` ~2.5 ms at a random
state (FK ~0.8 ms, FCL on the pairs whose AABBs overlap); along a path the
states are posed in one batch, ~1 ms per interpolated state.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, NamedTuple, Sequence

import fcl
import numpy as np
import trimesh
import yourdfpy

REPO = Path(__file__).resolve().parents[1]
#: The vendored URDF (read as data; mesh filenames are package:// URIs into example-robot-data).
URDF_PATH = REPO / "service" / "robots" / "baxter" / "baxter.urdf"
PACKAGE_PREFIX = "package://example-robot-data/robots/baxter_description/"
FLOOR_Z = -0.93

RIGHT_ARM_JOINTS: tuple[str, ...] = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2")
LEFT_ARM_JOINTS: tuple[str, ...] = ("left_s0", "left_s1", "left_e0", "left_e1", "left_w0", "left_w1", "left_w2")
GRIPPER_JOINTS: tuple[str, ...] = ("r_gripper_l_finger_joint", "r_gripper_r_finger_joint",
                                   "l_gripper_l_finger_joint", "l_gripper_r_finger_joint")
#: All 19 movable joints of the URDF, in the order used by ``full_state`` and on the wire here.
FULL_JOINTS: tuple[str, ...] = RIGHT_ARM_JOINTS + LEFT_ARM_JOINTS + ("head_pan",) + GRIPPER_JOINTS
RIGHT_UNTUCK = (0.08, -1.0, 1.19, 1.94, -0.67, 1.03, 0.50)
LEFT_UNTUCK = (-0.08, -1.0, -1.19, 1.94, 0.67, 1.03, -0.50)
#: Upper limit of the (left) finger joints, metres.
FINGER_MAX = 0.020833

#: Non-adjacent link pairs in contact at almost all random states (rule 3 above): none were found.
ALWAYS_IN_CONTACT: tuple[tuple[str, str], ...] = ()

#: Largest depth (metres) of a round primitive's faces inside its true surface.
ROUND_TOL = 1e-4
_MIMIC_TOL = 1e-6
_LIMIT_TOL = 1e-6


class TruthError(Exception):
    """Base of this module's errors."""


class MeshesMissing(TruthError):
    """The example-robot-data meshes (or the URDF) are not where they should be."""


class JointStateError(TruthError, ValueError):
    """A joint state is incomplete, names an unknown joint, is outside the limits or breaks a mimic."""


class WorldMeshError(TruthError, ValueError):
    """A world obstacle cannot be turned into a mesh."""


class Contact(NamedTuple):
    """One colliding pair: a robot link and what it touches.

    kind: "world" (other = the obstacle's name), "floor" (other = "floor") or
    "self" (other = another robot link).
    """

    link: str
    other: str
    kind: str


@dataclass(frozen=True)
class PathHit:
    """The first colliding state along a path.

    segment: index i of the waypoint pair (i, i+1); fraction in [0, 1] along it;
    arm: (7,) right-arm radians of that state; contacts: everything touching there.
    """

    segment: int
    fraction: float
    arm: np.ndarray
    contacts: tuple[Contact, ...]

    @property
    def links(self) -> tuple[str, ...]:
        return tuple(sorted({c.link for c in self.contacts}))


# ----------------------------------------------------------------------------- files


def mesh_root() -> Path:
    """``<site-packages>/cmeel.prefix/share/example-robot-data/robots/baxter_description``.

    Looks in every ``sys.path`` entry and every site directory. Raises MeshesMissing.
    """
    import site

    tail = Path("cmeel.prefix") / "share" / "example-robot-data" / "robots" / "baxter_description"
    dirs = list(sys.path)
    try:
        dirs += site.getsitepackages() + [site.getusersitepackages()]
    except AttributeError:  # pragma: no cover - virtualenv's old site module
        pass
    for d in dirs:
        cand = Path(d or ".") / tail
        if (cand / "meshes").is_dir():
            return cand
    raise MeshesMissing("example-robot-data is not installed (pip install example-robot-data==6.0.0): "
                        f"no {tail} in any site directory")


def _visual_mesh(geometry, root: Path, cache: dict) -> trimesh.Trimesh:
    """One URDF visual geometry as a mesh in its visual frame (metres)."""
    if geometry.mesh is not None:
        fname = geometry.mesh.filename
        if not fname.startswith(PACKAGE_PREFIX):
            raise MeshesMissing(f"unexpected mesh URI {fname!r} (expected {PACKAGE_PREFIX}...)")
        path = root / fname[len(PACKAGE_PREFIX):]
        if path not in cache:
            if not path.is_file():
                raise MeshesMissing(f"mesh file missing: {path}")
            cache[path] = trimesh.load(path, force="mesh")
        m = cache[path].copy()
        if geometry.mesh.scale is not None:
            m.apply_scale(geometry.mesh.scale)
        return m
    if geometry.box is not None:
        return trimesh.creation.box(extents=geometry.box.size)
    if geometry.cylinder is not None:
        return trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length,
                                         sections=64)
    if geometry.sphere is not None:
        return trimesh.creation.icosphere(subdivisions=3, radius=geometry.sphere.radius)
    raise MeshesMissing(f"visual geometry of unknown type: {geometry!r}")


def _link_visuals(urdf: yourdfpy.URDF, root: Path) -> dict[str, trimesh.Trimesh]:
    """{link: every visual element concatenated, in the link frame} for links that have any."""
    cache: dict = {}
    out = {}
    for name, link in urdf.link_map.items():
        parts = []
        for vis in link.visuals:
            m = _visual_mesh(vis.geometry, root, cache)
            if vis.origin is not None:
                m.apply_transform(vis.origin)
            parts.append(m)
        if parts:
            m = trimesh.util.concatenate(parts)
            out[name] = trimesh.Trimesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64),
                                        process=False)
    return out


# ----------------------------------------------------------------------------- kinematics


def _rotation(axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(M,) angles about a unit axis -> (M, 3, 3) rotations (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(q), np.sin(q)
    t = 1.0 - c
    r = np.empty((len(q), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 0, 2] = t * x * x + c, t * x * y - s * z, t * x * z + s * y
    r[:, 1, 0], r[:, 1, 1], r[:, 1, 2] = t * x * y + s * z, t * y * y + c, t * y * z - s * x
    r[:, 2, 0], r[:, 2, 1], r[:, 2, 2] = t * x * z - s * y, t * y * z + s * x, t * z * z + c
    return r


@dataclass(frozen=True)
class _Joint:
    name: str
    parent: str
    child: str
    kind: str  # "fixed" | "revolute" | "prismatic"
    origin: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,)


def _joint_table(urdf: yourdfpy.URDF) -> list[_Joint]:
    """The URDF's joints in topological order (parents before children)."""
    by_parent: dict[str, list] = {}
    for j in urdf.robot.joints:
        by_parent.setdefault(j.parent, []).append(j)
    order, stack = [], [urdf.base_link]
    while stack:
        link = stack.pop()
        for j in by_parent.get(link, []):
            kind = "revolute" if j.type == "continuous" else j.type
            if kind not in ("fixed", "revolute", "prismatic"):
                raise TruthError(f"joint {j.name}: type {j.type} not supported")
            axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), float)
            if kind == "revolute":
                axis = axis / np.linalg.norm(axis)
            origin = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
            order.append(_Joint(j.name, j.parent, j.child, kind, origin, axis))
            stack.append(j.child)
    return order


# ----------------------------------------------------------------------------- robot


class TruthRobot:
    """Baxter from the URDF with yourdfpy, every raw visual mesh, rigid groups and the ACM.

    Attributes: ``joint_names`` (19 movable joints), ``limits`` {joint: (lo, hi)},
    ``link_names`` (links with geometry), ``group_of`` {link: group root link},
    ``right_arm_links`` (links moved by the right arm), ``visual`` {link: mesh in
    its link frame}.
    """

    def __init__(self, urdf: yourdfpy.URDF, visual: Mapping[str, trimesh.Trimesh]):
        self.urdf = urdf
        self.visual = dict(visual)
        self._joints = _joint_table(urdf)
        movable = [j for j in self._joints if j.kind != "fixed"]
        self.joint_names = tuple(j.name for j in movable)
        if set(self.joint_names) != set(FULL_JOINTS):
            raise TruthError(f"URDF's movable joints {sorted(self.joint_names)} are not Baxter's 19")
        jmap = urdf.joint_map
        self.limits = {n: (float(jmap[n].limit.lower), float(jmap[n].limit.upper)) for n in self.joint_names}
        self.mimic = {n: (jmap[n].mimic.joint, float(jmap[n].mimic.multiplier), float(jmap[n].mimic.offset or 0.0))
                      for n in self.joint_names if jmap[n].mimic is not None}
        self.link_names = tuple(n for n in urdf.link_map if n in self.visual)
        self.group_of = self._groups()
        self.adjacent_groups = frozenset(frozenset((self.group_of[j.parent], self.group_of[j.child]))
                                         for j in movable)
        below = self._subtree(jmap["right_s0"].child)
        self.right_arm_links = tuple(n for n in self.link_names if n in below)
        self.aabb_local = np.stack([np.stack([self.visual[n].vertices.min(0), self.visual[n].vertices.max(0)])
                                    for n in self.link_names])  # (L, 2, 3)
        self._bvh: dict[str, fcl.BVHModel] = {}

    # -- construction

    @classmethod
    def load(cls, urdf_path: Path | str = URDF_PATH, meshes: Path | str | None = None) -> "TruthRobot":
        """Load (cached per paths). Raises MeshesMissing."""
        return _load(str(urdf_path), str(meshes) if meshes is not None else None)

    def _groups(self) -> dict[str, str]:
        parent_joint = {j.child: j for j in self._joints}
        out = {}
        for link in self.urdf.link_map:
            root = link
            while root in parent_joint and parent_joint[root].kind == "fixed":
                root = parent_joint[root].parent
            out[link] = root
        return out

    def _subtree(self, link: str) -> set[str]:
        out, stack = set(), [link]
        while stack:
            n = stack.pop()
            out.add(n)
            stack += [j.child for j in self._joints if j.parent == n]
        return out

    def bvh(self, link: str) -> fcl.BVHModel:
        """The link's FCL BVH (its raw visual mesh, link frame), built once."""
        if link not in self._bvh:
            m = self.visual[link]
            b = fcl.BVHModel()
            b.beginModel(len(m.vertices), len(m.faces))
            b.addSubModel(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))
            b.endModel()
            self._bvh[link] = b
        return self._bvh[link]

    # -- states

    def full_state(self, state: Mapping[str, float]) -> dict[str, float]:
        """Validated copy of a joint state with all 19 joints (mimic joints filled in if absent).

        Raises JointStateError: unknown or missing joint, value not finite or
        outside the URDF limits (1e-6 slack), a mimic joint not equal to its rule.
        """
        unknown = sorted(set(state) - set(self.joint_names))
        if unknown:
            raise JointStateError(f"unknown joints {unknown}")
        out: dict[str, float] = {}
        for n in self.joint_names:
            if n in self.mimic:
                continue
            if n not in state:
                raise JointStateError(f"joint {n} missing (a full state has all of {list(FULL_JOINTS)})")
            out[n] = self._checked(n, state[n])
        for n, (master, mult, off) in self.mimic.items():
            value = mult * out[master] + off
            if n in state and abs(float(state[n]) - value) > _MIMIC_TOL:
                raise JointStateError(f"{n} = {float(state[n])} but it mimics {master}: {mult} * {out[master]} "
                                      f"+ {off} = {value}")
            out[n] = self._checked(n, value)
        return {n: out[n] for n in FULL_JOINTS}

    def _checked(self, name: str, value) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise JointStateError(f"{name}: not a number ({value!r})") from None
        lo, hi = self.limits[name]
        if not math.isfinite(v) or not lo - _LIMIT_TOL <= v <= hi + _LIMIT_TOL:
            raise JointStateError(f"{name} = {v} outside its limits [{lo}, {hi}]")
        return v

    def with_arm(self, state: Mapping[str, float], arm: Sequence[float]) -> dict[str, float]:
        """``state`` with the right arm replaced by ``arm`` (7,) radians."""
        out = dict(state)
        out.update(zip(RIGHT_ARM_JOINTS, map(float, arm)))
        return out

    def sample(self, rng: np.random.Generator) -> dict[str, float]:
        """A full state uniform within every joint's limits (mimic joints follow)."""
        s = {n: float(rng.uniform(*self.limits[n])) for n in self.joint_names if n not in self.mimic}
        return self.full_state(s)

    # -- kinematics

    def link_transforms(self, state: Mapping[str, float]) -> dict[str, np.ndarray]:
        """{link: (4, 4) base-from-link} for every link with geometry, by yourdfpy's FK."""
        full = self.full_state(state)
        self.urdf.update_cfg({n: full[n] for n in self.urdf.actuated_joint_names})
        return {n: np.asarray(self.urdf.get_transform(n, self.urdf.base_link), float) for n in self.link_names}

    def link_meshes(self, state: Mapping[str, float]) -> dict[str, trimesh.Trimesh]:
        """{link: its raw visual mesh posed in the base frame} at a full joint state."""
        out = {}
        for n, pose in self.link_transforms(state).items():
            m = self.visual[n].copy()
            m.apply_transform(pose)
            out[n] = m
        return out

    def batch_transforms(self, arm: np.ndarray, other: Mapping[str, float]) -> dict[str, np.ndarray]:
        """{link: (M, 4, 4)} for M right-arm states ``arm`` (M, 7) radians and fixed ``other`` joints.

        The chain is composed from yourdfpy's parsed joints (origin, axis,
        mimic); tests hold it equal to ``link_transforms``.
        """
        arm = np.atleast_2d(np.asarray(arm, float))
        if arm.ndim != 2 or arm.shape[1] != 7:
            raise JointStateError(f"arm states must be (M, 7), got {arm.shape}")
        base = self.full_state(self.with_arm(other, arm[0]))
        for i, n in enumerate(RIGHT_ARM_JOINTS):
            lo, hi = self.limits[n]
            if not (np.all(np.isfinite(arm[:, i])) and arm[:, i].min() >= lo - _LIMIT_TOL
                    and arm[:, i].max() <= hi + _LIMIT_TOL):
                raise JointStateError(f"{n} outside its limits [{lo}, {hi}] somewhere in the path")
        m = len(arm)
        values = {n: np.full(m, base[n]) for n in self.joint_names}
        for i, n in enumerate(RIGHT_ARM_JOINTS):
            values[n] = arm[:, i]
        poses = {self.urdf.base_link: np.broadcast_to(np.eye(4), (m, 4, 4))}
        for j in self._joints:
            parent = poses[j.parent]
            if j.kind == "fixed":
                poses[j.child] = parent @ j.origin
                continue
            local = np.broadcast_to(j.origin, (m, 4, 4)).copy()
            q = values[j.name]
            if j.kind == "revolute":
                local[:, :3, :3] = j.origin[:3, :3] @ _rotation(j.axis, q)
            else:
                local[:, :3, 3] += (j.origin[:3, :3] @ (q[:, None] * j.axis).T).T
            poses[j.child] = parent @ local
        return {n: poses[n] for n in self.link_names}

    # -- ACM

    def ignored(self, a: str, b: str) -> bool:
        """True if the pair (a, b) is never checked: same rigid group, adjacent groups, or ALWAYS_IN_CONTACT."""
        ga, gb = self.group_of[a], self.group_of[b]
        return (ga == gb or frozenset((ga, gb)) in self.adjacent_groups
                or (a, b) in ALWAYS_IN_CONTACT or (b, a) in ALWAYS_IN_CONTACT)

    def self_pairs(self, whole_robot: bool = False) -> list[tuple[str, str]]:
        """Robot link pairs that are checked: each with a right-arm link (or all, ``whole_robot``), minus the ACM."""
        names, arm = self.link_names, set(self.right_arm_links)
        out = []
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                if (whole_robot or a in arm or b in arm) and not self.ignored(a, b):
                    out.append((a, b) if a in arm or b not in arm else (b, a))
        return out


@functools.lru_cache(maxsize=2)
def _load(urdf_path: str, meshes: str | None) -> TruthRobot:
    path = Path(urdf_path)
    if not path.is_file():
        raise MeshesMissing(f"URDF not found: {path}")
    root = Path(meshes) if meshes else mesh_root()
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True,
                              build_collision_scene_graph=False, load_collision_meshes=False)
    return TruthRobot(urdf, _link_visuals(urdf, root))


def full_state(right: Sequence[float] = RIGHT_UNTUCK, left: Sequence[float] = LEFT_UNTUCK, head_pan: float = 0.0,
               right_gripper: float = FINGER_MAX, left_gripper: float = FINGER_MAX) -> dict[str, float]:
    """A 19-joint state from its parts (arms (7,) radians, head pan radians, finger joints metres).

    ``*_gripper`` is the left finger joint; the right finger joint mimics it (x -1).
    """
    if len(right) != 7 or len(left) != 7:
        raise JointStateError("right and left must each hold 7 values")
    s = dict(zip(RIGHT_ARM_JOINTS, map(float, right)))
    s.update(zip(LEFT_ARM_JOINTS, map(float, left)))
    s["head_pan"] = float(head_pan)
    s["r_gripper_l_finger_joint"], s["r_gripper_r_finger_joint"] = float(right_gripper), -float(right_gripper)
    s["l_gripper_l_finger_joint"], s["l_gripper_r_finger_joint"] = float(left_gripper), -float(left_gripper)
    return {n: s[n] for n in FULL_JOINTS}


def other_joints(state: Mapping[str, float]) -> dict[str, float]:
    """Every joint of ``state`` but the right arm's."""
    return {n: float(v) for n, v in state.items() if n not in RIGHT_ARM_JOINTS}


# ----------------------------------------------------------------------------- world meshes


def _segments(radius: float, tol: float = ROUND_TOL) -> int:
    """Segments per half turn so a chord stays within ``tol`` metres of a circle of ``radius``."""
    return max(32, int(math.ceil(math.pi / math.acos(max(1.0 - tol / max(radius, 1e-9), -1.0)))))


def primitive_mesh(obstacle) -> trimesh.Trimesh:
    """A base-frame mesh of one world obstacle (Box, Sphere, Capsule, Cylinder, MeshObstacle).

    Duck-typed on the class name and its fields (size / radius / length /
    vertices, faces; pose (4, 4)). Round shapes are tessellated with their
    vertices on the true surface and no face more than ``ROUND_TOL`` (0.1 mm)
    inside it (spheres up to r = 0.35 m). Raises WorldMeshError.
    """
    kind = type(obstacle).__name__
    try:
        pose = np.asarray(obstacle.pose, float).reshape(4, 4)
        if kind == "Box":
            m = trimesh.creation.box(extents=np.asarray(obstacle.size, float))
        elif kind == "Sphere":
            r = float(obstacle.radius)
            m = trimesh.creation.icosphere(subdivisions=4 if r < 0.08 else 5, radius=r)
        elif kind == "Capsule":
            r = float(obstacle.radius)
            n = _segments(r)
            m = trimesh.creation.capsule(height=float(obstacle.length), radius=r, count=[2 * n, n])
        elif kind == "Cylinder":
            r = float(obstacle.radius)
            m = trimesh.creation.cylinder(radius=r, height=float(obstacle.length), sections=2 * _segments(r))
        elif kind == "MeshObstacle":
            m = trimesh.Trimesh(np.asarray(obstacle.vertices, float), np.asarray(obstacle.faces, np.int64),
                                process=False)
        else:
            raise WorldMeshError(f"obstacle of unknown kind {kind}")
    except (AttributeError, TypeError, ValueError) as exc:
        if isinstance(exc, WorldMeshError):
            raise
        raise WorldMeshError(f"malformed {kind} obstacle: {exc}") from exc
    m.apply_transform(pose)
    return m


def world_meshes(world) -> tuple[list[trimesh.Trimesh], list[str]]:
    """(meshes, names) of a ``trainer.worlds.World`` (anything with ``.obstacles``), base frame."""
    obstacles = list(getattr(world, "obstacles", world))
    return [primitive_mesh(o) for o in obstacles], [str(getattr(o, "name", i)) for i, o in enumerate(obstacles)]


# ----------------------------------------------------------------------------- checker


def _bvh_of(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    b = fcl.BVHModel()
    b.beginModel(len(mesh.vertices), len(mesh.faces))
    b.addSubModel(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    b.endModel()
    return b


def _aabbs(local: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Local AABBs (L, 2, 3) under poses (M, L, 4, 4) -> world AABBs (M, L, 2, 3) (conservative)."""
    corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)
    pts = np.stack([local[:, corners[:, k], k] for k in range(3)], -1)  # (L, 8, 3)
    world = np.einsum("mlij,lkj->mlki", poses[..., :3, :3], pts) + poses[..., None, :3, 3]
    return np.stack([world.min(2), world.max(2)], 2)


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """AABBs (..., 2, 3) vs (..., 2, 3) -> (...) bool."""
    return np.all((a[..., 0, :] <= b[..., 1, :]) & (b[..., 0, :] <= a[..., 1, :]), axis=-1)


class TruthChecker:
    """Robot (TruthRobot) vs a world of meshes and a floor, with FCL. Not thread-safe.

    world_meshes: base-frame meshes; names: one per mesh (default "0", "1", ...);
    floor_z: the floor half-space's top (metres), None for no floor.
    """

    def __init__(self, robot: TruthRobot, world_meshes: Sequence[trimesh.Trimesh], floor_z: float | None = FLOOR_Z,
                 names: Sequence[str] | None = None):
        self.robot = robot
        self.names = [str(i) for i in range(len(world_meshes))] if names is None else [str(n) for n in names]
        if len(self.names) != len(world_meshes):
            raise WorldMeshError(f"{len(self.names)} names for {len(world_meshes)} meshes")
        self.floor_z = floor_z
        self._geom_name: dict[int, str] = {}
        self._world_objs = []
        for mesh, name in zip(world_meshes, self.names):
            if len(mesh.faces) == 0:
                raise WorldMeshError(f"world mesh {name!r} has no faces")
            geom = _bvh_of(mesh)
            self._geom_name[id(geom)] = name
            self._world_objs.append((geom, fcl.CollisionObject(geom, fcl.Transform())))
        self._world_aabb = (np.stack([np.stack([m.vertices.min(0), m.vertices.max(0)]) for m in world_meshes])
                            if len(world_meshes) else np.zeros((0, 2, 3)))
        self._manager = fcl.DynamicAABBTreeCollisionManager()
        if self._world_objs:
            self._manager.registerObjects([o for _, o in self._world_objs])
            self._manager.setup()
        self._floor = (fcl.CollisionObject(fcl.Halfspace(np.array([0.0, 0.0, 1.0]), float(floor_z)), fcl.Transform())
                       if floor_z is not None else None)
        self._objs = {n: fcl.CollisionObject(robot.bvh(n), fcl.Transform()) for n in robot.link_names}
        self._index = {n: i for i, n in enumerate(robot.link_names)}
        self._pairs = {w: np.array([[self._index[a], self._index[b]] for a, b in robot.self_pairs(w)], int)
                       for w in (False, True)}
        self._arm_idx = np.array([self._index[n] for n in robot.right_arm_links], int)

    # -- public

    def state_collisions(self, state: Mapping[str, float], whole_robot: bool = False) -> list[Contact]:
        """Every contact at one full joint state (empty = free).

        whole_robot=False: the right arm's links vs world, floor and the rest
        of the robot (the ACM applied); True: every link and every checked pair.
        """
        full = self.robot.full_state(state)
        arm = np.array([[full[n] for n in RIGHT_ARM_JOINTS]])
        poses = self._stack(self.robot.batch_transforms(arm, other_joints(full)))
        return self._contacts(poses[0], _aabbs(self.robot.aabb_local, poses)[0], whole_robot)

    def state_free(self, state: Mapping[str, float], whole_robot: bool = False) -> bool:
        return not self.state_collisions(state, whole_robot)

    def path_collisions(self, arm_path: np.ndarray, other_joints: Mapping[str, float],
                        resolution: float = 0.005) -> PathHit | None:
        """First colliding state of a right-arm path, or None if it is free throughout.

        arm_path: (M, 7) waypoints, radians; each segment is interpolated
        linearly with steps of at most ``resolution`` rad in every joint (both
        ends included). other_joints: the other 12 joints (fixed along the path).
        Only the right arm's contacts count (whole_robot=False).
        """
        path = np.atleast_2d(np.asarray(arm_path, float))
        if path.ndim != 2 or path.shape[1] != 7 or len(path) < 1 or not np.all(np.isfinite(path)):
            raise JointStateError(f"arm_path must be a finite (M, 7) array, got shape {path.shape}")
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution}")
        states, seg, frac = _interpolate(path, resolution)
        for lo in range(0, len(states), 512):
            chunk = states[lo:lo + 512]
            poses = self._stack(self.robot.batch_transforms(chunk, other_joints))
            boxes = _aabbs(self.robot.aabb_local, poses)
            for k in range(len(chunk)):
                contacts = self._contacts(poses[k], boxes[k], False)
                if contacts:
                    i = lo + k
                    return PathHit(int(seg[i]), float(frac[i]), states[i].copy(), tuple(contacts))
        return None

    def clearance(self, state: Mapping[str, float], links: Iterable[str] | None = None) -> tuple[float, str, str]:
        """(distance m, link, obstacle) of the nearest world obstacle to ``links`` (default: the right arm).

        Distances are FCL's mesh-mesh distances (0 when touching or penetrating);
        inf with an empty world.
        """
        full = self.robot.full_state(state)
        poses = self.robot.link_transforms(full)
        names = list(self.robot.right_arm_links if links is None else links)
        if not names or not self._world_objs:
            return (math.inf, "", "")
        stacked = np.stack([poses[n] for n in names])[None]  # (1, K, 4, 4)
        local = self.robot.aabb_local[[self.robot.link_names.index(n) for n in names]]
        boxes = _aabbs(local, stacked)[0]  # (K, 2, 3)
        gap = np.maximum(np.maximum(boxes[:, None, 0] - self._world_aabb[None, :, 1],
                                    self._world_aabb[None, :, 0] - boxes[:, None, 1]), 0.0)
        bound = np.linalg.norm(gap, axis=-1)  # (K, W) lower bounds of each pair's distance
        best = (math.inf, "", "")
        req = fcl.DistanceRequest()
        for k, j in zip(*np.unravel_index(np.argsort(bound, axis=None), bound.shape)):
            if bound[k, j] >= best[0]:
                break
            obj = self._objs[names[k]]
            obj.setTransform(fcl.Transform(poses[names[k]][:3, :3], poses[names[k]][:3, 3]))
            d = max(float(fcl.distance(obj, self._world_objs[j][1], req, fcl.DistanceResult())), 0.0)
            if d < best[0]:
                best = (d, names[k], self.names[j])
        return best

    # -- internals

    def _stack(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack([poses[n] for n in self.robot.link_names], axis=1)  # (M, L, 4, 4)

    def _contacts(self, poses: np.ndarray, boxes: np.ndarray, whole_robot: bool) -> list[Contact]:
        """Contacts at one state: poses (L, 4, 4), world AABBs (L, 2, 3) of every link."""
        names = self.robot.link_names
        moving = np.arange(len(names)) if whole_robot else self._arm_idx
        pairs = self._pairs[whole_robot]
        cand = pairs[_overlap(boxes[pairs[:, 0]], boxes[pairs[:, 1]])] if len(pairs) else pairs
        near_world = (_overlap(boxes[moving][:, None], self._world_aabb[None]).any(1)
                      if len(self._world_aabb) else np.zeros(len(moving), bool))
        near_floor = (boxes[moving, 0, 2] <= self.floor_z) if self.floor_z is not None else np.zeros(len(moving), bool)
        touched = set(cand.reshape(-1)) | set(moving[near_world | near_floor])
        for i in touched:
            p = poses[i]
            self._objs[names[i]].setTransform(fcl.Transform(p[:3, :3], p[:3, 3]))
        out: list[Contact] = []
        req = fcl.CollisionRequest()
        for i in moving[near_world]:
            out += [Contact(names[i], other, "world") for other in self._world_hits(self._objs[names[i]])]
        for i in moving[near_floor]:
            if fcl.collide(self._objs[names[i]], self._floor, req, fcl.CollisionResult()) > 0:
                out.append(Contact(names[i], "floor", "floor"))
        for a, b in cand:
            if fcl.collide(self._objs[names[a]], self._objs[names[b]], req, fcl.CollisionResult()) > 0:
                out.append(Contact(names[a], names[b], "self"))
        return out

    def _world_hits(self, obj: fcl.CollisionObject) -> list[str]:
        """Names of the world meshes ``obj`` (posed) collides with, through the broadphase manager."""
        hits: list[str] = []
        req = fcl.CollisionRequest(num_max_contacts=1)

        def callback(o1, o2, _data) -> bool:
            res = fcl.CollisionResult()
            if fcl.collide(o1, o2, req, res) > 0 and res.contacts:
                c = res.contacts[0]
                name = self._geom_name.get(id(c.o1), self._geom_name.get(id(c.o2)))
                if name is not None and name not in hits:
                    hits.append(name)
            return False

        self._manager.collide(obj, None, callback)
        return hits


def _interpolate(path: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Waypoints (M, 7) -> (states (K, 7), segment index (K,), fraction (K,)), steps <= resolution (max-norm)."""
    if len(path) == 1:
        return path.copy(), np.zeros(1, int), np.zeros(1)
    states, seg, frac = [path[:1]], [np.zeros(1, int)], [np.zeros(1)]
    for i in range(len(path) - 1):
        n = max(1, int(math.ceil(np.abs(path[i + 1] - path[i]).max() / resolution - 1e-12)))
        t = np.arange(1, n + 1) / n
        states.append(path[i] + t[:, None] * (path[i + 1] - path[i]))
        seg.append(np.full(n, i))
        frac.append(t)
    return np.concatenate(states), np.concatenate(seg), np.concatenate(frac)


# ----------------------------------------------------------------------------- ACM survey


def acm_survey(n: int = 2000, seed: int = 0) -> list[tuple[str, str, float]]:
    """Contact frequency of every non-adjacent link pair with a right-arm link over n random full states.

    Returns [(a, b, fraction)] sorted by fraction, highest first (pairs never in contact left out).
    """
    robot = TruthRobot.load()
    checker = TruthChecker(robot, [], floor_z=None)
    rng = np.random.default_rng(seed)
    counts: dict[tuple[str, str], int] = {}
    for _ in range(n):
        for c in checker.state_collisions(robot.sample(rng)):
            if c.kind == "self":
                counts[(c.link, c.other)] = counts.get((c.link, c.other), 0) + 1
    return sorted(((a, b, k / n) for (a, b), k in counts.items()), key=lambda r: -r[2])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Ground-truth checker utilities.")
    ap.add_argument("--acm-survey", action="store_true", help="print contact frequencies of non-adjacent pairs")
    ap.add_argument("--states", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.acm_survey:
        for a, b, f in acm_survey(args.states, args.seed):
            print(f"{f:6.1%}  {a} - {b}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Shared helpers for the planning-engine tests (robot, collision, scene, perception, sampler, planner).

Everything here uses the real robot model, real FCL and real trimesh: these are
conveniences for building test situations, never stand-ins for the engine.
"""

from __future__ import annotations

import functools

import fcl
import numpy as np
import trimesh

from service.collision import CollisionChecker
from service.robot import Robot, RobotState, load_robot
from service.scene import Box, Scene, bvh_model, translation

# A start and a goal whose straight joint-space segment sweeps the forearm and
# wrist horizontally in front of the robot (right_s0 from -0.7 to 0.7 rad).
BLOCKED_START = np.array([-0.7, -0.3, 0.0, 1.0, 0.0, 0.8, 0.0])
BLOCKED_GOAL = np.array([0.7, -0.3, 0.0, 1.0, 0.0, 0.8, 0.0])


@functools.lru_cache(maxsize=1)
def robot() -> Robot:
    return load_robot()


def fcl_mesh_object(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    """A BVH collision object of a trimesh (identity transform)."""
    return fcl.CollisionObject(bvh_model(mesh), fcl.Transform())


@functools.lru_cache(maxsize=1)
def _direct_objects():
    r = robot()
    return {k: fcl_mesh_object(m) for k, m in r.body_meshes.items()}


def direct_robot_hits(q: np.ndarray, state=None) -> list:
    """Pairs that collide at right-arm state q (7,) by plain pairwise fcl.collide on the vendored meshes.

    Independent of the checker's broadphase and pre-pass: one BVH per body, posed
    from ``Robot.body_poses`` (tested against yourdfpy). Pairs: every arm body
    (fingers included) vs every other body the allowed-collision matrix does not
    allow. ``state`` fixes the other joints (default RobotState.default()).
    Returns [(arm body, other body), ...].
    """
    from service.robot import ARM_BODIES, WORLD_BODIES, RobotState

    r = robot()
    st = (state or RobotState.default()).with_arm(np.asarray(q, float))
    objs = _direct_objects()
    poses = r.body_poses(st)
    placed = {}
    for name in ARM_BODIES + WORLD_BODIES:
        obj = objs[r.mesh_key(name, st)]
        placed[name] = obj
    hits = []
    for i, a in enumerate(ARM_BODIES):
        for b in ARM_BODIES[i + 1:] + WORLD_BODIES:
            if r.allowed(a, b):
                continue
            for name in (a, b):
                placed[name].setTransform(fcl.Transform(poses[name][:3, :3], poses[name][:3, 3]))
            if fcl.collide(placed[a], placed[b], fcl.CollisionRequest(), fcl.CollisionResult()):
                hits.append((a, b))
    return hits


def link_points(q: np.ndarray, link: int) -> np.ndarray:
    """(V, 3) base-frame vertices of arm body ``link``'s collision mesh at state q (7,)."""
    r = robot()
    pose = r.fk(np.asarray(q, float))[link]
    v = np.asarray(r.link_meshes[link].vertices)
    return v @ pose[:3, :3].T + pose[:3, 3]


def sphere_centres(qs: np.ndarray, checker: CollisionChecker | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The checker's bounding spheres at states qs (N, 7): centres (N, S, 3) base frame, radii (S,)."""
    r = robot()
    p = (checker or empty_checker())._packed
    poses = r.fk(np.asarray(qs, float))[:, p["sl"]]  # (N, S, 4, 4)
    c = np.einsum("nsij,sj->nsi", poses[..., :3, :3], p["sc"]) + poses[..., :3, 3]
    return c, p["sr"]


def blocked_box(size=(0.12, 0.12, 0.12)) -> Box:
    """A box where the wrist is halfway along BLOCKED_START -> BLOCKED_GOAL."""
    mid = 0.5 * (BLOCKED_START + BLOCKED_GOAL)
    return Box(tuple(size), translation(link_points(mid, 6).mean(0)))


def blocked_scene(size=(0.12, 0.12, 0.12)) -> Scene:
    return Scene((blocked_box(size),))


def empty_checker(fast: bool = True) -> CollisionChecker:
    return CollisionChecker(robot(), Scene(), fast=fast)


def free_states(rng: np.random.Generator, n: int, checker: CollisionChecker | None = None) -> np.ndarray:
    """(n, 7) uniformly random states that ``checker`` (default: empty scene) says are free."""
    checker = checker or empty_checker()
    out = []
    while sum(len(o) for o in out) < n:
        qs = robot().sample_uniform(rng, 4 * n)
        out.append(qs[checker.check(qs)])
    return np.concatenate(out)[:n]


# ----------------------------------------------------------------------------- the independent judge


@functools.lru_cache(maxsize=1)
def truth_robot():
    """benchmarks.truth's robot: yourdfpy FK + every raw visual mesh; shares no code with service.robot."""
    from benchmarks.truth import TruthRobot

    return TruthRobot.load()


def truth_checker(scene: Scene):
    """A benchmarks.truth.TruthChecker of ``scene``'s primitives (exact tessellations) and its floor (if any)."""
    from benchmarks.truth import TruthChecker, world_meshes

    meshes, names = world_meshes(scene.obstacles)
    return TruthChecker(truth_robot(), meshes, floor_z=scene.floor_z, names=names)


def truth_path_hits(judge, path: np.ndarray, state: RobotState | None = None) -> list:
    """Contacts the independent truth finds along a right-arm path (M, 7), every 5 mrad, [] when free.

    The other joints are ``state``'s (default RobotState.default(): left arm untucked, head 0).
    A state without gripper openings means "any opening" to the service (it checks their
    envelope), so the path is judged with both grippers closed and with both fully open.
    Returns [((right, left) opening m, PathHit), ...].
    """
    from benchmarks.truth import FINGER_MAX, full_state, other_joints

    st = state or RobotState.default()
    openings = {(g if st.right_gripper is None else st.right_gripper, g if st.left_gripper is None else st.left_gripper)
                for g in (0.0, FINGER_MAX)}
    hits = []
    for right, left in sorted(openings):
        other = other_joints(full_state(left=st.left, head_pan=st.head_pan, right_gripper=right, left_gripper=left))
        hit = judge.path_collisions(np.asarray(path, float), other)
        if hit is not None:
            hits.append(((right, left), hit))
    return hits

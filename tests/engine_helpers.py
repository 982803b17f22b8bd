"""Shared helpers for the planning-engine tests (robot, collision, scene, perception, sampler, planner).

Everything here uses the real robot model, real FCL and real trimesh: these are
conveniences for building test situations, never stand-ins for the engine.
"""

from __future__ import annotations

import functools

import fcl
import numpy as np
import trimesh

from service.collision import CollisionChecker, robot_geometry
from service.robot import Robot, load_robot
from service.scene import Box, Scene, translation

# A start and a goal whose straight joint-space segment sweeps the forearm and
# wrist horizontally in front of the robot (right_s0 from -0.7 to 0.7 rad).
BLOCKED_START = np.array([-0.7, -0.3, 0.0, 1.0, 0.0, 0.8, 0.0])
BLOCKED_GOAL = np.array([0.7, -0.3, 0.0, 1.0, 0.0, 0.8, 0.0])


@functools.lru_cache(maxsize=1)
def robot() -> Robot:
    return load_robot()


def fcl_mesh_object(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    """A BVH collision object of a trimesh (identity transform)."""
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


@functools.lru_cache(maxsize=1)
def _direct_objects():
    r = robot()
    links = [fcl_mesh_object(m) for m in r.link_meshes]
    fixed = {name: fcl_mesh_object(m) for name, m in r.fixed_meshes.items()}
    return links, fixed


def direct_robot_hits(q: np.ndarray) -> list:
    """Pairs that collide at state q (7,) by plain pairwise fcl.collide on the vendored meshes.

    Independent of the checker's broadphase and pre-pass: one BVH per body, posed
    from ``Robot.fk`` (itself tested against yourdfpy). Pairs: every arm body vs
    every fixed body except the bolted (0, torso) pair, and every arm pair that
    the allowed-collision matrix does not allow. Returns [(i, name_or_j), ...].
    """
    r = robot()
    links, fixed = _direct_objects()
    poses = r.fk(np.asarray(q, float))
    for obj, pose in zip(links, poses):
        obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
    hits = []
    for i in range(r.dof):
        for name, other in fixed.items():
            if (i, name) in r.allowed_fixed:
                continue
            if fcl.collide(links[i], other, fcl.CollisionRequest(), fcl.CollisionResult()):
                hits.append((i, name))
        for j in range(i + 1, r.dof):
            if (i, j) in r.allowed_pairs:
                continue
            if fcl.collide(links[i], links[j], fcl.CollisionRequest(), fcl.CollisionResult()):
                hits.append((i, j))
    return hits


def link_points(q: np.ndarray, link: int) -> np.ndarray:
    """(V, 3) base-frame vertices of arm body ``link``'s collision mesh at state q (7,)."""
    r = robot()
    pose = r.fk(np.asarray(q, float))[link]
    v = np.asarray(r.link_meshes[link].vertices)
    return v @ pose[:3, :3].T + pose[:3, 3]


def sphere_centres(qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The checker's bounding spheres at states qs (N, 7): centres (N, S, 3) base frame, radii (S,)."""
    r = robot()
    g = robot_geometry(r)
    poses = r.fk(np.asarray(qs, float))[:, g.sphere_link]  # (N, S, 4, 4)
    c = np.einsum("nsij,sj->nsi", poses[..., :3, :3], g.sphere_centres) + poses[..., :3, 3]
    return c, g.sphere_radii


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

"""Obstacles: primitives and meshes (ground truth, tests) or occupied voxels (perception).

A :class:`Scene` is an immutable list of obstacles in Baxter's base frame
(metres). It turns itself into an FCL broadphase manager for collision checks
and into one trimesh for ray casting (rendering, visualisation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union

import fcl
import numpy as np
import trimesh

from ._prepass import FULL_CELL


class SceneError(ValueError):
    """An obstacle is malformed (non-positive size, NaN pose, empty mesh...)."""


def _check_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise SceneError("obstacle pose must be a finite 4x4 matrix")
    return pose


def _positive(name: str, *values: float) -> None:
    for v in values:
        if not (np.isfinite(v) and v > 0):
            raise SceneError(f"{name} must be positive and finite, got {v}")


# Polygonal meshes of round primitives are scaled to circumscribe the true shape,
# so a mesh-based collision check never misses a contact with the primitive.
_SEG = 24
_CIRCUM = 1.0 / np.cos(np.pi / _SEG) / np.cos(np.pi / _SEG)  # around the axis and along the caps
_ICO2_SCALE = 1.025


def _to_local(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (np.asarray(p, float) - pose[:3, 3]) @ pose[:3, :3]


def translation(xyz) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = xyz
    return pose


@dataclass(frozen=True)
class Box:
    """Axis-aligned in its own frame; ``size`` = full extents (x, y, z) in metres."""

    size: tuple[float, float, float]
    pose: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    color: tuple[int, int, int] = (150, 150, 150)
    name: str = "box"

    def __post_init__(self) -> None:
        _positive("box size", *self.size)
        object.__setattr__(self, "pose", _check_pose(self.pose))

    def fcl_geometry(self):
        return fcl.Box(*self.size)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) base-frame points -> (N,) signed distance to the box (negative inside)."""
        local = _to_local(self.pose, p)
        q = np.abs(local) - np.asarray(self.size) / 2.0
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.creation.box(extents=self.size, transform=self.pose)


@dataclass(frozen=True)
class Sphere:
    radius: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    color: tuple[int, int, int] = (150, 150, 150)
    name: str = "sphere"

    def __post_init__(self) -> None:
        _positive("sphere radius", self.radius)
        object.__setattr__(self, "pose", _check_pose(self.pose))

    def fcl_geometry(self):
        return fcl.Sphere(self.radius)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - self.pose[:3, 3], axis=1) - self.radius

    def mesh(self) -> trimesh.Trimesh:
        # Circumscribed: the icosphere's faces stay outside the true sphere.
        m = trimesh.creation.icosphere(subdivisions=2, radius=self.radius * _ICO2_SCALE)
        m.apply_transform(self.pose)
        return m


@dataclass(frozen=True)
class Capsule:
    """Cylinder of ``length`` along its local z with hemispherical caps of ``radius``."""

    radius: float
    length: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    color: tuple[int, int, int] = (150, 150, 150)
    name: str = "capsule"

    def __post_init__(self) -> None:
        _positive("capsule radius/length", self.radius, self.length)
        object.__setattr__(self, "pose", _check_pose(self.pose))

    def fcl_geometry(self):
        return fcl.Capsule(self.radius, self.length)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        local = _to_local(self.pose, p)
        h = self.length / 2.0
        local[:, 2] -= np.clip(local[:, 2], -h, h)
        return np.linalg.norm(local, axis=1) - self.radius

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.creation.capsule(height=self.length, radius=self.radius * _CIRCUM, count=[_SEG, _SEG])
        m.apply_transform(self.pose)
        return m


@dataclass(frozen=True)
class Cylinder:
    radius: float
    length: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    color: tuple[int, int, int] = (150, 150, 150)
    name: str = "cylinder"

    def __post_init__(self) -> None:
        _positive("cylinder radius/length", self.radius, self.length)
        object.__setattr__(self, "pose", _check_pose(self.pose))

    def fcl_geometry(self):
        return fcl.Cylinder(self.radius, self.length)

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        local = _to_local(self.pose, p)
        d = np.stack([np.linalg.norm(local[:, :2], axis=1) - self.radius, np.abs(local[:, 2]) - self.length / 2.0], 1)
        return np.minimum(d.max(axis=1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=1)

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.creation.cylinder(radius=self.radius * _CIRCUM, height=self.length, sections=_SEG)
        m.apply_transform(self.pose)
        return m


@dataclass(frozen=True)
class MeshObstacle:
    """A triangle mesh; vertices (V, 3) in the obstacle frame, faces (F, 3)."""

    vertices: np.ndarray = field(repr=False)
    faces: np.ndarray = field(repr=False)
    pose: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    color: tuple[int, int, int] = (150, 150, 150)
    name: str = "mesh"

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, np.float64)
        f = np.asarray(self.faces, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.all(np.isfinite(v)):
            raise SceneError("mesh vertices must be a finite (V>0, 3) array")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v):
            raise SceneError("mesh faces must be (F>0, 3) indices into the vertices")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "pose", _check_pose(self.pose))

    def fcl_geometry(self):
        bvh = fcl.BVHModel()
        bvh.beginModel(len(self.vertices), len(self.faces))
        bvh.addSubModel(self.vertices, self.faces)
        bvh.endModel()
        return bvh

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.Trimesh(self.vertices, self.faces, process=False)
        m.apply_transform(self.pose)
        return m


@dataclass(frozen=True)
class VoxelOccupancy:
    """Occupied voxel centres (N, 3) in the base frame, cubes of edge ``voxel_size`` metres.

    ``cells`` (N,) uint32, optional: which of each voxel's 3 x 3 x 3 sub-cells (edge voxel_size / 3) are
    occupied, bit (a * 3 + b) * 3 + c for sub-cell (a, b, c) along x, y, z; FULL_CELL (all 27 bits, the
    default) is the whole cube. Perception trims seen surface voxels this way (the part in front of the
    surface, which the camera saw to be free).
    """

    centers: np.ndarray = field(repr=False)
    voxel_size: float
    name: str = "occupancy"
    color: tuple[int, int, int] = (200, 60, 60)
    cells: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.centers, np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(c)):
            raise SceneError("voxel centres must be finite")
        _positive("voxel size", self.voxel_size)
        object.__setattr__(self, "centers", c)
        if self.cells is not None:
            cells = np.asarray(self.cells)
            if cells.shape != (len(c),) or np.any(cells <= 0) or np.any(cells > FULL_CELL):
                raise SceneError("cells must be (N,) non-empty sub-cell masks of at most 27 bits")
            cells = cells.astype(np.uint32)
            object.__setattr__(self, "cells", None if np.all(cells == FULL_CELL) else cells)

    def __len__(self) -> int:
        return len(self.centers)

    def sub_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """The occupied sub-cells of the trimmed voxels as boxes: (centres (B, 3), sizes (B, 3))."""
        if self.cells is None:
            return np.zeros((0, 3)), np.zeros((0, 3))
        part = np.nonzero(self.cells != FULL_CELL)[0]
        bits = (self.cells[part, None] >> np.arange(27, dtype=np.uint32)) & 1
        which, bit = np.nonzero(bits)
        abc = np.stack([bit // 9, (bit // 3) % 3, bit % 3], axis=1)
        s = self.voxel_size / 3.0
        centres = self.centers[part[which]] + (abc - 1) * s
        return centres, np.full((len(centres), 3), s)

    def column_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """The voxels as boxes merging vertical runs of whole voxels, and a box per occupied sub-cell of a
        trimmed voxel: (centres (B, 3), sizes (B, 3)); same union of space."""
        if len(self.centers) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        if self.cells is not None:
            whole = self.cells == FULL_CELL
            cw, sw = VoxelOccupancy(self.centers[whole], self.voxel_size).column_boxes()
            cp, sp = self.sub_boxes()
            return np.concatenate([cw, cp]), np.concatenate([sw, sp])
        v = self.voxel_size
        lo = self.centers.min(0)
        idx = np.rint((self.centers - lo) / v).astype(np.int64)
        order = np.lexsort((idx[:, 2], idx[:, 1], idx[:, 0]))
        idx = idx[order]
        new_run = np.ones(len(idx), bool)
        new_run[1:] = (idx[1:, 0] != idx[:-1, 0]) | (idx[1:, 1] != idx[:-1, 1]) | (idx[1:, 2] != idx[:-1, 2] + 1)
        starts = np.nonzero(new_run)[0]
        ends = np.append(starts[1:], len(idx)) - 1
        first, last = idx[starts], idx[ends]
        count = last[:, 2] - first[:, 2] + 1
        centres = lo + first * v
        centres[:, 2] += (count - 1) * v / 2.0
        sizes = np.stack([np.full(len(count), v), np.full(len(count), v), count * v], axis=1)
        return centres, sizes

    def mesh(self) -> trimesh.Trimesh:
        if len(self.centers) == 0:
            return trimesh.Trimesh()
        if self.cells is not None:
            centres, sizes = self.column_boxes()
            box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
            verts = (box.vertices[None] * sizes[:, None] + centres[:, None]).reshape(-1, 3)
            faces = (box.faces[None] + (np.arange(len(centres)) * len(box.vertices))[:, None, None]).reshape(-1, 3)
            return trimesh.Trimesh(verts, faces, process=False)
        box = trimesh.creation.box(extents=[self.voxel_size] * 3)
        n = len(self.centers)
        verts = (box.vertices[None] + self.centers[:, None]).reshape(-1, 3)
        faces = (box.faces[None] + (np.arange(n) * len(box.vertices))[:, None, None]).reshape(-1, 3)
        return trimesh.Trimesh(verts, faces, process=False)


Primitive = Union[Box, Sphere, Capsule, Cylinder, MeshObstacle]
Obstacle = Union[Box, Sphere, Capsule, Cylinder, MeshObstacle, VoxelOccupancy]


def bvh_model(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    """An FCL BVH (triangle soup) of a mesh."""
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    bvh.endModel()
    return bvh


def _fcl_transform(pose: np.ndarray) -> fcl.Transform:
    return fcl.Transform(pose[:3, :3], pose[:3, 3])


@dataclass(frozen=True)
class Scene:
    """An immutable collection of obstacles in the robot's base frame."""

    obstacles: tuple[Obstacle, ...] = ()
    floor_z: float | None = None  # a floor: everything below this height (base frame z) is solid

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        if self.floor_z is not None and not np.isfinite(self.floor_z):
            raise SceneError("floor_z must be finite")

    def __len__(self) -> int:
        return len(self.obstacles)

    def with_obstacles(self, *more: Obstacle) -> "Scene":
        return Scene(self.obstacles + tuple(more), self.floor_z)

    def fcl_objects(self) -> list[fcl.CollisionObject]:
        """One FCL object per primitive, one per voxel (a box each) for occupancies."""
        objs: list[fcl.CollisionObject] = []
        for ob in self.obstacles:
            if isinstance(ob, VoxelOccupancy):
                # Vertical runs of voxels become one FCL box each (same union, ~5x fewer objects).
                for centre, size in zip(*ob.column_boxes()):
                    objs.append(fcl.CollisionObject(fcl.Box(*size), fcl.Transform(centre)))
            elif isinstance(ob, Box):
                objs.append(fcl.CollisionObject(ob.fcl_geometry(), _fcl_transform(ob.pose)))
            else:
                objs.append(fcl.CollisionObject(bvh_model(ob.mesh()), fcl.Transform()))
        if self.floor_z is not None:
            slab = fcl.Box(20.0, 20.0, 1.0)
            objs.append(fcl.CollisionObject(slab, fcl.Transform(np.array([0.0, 0.0, self.floor_z - 0.5]))))
        return objs

    def fcl_manager(self) -> tuple[fcl.DynamicAABBTreeCollisionManager, list[fcl.CollisionObject]]:
        """A set-up broadphase manager; the object list is returned to keep it alive."""
        objs = self.fcl_objects()
        manager = fcl.DynamicAABBTreeCollisionManager()
        if objs:
            manager.registerObjects(objs)
        manager.setup()
        return manager, objs

    def bounds(self) -> np.ndarray | None:
        """(2, 3) axis-aligned bounds of all obstacles, or None for an empty scene."""
        meshes = [m for m in (ob.mesh() for ob in self.obstacles) if len(m.vertices)]
        if not meshes:
            return None
        pts = np.concatenate([m.vertices for m in meshes])
        return np.stack([pts.min(0), pts.max(0)])

    def to_trimesh(self) -> trimesh.Trimesh:
        """All obstacles as one mesh (per-face colours set), for ray casting."""
        parts = []
        for ob in self.obstacles:
            m = ob.mesh()
            if len(m.faces) == 0:
                continue
            m.visual.face_colors = np.array([*ob.color, 255], dtype=np.uint8)
            parts.append(m)
        if not parts:
            return trimesh.Trimesh()
        return trimesh.util.concatenate(parts)

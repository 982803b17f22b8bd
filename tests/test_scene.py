"""service.scene: analytic distances vs trimesh, circumscribing meshes, voxel columns, FCL objects, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from service.scene import (
    Box,
    Capsule,
    Cylinder,
    MeshObstacle,
    Scene,
    SceneError,
    Sphere,
    VoxelOccupancy,
    translation,
)


def _pose(rng) -> np.ndarray:
    pose = trimesh.transformations.random_rotation_matrix(rng.random(3))
    pose[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return pose


def _unit(rng, n) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _primitives(rng):
    return [
        Box((0.3, 0.12, 0.5), _pose(rng)),
        Sphere(0.17, _pose(rng)),
        Capsule(0.08, 0.4, _pose(rng)),
        Cylinder(0.11, 0.3, _pose(rng)),
    ]


def _fine_mesh(ob) -> trimesh.Trimesh:
    """A finely tessellated mesh of the true primitive (vertices on the true surface)."""
    if isinstance(ob, Box):
        m = trimesh.creation.box(extents=ob.size)
    elif isinstance(ob, Sphere):
        m = trimesh.creation.icosphere(subdivisions=4, radius=ob.radius)
    elif isinstance(ob, Capsule):
        m = trimesh.creation.capsule(height=ob.length, radius=ob.radius, count=[32, 128])
    else:
        m = trimesh.creation.cylinder(radius=ob.radius, height=ob.length, sections=256)
    m.apply_transform(ob.pose)
    return m


def _true_surface_points(ob, rng, n=3000) -> np.ndarray:
    """Points exactly on the primitive's true surface (analytic), in the base frame."""
    if isinstance(ob, Box):
        half = np.asarray(ob.size) / 2
        p = rng.uniform(-1, 1, (n, 3)) * half
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -1, 1) * half[axis]
    elif isinstance(ob, Sphere):
        p = _unit(rng, n) * ob.radius
    elif isinstance(ob, Capsule):
        h = ob.length / 2
        k = n // 2
        th = rng.uniform(0, 2 * np.pi, k)
        side = np.stack([ob.radius * np.cos(th), ob.radius * np.sin(th), rng.uniform(-h, h, k)], 1)
        cap = _unit(rng, n - k) * ob.radius
        cap[:, 2] += np.where(cap[:, 2] >= 0, h, -h)
        p = np.concatenate([side, cap])
    else:
        h = ob.length / 2
        k = n // 2
        th = rng.uniform(0, 2 * np.pi, n)
        side = np.stack([ob.radius * np.cos(th[:k]), ob.radius * np.sin(th[:k]), rng.uniform(-h, h, k)], 1)
        rad = ob.radius * np.sqrt(rng.random(n - k))
        rad[: (n - k) // 4] = ob.radius  # the rims, where a polygon is farthest inside the circle
        disc = np.stack([rad * np.cos(th[k:]), rad * np.sin(th[k:]), np.where(rng.random(n - k) < 0.5, -h, h)], 1)
        p = np.concatenate([side, disc])
    return p @ ob.pose[:3, :3].T + ob.pose[:3, 3]


def _deviation(ob) -> float:
    """How far outside the true surface the service's circumscribing mesh may lie (metres)."""
    if isinstance(ob, Box):
        return 1e-9
    return 0.03 * (ob.radius)


@pytest.mark.parametrize("kind, seed", [("Box", 11), ("Sphere", 12), ("Capsule", 13), ("Cylinder", 14)])
def test_signed_distance_matches_trimesh_on_a_fine_mesh(kind, seed):
    rng = np.random.default_rng(seed)  # fixed: the same points every run
    ob = next(o for o in _primitives(rng) if type(o).__name__ == kind)
    fine = _fine_mesh(ob)
    centre = ob.pose[:3, 3]
    pts = centre + _unit(rng, 1000) * rng.uniform(0.0, 0.8, (1000, 1))
    ours = ob.signed_distance(pts)
    ref = -trimesh.proximity.signed_distance(fine, pts)  # trimesh: positive inside
    inside = ours < 0
    assert 30 < inside.sum() < 970  # both sides are exercised
    tol = 1e-6 if kind == "Box" else 2e-3 * ob.radius  # the fine mesh's own chord error is below this
    np.testing.assert_allclose(ours, ref, atol=tol)
    # sign: inside points are inside the mesh too
    assert np.all(fine.contains(pts[ours < -0.01]))
    assert not np.any(fine.contains(pts[ours > 0.01]))


@pytest.mark.parametrize("kind", ["Box", "Sphere", "Capsule", "Cylinder"])
def test_signed_distance_vs_the_service_mesh_outside(kind):
    """Outside points: the circumscribing mesh is nearer than the true shape, but by no more than its deviation."""
    rng = np.random.default_rng(7 + len(kind))
    ob = next(o for o in _primitives(rng) if type(o).__name__ == kind)
    centre = ob.pose[:3, 3]
    pts = centre + _unit(rng, 1000) * rng.uniform(0.35, 1.0, (1000, 1))
    ours = ob.signed_distance(pts)
    assert np.all(ours > 0)
    mesh_d = -trimesh.proximity.signed_distance(ob.mesh(), pts)
    assert np.all(mesh_d <= ours + 1e-9)
    assert np.all(ours - mesh_d <= _deviation(ob) + 1e-9)


def test_signed_distance_of_known_points():
    box = Box((0.2, 0.4, 0.6), translation([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(box.signed_distance(np.array([[1.0, 2.0, 3.0], [1.3, 2.0, 3.0], [1.2, 2.3, 3.0]])),
                               [-0.1, 0.2, np.hypot(0.1, 0.1)], atol=1e-12)
    cap = Capsule(0.1, 1.0, translation([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(cap.signed_distance(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9], [0.3, 0.0, 0.2]])),
                               [-0.1, 0.3, 0.2], atol=1e-12)
    cyl = Cylinder(0.1, 1.0)
    np.testing.assert_allclose(cyl.signed_distance(np.array([[0.0, 0.0, 0.8], [0.2, 0.0, 0.7], [0.0, 0.05, 0.0]])),
                               [0.3, np.hypot(0.1, 0.2), -0.05], atol=1e-12)
    sph = Sphere(0.5, translation([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(sph.signed_distance(np.array([[0.0, 1.0, 0.0], [0.0, 2.0, 0.0]])), [-0.5, 0.5])


@pytest.mark.parametrize("kind", ["Box", "Sphere", "Capsule", "Cylinder"])
def test_mesh_circumscribes_the_true_primitive(kind):
    """Every point of the true surface is inside or on the service's collision/render mesh."""
    rng = np.random.default_rng(100 + len(kind))
    ob = next(o for o in _primitives(rng) if type(o).__name__ == kind)
    mesh = ob.mesh()
    assert mesh.is_watertight
    pts = _true_surface_points(ob, rng)
    assert np.abs(ob.signed_distance(pts)).max() < 1e-9  # the samples really are on the true surface
    depth = trimesh.proximity.signed_distance(mesh, pts)  # >= 0: inside or on the mesh
    assert depth.min() >= -1e-9, f"a true-surface point lies {-depth.min():.2e} m outside the {kind} mesh"
    # and the mesh is not grossly larger than the shape
    assert depth.max() <= _deviation(ob) + 1e-9


def test_mesh_obstacle_round_trip():
    ico = trimesh.creation.icosphere(2, 0.1)
    pose = translation([0.3, -0.2, 0.1])
    ob = MeshObstacle(ico.vertices, ico.faces, pose)
    m = ob.mesh()
    np.testing.assert_allclose(m.vertices, ico.vertices + [0.3, -0.2, 0.1])
    np.testing.assert_array_equal(m.faces, ico.faces)


# ----------------------------------------------------------------------------- voxels


def _random_voxels(rng, v=0.03, n_cells=9, fill=0.45):
    idx = np.argwhere(rng.random((n_cells, n_cells, n_cells)) < fill)
    offset = rng.uniform(-1, 1, 3)  # not on the origin's lattice
    return offset + idx * v, v


def _covered_cells(centres, sizes, v, origin):
    cells = set()
    for c, s in zip(centres, sizes):
        n = np.rint(s / v).astype(int)
        assert np.allclose(s, n * v, atol=1e-9) and n[0] == 1 and n[1] == 1
        first = c - s / 2 + v / 2
        for k in range(n[2]):
            cells.add(tuple(np.rint((first + [0, 0, k * v] - origin) / v).astype(int)))
    return cells


@pytest.mark.parametrize("seed", range(4))
def test_column_boxes_cover_exactly_the_voxels(seed):
    rng = np.random.default_rng(seed)
    centres, v = _random_voxels(rng)
    occ = VoxelOccupancy(rng.permutation(centres), v)  # order must not matter
    bc, bs = occ.column_boxes()
    assert len(bc) < len(centres)  # vertical runs were merged
    origin = centres.min(0)
    voxels = {tuple(np.rint((c - origin) / v).astype(int)) for c in centres}
    cells = _covered_cells(bc, bs, v, origin)
    assert cells == voxels
    # no overlaps: the boxes' volume is the voxels' volume
    np.testing.assert_allclose(np.prod(bs, axis=1).sum(), len(centres) * v**3, rtol=1e-9)
    # point membership agrees at random points (max-norm ball = the cube)
    pts = rng.uniform(centres.min(0) - v, centres.max(0) + v, (20000, 3))
    in_vox = cKDTree(centres).query(pts, p=np.inf)[0] < v / 2
    local = np.abs(pts[:, None, :] - bc[None]) <= bs[None] / 2
    in_box = local.all(axis=2).any(axis=1)
    assert np.array_equal(in_vox, in_box)


def test_column_boxes_single_column_and_empty():
    v = 0.05
    col = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [0.0, 0.0, 0.1], [0.0, 0.0, 0.2]])
    bc, bs = VoxelOccupancy(col, v).column_boxes()
    order = np.argsort(bc[:, 2])
    np.testing.assert_allclose(bc[order], [[0, 0, 0.05], [0, 0, 0.2]], atol=1e-12)
    np.testing.assert_allclose(bs[order], [[v, v, 0.15], [v, v, v]], atol=1e-12)
    bc, bs = VoxelOccupancy(np.zeros((0, 3)), v).column_boxes()
    assert bc.shape == (0, 3) and bs.shape == (0, 3)


def test_scene_fcl_objects_one_per_column_and_a_floor():
    rng = np.random.default_rng(3)
    centres, v = _random_voxels(rng)
    occ = VoxelOccupancy(centres, v)
    n_cols = len(occ.column_boxes()[0])
    box = Box((0.1, 0.1, 0.1))
    assert len(Scene((occ,)).fcl_objects()) == n_cols
    assert len(Scene((occ, box), floor_z=-0.9).fcl_objects()) == n_cols + 2
    assert len(Scene().fcl_objects()) == 0
    assert len(Scene(floor_z=0.0).fcl_objects()) == 1
    s = Scene((box,)).with_obstacles(Sphere(0.1))
    assert len(s) == 2 and s.floor_z is None
    np.testing.assert_allclose(Scene((box,)).bounds(), [[-0.05] * 3, [0.05] * 3])
    assert Scene().bounds() is None


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "make",
    [
        lambda: Box((0.0, 0.1, 0.1)),
        lambda: Box((-0.1, 0.1, 0.1)),
        lambda: Box((np.nan, 0.1, 0.1)),
        lambda: Box((np.inf, 0.1, 0.1)),
        lambda: Sphere(0.0),
        lambda: Sphere(-1.0),
        lambda: Sphere(np.nan),
        lambda: Capsule(0.1, 0.0),
        lambda: Capsule(-0.1, 0.3),
        lambda: Cylinder(0.1, np.nan),
        lambda: Cylinder(0.0, 0.3),
        lambda: VoxelOccupancy(np.zeros((3, 3)), 0.0),
        lambda: VoxelOccupancy(np.zeros((3, 3)), -0.03),
        lambda: VoxelOccupancy(np.array([[0.0, np.nan, 0.0]]), 0.03),
        lambda: MeshObstacle(np.zeros((0, 3)), np.zeros((0, 3), int)),
        lambda: MeshObstacle(np.zeros((3, 3)), np.array([[0, 1, 3]])),
        lambda: MeshObstacle(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]])),
        lambda: Scene(floor_z=np.nan),
        lambda: Scene(floor_z=np.inf),
    ],
)
def test_bad_sizes_raise_scene_error(make):
    with pytest.raises(SceneError):
        make()


@pytest.mark.parametrize("cls", [Box, Sphere, Capsule, Cylinder])
@pytest.mark.parametrize("pose", ["nan", "inf", "shape"])
def test_bad_poses_raise_scene_error(cls, pose):
    p = np.eye(4)
    if pose == "nan":
        p[0, 3] = np.nan
    elif pose == "inf":
        p[1, 1] = np.inf
    else:
        p = np.eye(3)
    args = {Box: ((0.1, 0.1, 0.1),), Sphere: (0.1,), Capsule: (0.1, 0.2), Cylinder: (0.1, 0.2)}[cls]
    with pytest.raises(SceneError):
        cls(*args, pose=p)

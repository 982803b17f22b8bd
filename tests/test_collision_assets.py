"""service.collision_assets: the offline builders are conservative, and what they save loads back unchanged.

The runtime checker skips FCL only where these assets prove "free", so each one is judged
against exact geometry here: every vertex inside a sphere of the cover, every grid bound
at most the true distance.
"""

from __future__ import annotations

import numpy as np
import trimesh

from service import collision, collision_assets


def _inside_some(points: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    return (np.linalg.norm(points[:, None] - centres[None], axis=-1) <= radii[None] + 1e-9).any(axis=1)


def test_bounding_spheres_cover_every_vertex_and_children_cover_their_parent():
    mesh = trimesh.creation.capsule(height=0.3, radius=0.05)
    c, r, cc, cr, off = collision_assets.bounding_spheres(mesh, 6, children=4)
    assert len(c) == len(r) <= 6 and off[0] == 0 and off[-1] == len(cc) and np.all(np.diff(off) >= 1)
    # every point of the surface (not only the vertices) lies in a sphere: a sphere holds whole triangles
    v = np.concatenate([mesh.vertices, trimesh.sample.sample_surface(mesh, 20_000, seed=0)[0]])
    assert _inside_some(v, c, r).all()
    assert _inside_some(v, cc, cr).all()  # the children alone cover the surface too
    # each child lies inside its parent's region of the surface: no child is bigger than the mesh
    assert cr.max() <= r.max() + 1e-9


def test_surface_distance_grid_never_overestimates_the_distance():
    mesh = trimesh.creation.box(extents=(0.2, 0.1, 0.3))
    h = 0.02
    grid = collision_assets.surface_distance_grid(mesh, h=h, exact_band=0.05)
    rng = np.random.default_rng(0)
    shape = np.array(grid.lower.shape)
    pts = grid.lo + rng.uniform(0, 1, (3000, 3)) * (shape - 1) * h
    node = np.rint((pts - grid.lo) / h).astype(int)
    lower = grid.lower[tuple(node.T)]
    _, true, _ = trimesh.proximity.closest_point(mesh, pts)
    assert np.all(lower <= true + 1e-6)
    assert lower.max() > 0.1  # and it is not trivially zero


def test_saved_assets_load_back(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    cover = collision_assets.bounding_spheres(mesh, 4, children=2)
    collision_assets.save_spheres(tmp_path / "s.npz", {"body": cover})
    loaded = collision.load_spheres(tmp_path / "s.npz")["body"]
    for a, b in zip(cover, loaded):
        np.testing.assert_array_equal(a, b)
    grid = collision_assets.surface_distance_grid(mesh, h=0.02)
    collision_assets.save_grids(tmp_path / "g.npz", {"body": grid})
    back = collision.load_grids(tmp_path / "g.npz")["body"]
    np.testing.assert_array_equal(back.lo, grid.lo)
    assert back.h == grid.h
    # stored in whole millimetres, rounded down: never above the built bound, at most 1 mm below
    assert np.all(back.lower <= grid.lower + 1e-7) and np.all(grid.lower - back.lower < 1e-3 + 1e-6)


def test_shipped_clearance_tables_never_exceed_fcl_distance():
    """Every joint-space clearance table the checker loads (the shoulder links' against torso and pedestal)
    bounds FCL's distance on the meshes from below at random states, looked up as the pre-pass does (nearest
    node, clipped)."""
    import fcl

    from service.robot import RobotState, load_robot
    from service.scene import bvh_model

    robot = load_robot()
    tables = collision.robot_geometry(robot).tables
    assert {link for link, _ in tables} == {0, 1}
    rng = np.random.default_rng(5)
    qs = robot.sample_uniform(rng, 800)
    poses = robot.fk(qs)
    fixed_poses = robot.body_poses(RobotState.default())
    for (link, name), t in tables.items():
        body = fcl.CollisionObject(bvh_model(robot.link_meshes[link]), fcl.Transform())
        p = fixed_poses[name]
        other = fcl.CollisionObject(bvh_model(robot.body_meshes[name]), fcl.Transform(p[:3, :3], p[:3, 3]))
        node = np.clip(np.floor((qs[:, : link + 1] - t.lo) / t.step + 0.5).astype(int), 0, np.array(t.lower.shape) - 1)
        bound = t.lower[tuple(node.T)]
        for q_pose, b in zip(poses[:, link], bound):
            body.setTransform(fcl.Transform(q_pose[:3, :3], q_pose[:3, 3]))
            d = fcl.distance(body, other, fcl.DistanceRequest(), fcl.DistanceResult())
            assert b <= max(d, 0.0) + 1e-6, (link, name, b, d)  # (FCL reports a contact as <= 0)
        assert (bound > 0).mean() > 0.3  # and it clears most states: the table does work

"""The compiled margin test against analytic primitives (service/_primitives.py) with real FCL.

Its distances are checked against brute force, its box test against FCL, and the
certificate's margin tests (``CollisionChecker.clear``) with it against FCL's
distance alone: the same verdicts, fewer FCL calls, and never "clear" where FCL
measures the body within the margin.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import fcl
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service import _primitives as P
from service.collision import CollisionChecker
from service.robot import ARM_BODIES
from service.scene import Box, Capsule, Cylinder, Scene, Sphere, translation

from .engine_helpers import robot


def _dense(t: np.ndarray, n: int = 60) -> np.ndarray:
    """Points filling triangle t (3, 3): a barycentric grid of step 1 / n."""
    a, b = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    keep = a + b <= n
    a, b = a[keep] / n, b[keep] / n
    return t[0] + a[:, None] * (t[1] - t[0]) + b[:, None] * (t[2] - t[0])


def _triangles(rng: np.random.Generator, k: int) -> np.ndarray:
    """k random triangles within 0.3 m of the origin, some of them long and thin."""
    c = rng.uniform(-0.25, 0.25, (k, 1, 3))
    return c + rng.normal(0.0, 0.08, (k, 3, 3)) * rng.uniform(0.2, 1.5, (k, 1, 3))


def test_point_and_axis_distances_to_triangles_match_brute_force():
    rng = np.random.default_rng(0)
    axis = np.linspace(-0.1, 0.1, 201)[:, None] * np.array([0.0, 0.0, 1.0])
    for t in _triangles(rng, 60):
        pts = _dense(t)
        p = rng.uniform(-0.4, 0.4, 3)
        brute = np.min(np.linalg.norm(pts - p, axis=1))
        got = np.sqrt(P.point_triangle_sq(p[0], p[1], p[2], np.ascontiguousarray(t)))
        assert got <= brute + 1e-9 and got >= brute - 0.01  # exact below, the grid's step above
        brute_axis = np.min(np.linalg.norm(pts[:, None] - axis[None], axis=2))
        got_axis = np.sqrt(P.axis_triangle_sq(np.ascontiguousarray(t), 0.1))
        assert got_axis <= brute_axis + 1e-9 and got_axis >= brute_axis - 0.01


def test_an_axis_through_a_triangle_is_at_distance_zero_and_one_beside_it_is_not():
    t = np.array([[-0.1, -0.1, 0.02], [0.1, -0.1, 0.0], [0.0, 0.1, -0.02]])
    assert P.axis_triangle_sq(t, 0.05) == 0.0
    assert P.axis_triangle_sq(t + [0.5, 0.0, 0.0], 0.05) > 0.1
    # a triangle beyond the segment's end, over its axis: the distance is to the end point
    above = t * [1.0, 1.0, 0.0] + [0.0, 0.0, 0.3]  # flat, 0.3 m up, over the axis
    assert np.sqrt(P.axis_triangle_sq(above, 0.05)) == pytest.approx(0.3 - 0.05, abs=1e-12)


def test_triangle_against_a_box_agrees_with_fcl():
    rng = np.random.default_rng(1)
    half = np.array([0.12, 0.05, 0.2])
    box = fcl.CollisionObject(fcl.Box(*(2 * half)), fcl.Transform())
    hits = 0
    for t in _triangles(rng, 400):
        m = fcl.BVHModel()
        m.beginModel(3, 1)
        m.addSubModel(t, np.array([[0, 1, 2]]))
        m.endModel()
        res = fcl.CollisionResult()
        fcl.collide(box, fcl.CollisionObject(m, fcl.Transform()), fcl.CollisionRequest(), res)
        mine = P.triangle_near(np.ascontiguousarray(t), P.BOX, half, 0.0)
        assert mine == res.is_collision
        hits += mine
    assert 40 < hits < 360  # both answers occur


def _random_primitives(seed: int) -> Scene:
    """Eight boxes, spheres, capsules and cylinders, randomly placed and turned in the arm's reach, and the floor."""
    rng = np.random.default_rng(seed)
    obstacles = []
    for k in range(8):
        pose = translation(rng.uniform([0.2, -1.0, -0.5], [1.1, 0.3, 0.6]))
        pose[:3, :3] = Rotation.random(random_state=seed * 100 + k).as_matrix()
        obstacles.append([Box(tuple(rng.uniform(0.05, 0.4, 3)), pose), Sphere(float(rng.uniform(0.04, 0.2)), pose),
                          Capsule(float(rng.uniform(0.03, 0.15)), float(rng.uniform(0.1, 0.6)), pose),
                          Cylinder(float(rng.uniform(0.03, 0.15)), float(rng.uniform(0.1, 0.6)), pose)][k % 4])
    return Scene(tuple(obstacles), floor_z=-0.9)


def _near_contact(checker: CollisionChecker, rng: np.random.Generator, n: int) -> np.ndarray:
    """(2n, 7) free states: n random ones and n on segments from a free to a colliding state, bisected to
    within 1e-4 rad of the first contact (bodies a hair from a primitive, the floor or the robot)."""
    qs = checker.robot.sample_uniform(rng, 20 * n)
    valid = checker.check(qs)
    free, hit = qs[valid], qs[~valid]
    assert len(free) >= 2 * n and len(hit) >= n
    a, b = free[n:2 * n].copy(), hit[:n].copy()
    for _ in range(14):
        mid = 0.5 * (a + b)
        ok = checker.check(mid)
        a[ok], b[~ok] = mid[ok], mid[~ok]
    return np.concatenate([free[:n], a])


@pytest.mark.parametrize("seed", [0, 1])
def test_margin_tests_with_the_compiled_primitive_test_equal_fcl_distance_alone(seed):
    """``clear`` proves most near states with the compiled test and leaves FCL's distance the rest: the same
    verdict as FCL's distance for every flagged test, with fewer FCL calls."""
    r = robot()
    scene = _random_primitives(seed)
    fast = CollisionChecker(r, scene)
    assert fast._primitives is not None
    reference = CollisionChecker(r, scene)
    reference._primitives = None  # every flagged scene test to FCL's distance, as before the compiled test
    reference._pack_call_args()
    qs = _near_contact(fast, np.random.default_rng(seed), 300)
    for d in (0.0005, 0.002, 0.004):
        margin = np.full((len(qs), len(ARM_BODIES)), d)
        calls = fast.stats.fcl_calls, reference.stats.fcl_calls
        got, want = fast.clear(qs, margin), reference.clear(qs, margin)
        np.testing.assert_array_equal(got, want)
        assert 0.3 < want.mean() < 0.99  # the random states mostly clear, those a hair from contact not
        # half the states lie a hair from a contact, which only FCL can tell from the circumscribed shape
        assert fast.stats.fcl_calls - calls[0] < 0.75 * (reference.stats.fcl_calls - calls[1])


def test_body_near_never_proves_clear_a_body_fcl_measures_within_the_margin():
    """Per body and margin: ``body_near`` False (proven farther than d) only where FCL's distance from the
    body's mesh to the scene's (circumscribed) meshes exceeds d."""
    r = robot()
    scene = _random_primitives(2)
    checker = CollisionChecker(r, scene)
    qs = _near_contact(checker, np.random.default_rng(2), 100)
    poses = r.fk(qs)
    proven = near = 0
    for q, pose in zip(qs, poses):
        placed: set = set()
        for b in range(len(ARM_BODIES)):
            link = min(b, r.dof - 1)
            obj, _ = checker._bodies((0, b, None), pose, placed)
            dist = checker._distance_scene(obj)
            for d in (0.001, 0.004, 0.02):
                clear = not P.body_near(pose[link], b, d, *checker._primitive_args)
                assert not (clear and dist <= d), (b, d, dist)
                proven += clear
                near += dist <= 0.02
    assert proven > 0 and near > 0  # both kinds of case occurred


def test_the_pipeline_warm_up_compiles_the_primitive_test():
    """A fresh process: loading the pipeline compiles (or loads) ``body_near``, so a problem file's first
    certificate does not compile it inside its planning time (with an empty numba cache that took ~4 s and
    timed ``ganplan plan examples/problem_scene.json`` out)."""
    code = ("from service.pipeline import Pipeline; Pipeline.load(); from service import _primitives; "
            "print(len(_primitives.body_near.signatures))")
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) >= 1

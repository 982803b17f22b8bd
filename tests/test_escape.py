"""service.escape and the planner's step off a start that touches perceived voxels (real FCL, OMPL, truth).

The situation of the table_under_gripper problems: the arm hangs a few millimetres above a real table,
and the perceived voxels (1 cm cells, grown by the depth noise) reach into it. The truth here is the
real table (benchmarks.truth, independent of the service's model); the occupancy holds it.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.collision import CollisionChecker
from service.escape import EscapeSettings, escape_start
from service.perception import PerceptionResult, release_start
from service.planner import PlanningProblem, PlanSettings, PlanStatus, plan
from service.robot import ARM_BODIES, RobotState
from service.scene import Box, Scene, VoxelOccupancy, translation

from .engine_helpers import BLOCKED_GOAL, BLOCKED_START, robot, truth_checker, truth_path_hits

VOXEL = 0.01


def _arm_points(q: np.ndarray) -> np.ndarray:
    """Every vertex of the moving bodies' collision meshes at right-arm state q, base frame (N, 3)."""
    r = robot()
    st = RobotState.default(np.asarray(q, float))
    poses = r.body_poses(st)
    pts = []
    for name in ARM_BODIES:
        v = np.asarray(r.body_meshes[r.mesh_key(name, st)].vertices)
        T = poses[name]
        pts.append(v @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts)


def _table_under(q: np.ndarray, gap: float, reach: float):
    """A real table whose top is ``gap`` m below the arm's lowest point at q, and voxels that hold it and reach
    ``reach`` m above that point (into the arm when > 0). Returns (truth scene, perceived occupancy)."""
    pts = _arm_points(q)
    low = pts[np.argmin(pts[:, 2])]
    top = low[2] - gap
    size = (0.2, 0.2, 0.03)
    table = Box(size=size, pose=translation([low[0], low[1], top - size[2] / 2]))
    xs = np.arange(low[0] - 0.1, low[0] + 0.1, VOXEL) + VOXEL / 2
    ys = np.arange(low[1] - 0.1, low[1] + 0.1, VOXEL) + VOXEL / 2
    zs = np.arange(top - size[2], low[2] + reach, VOXEL) + VOXEL / 2  # each cell's top above the real top
    centres = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    return Scene((table,), floor_z=None), VoxelOccupancy(centres, VOXEL)


def _perceived(occupancy: VoxelOccupancy) -> PerceptionResult:
    return PerceptionResult(occupancy=occupancy, points_total=0, points_valid=0, points_self=0, voxels_surface=len(
        occupancy), voxels_shadow=0, seconds=0.0)


def _checkers(occupancy: VoxelOccupancy, q: np.ndarray):
    r = robot()
    full = CollisionChecker(r, Scene((occupancy,), floor_z=None))
    released = release_start(_perceived(occupancy), r, q)
    assert released.stats["voxels_start_released"] > 0
    return full, CollisionChecker(r, released.scene())


@pytest.fixture(scope="module", autouse=True)
def compiled():
    """One untimed plan of the same kind first: with an empty numba cache (a clean clone) the kernels compile on
    first use, seconds that would otherwise fall inside the timed plans below (the service's warm-up does this)."""
    _, occupancy = _table_under(BLOCKED_START, gap=0.008, reach=0.004)
    full, release = _checkers(occupancy, BLOCKED_START)
    plan(PlanningProblem(BLOCKED_START, BLOCKED_GOAL, full, start_release=release),
         PlanSettings(planner="rrtconnect", sampler="uniform", time_limit=60.0), np.random.default_rng(1))


def test_a_start_the_voxels_reach_into_is_left_by_a_certified_step_and_planned_from():
    start, goal = BLOCKED_START, BLOCKED_GOAL
    truth_scene, occupancy = _table_under(start, gap=0.008, reach=0.004)
    full, release = _checkers(occupancy, start)
    judge = truth_checker(truth_scene)
    assert not full.is_valid(start) and release.is_valid(start) and full.is_valid(goal)
    assert not truth_path_hits(judge, np.array([start, start]))  # the real table is 8 mm below
    refused = plan(PlanningProblem(start, goal, full), PlanSettings(planner="rrtconnect", sampler="uniform",
                                                                     time_limit=5.0), np.random.default_rng(0))
    assert refused.status is PlanStatus.START_STATE_IN_COLLISION  # without the released scene: as before
    res = plan(PlanningProblem(start, goal, full, start_release=release),
               PlanSettings(planner="rrtconnect", sampler="uniform", time_limit=5.0), np.random.default_rng(0))
    assert res.status is PlanStatus.SUCCESS, (res.status, res.message)
    np.testing.assert_array_equal(res.path[0], start)
    np.testing.assert_allclose(res.path[-1], goal, atol=1e-9)
    assert 0 < res.start_escape == pytest.approx(np.linalg.norm(res.path[1] - start))
    assert "perceived voxels" in res.message
    assert res.path_length == pytest.approx(float(np.linalg.norm(np.diff(res.path, axis=0), axis=1).sum()))
    assert len(res.times) == len(res.path) and np.all(np.diff(res.times) > 0)
    # the step ends clear of every voxel, and the rest of the path is certified against all of them
    assert full.is_valid(res.path[1]) and full.path_certified(res.path[1:], 0.01) is True
    hits = truth_path_hits(judge, res.path)
    assert not hits, hits[0]


def test_the_step_only_crosses_voxels_the_start_touches():
    """Every escape found over seeds: certified against the scene less the start's voxels, ends valid against
    all voxels, stays within its sweep bound, and is free in the truth (the real table below)."""
    start = BLOCKED_START
    truth_scene, occupancy = _table_under(start, gap=0.006, reach=0.003)
    full, release = _checkers(occupancy, start)
    judge = truth_checker(truth_scene)
    found = 0
    for seed in range(6):
        q = escape_start(start, full, release, np.random.default_rng(seed))
        if q is None:
            continue
        found += 1
        assert full.is_valid(q) and release.path_certified(np.stack([start, q]), 0.002) is True
        assert (np.abs(q - start) @ full.sweep_radii().T).max() <= EscapeSettings().max_sweep
        assert not truth_path_hits(judge, np.array([start, q]))
    assert found >= 5


def test_a_start_deep_in_the_voxels_stays_refused():
    start, goal = BLOCKED_START, BLOCKED_GOAL
    _, occupancy = _table_under(start, gap=-0.04, reach=0.06)  # the arm 4 cm into a real table
    full, release = _checkers(occupancy, start)
    assert escape_start(start, full, release, np.random.default_rng(0)) is None
    res = plan(PlanningProblem(start, goal, full, start_release=release),
               PlanSettings(planner="rrtconnect", sampler="uniform", time_limit=2.0), np.random.default_rng(0))
    assert res.status is PlanStatus.START_STATE_IN_COLLISION


def test_a_self_colliding_start_is_never_escaped():
    r = robot()
    lim = r.joint_limits
    rng = np.random.default_rng(4)
    empty = CollisionChecker(r, Scene(floor_z=None))
    qs = r.sample_uniform(rng, 4000)
    bad = qs[~empty.check(qs)][0]  # in contact with the robot's own bodies, nothing else
    assert np.all(bad >= lim[:, 0]) and np.all(bad <= lim[:, 1])
    assert escape_start(bad, empty, empty, rng) is None
    res = plan(PlanningProblem(bad, BLOCKED_GOAL, empty, start_release=empty),
               PlanSettings(planner="rrtconnect", sampler="uniform", time_limit=1.0), rng)
    assert res.status is PlanStatus.START_STATE_IN_COLLISION


@pytest.mark.slow
def test_the_service_plans_a_table_under_gripper_problem_it_used_to_refuse():
    """Held-out hard problem 7 (seed 0): the gripper 1.1 cm above a real table, the perceived table reaching the
    fingers (START_STATE_IN_COLLISION before). Over the pipeline: a path, free in the truth."""
    from ganplan_client.models import PlanRequest

    from benchmarks import truth
    from benchmarks._e2e import base_body, depth_mm, judge
    from benchmarks.hard_worlds import hard_problem
    from service.pipeline import Pipeline

    trobot = truth.TruthRobot.load()
    problem = hard_problem(0, 7, trobot)
    assert problem.kind == "table_under_gripper" and problem.info["table_gap_m"] < 0.02
    checker = truth.TruthChecker(trobot, list(problem.meshes), floor_z=truth.FLOOR_Z, names=problem.names)
    body = base_body(problem, arm_only=False)
    pipeline = Pipeline.load()
    req = PlanRequest.model_validate(dict(body, planner="rrtconnect", sampler="uniform", allowed_planning_time=1.0,
                                          seed=7))
    resp = pipeline.plan(req, problem.frame.rgb, depth_mm(problem))
    assert resp.error_code.name == "SUCCESS", resp.stats
    assert resp.stats.start_escape > 0
    row = judge(problem, checker, 200, resp, 0.005)
    assert row["outcome"] == "true_success", row

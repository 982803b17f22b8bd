"""Certified motion checks (CollisionChecker.clear / path_certified, collision.sweep_radii) with real FCL.

A discrete check steps over contacts thinner than its step; a certified path is free between its samples
too. Each test here fails when the certificate is missing or unsound: a graze the sampled check misses,
margins that are not lower bounds of FCL's distances, sweep bounds smaller than what the meshes do.
"""

from __future__ import annotations

import time

import fcl
import numpy as np
import pytest

from service.collision import CollisionChecker, CollisionInputError, sweep_radii
from service.planner import PlannerKind, PlanningProblem, PlanSettings, PlanStatus, SamplerKind, plan
from service.robot import ARM_BODIES, ARM_JOINTS, RobotState
from service.scene import MeshObstacle, Scene

from .engine_helpers import empty_checker, robot
from .test_collision import _near_states, _primitive_scene, _thin_plate_problem, _trimmed_voxel_scene

NB = len(ARM_BODIES)

# A path the service returned in the 200-problem Table I run (uniform RRT-Connect, 0.5 s, held-out hard
# problem 157, seed 15891): on its third segment the right finger grazes the pedestal for ~0.001 rad of
# 0.12 rad, and the 0.003 rad re-validation stepped over it. The robot's other joints as in that request.
GRAZE_STATE = {
    "left_s0": 0.0, "left_s1": 0.0, "left_e0": 0.0, "left_e1": 0.0, "left_w0": 0.0, "left_w1": 0.0, "left_w2": 0.0,
    "head_pan": -1.1356313887196767, "r_gripper_l_finger_joint": 0.014180906246708806,
    "r_gripper_r_finger_joint": -0.014180906246708806, "l_gripper_l_finger_joint": 0.01728689677555119,
    "l_gripper_r_finger_joint": -0.01728689677555119,
}
GRAZE_PATH = np.array([
    [0.26071106346760486, 0.1729691019179449, 1.5626971935873062, 1.5946267414359925, -2.0029163797440956,
     -0.8181767166652809, 2.122614825840219],
    [0.26154996497272637, 0.17432268085568783, 1.5445598513738872, 1.599013741749638, -1.9772625323172235,
     -0.8080799595268012, 2.119812708873785],
    [0.32601372283532065, 0.28210673637201594, 0.21898331049264197, 1.936783870262695, -0.08299065320302845,
     -0.07350313871906111, 1.9052097012674207],
    [0.3301333509537812, 0.28905241065903164, 0.13531214285750426, 1.9583795237287505, 0.03688770478183745,
     -0.027190028437966474, 1.8915062616314497],
    [0.3722251733466564, 0.3601923097123857, -0.7164566258190251, 2.1790609173756703, 1.2581904626416671,
     0.44411152979811197, 1.7515260523610603],
])


def _graze_checker(fast: bool = True) -> CollisionChecker:
    r = robot()
    names = list(ARM_JOINTS) + list(GRAZE_STATE)
    state = r.parse_state(names, list(GRAZE_PATH[0]) + list(GRAZE_STATE.values()))
    return CollisionChecker(r, Scene(), state=state, fast=fast)


def test_the_finger_grazing_the_pedestal_is_refused_though_every_sample_is_free():
    checker = _graze_checker()
    # the gap this closes: every state at the re-validation step is free
    assert checker.path_valid(GRAZE_PATH, 0.003) is True
    # ... yet the third segment does cross the pedestal (FCL on the meshes, every state of a fine sweep)
    ts = np.linspace(0.0, 1.0, 4001)
    a, b = GRAZE_PATH[2], GRAZE_PATH[3]
    exact = _graze_checker(fast=False)
    hits = ~exact.check(a + ts[:, None] * (b - a))
    assert 0 < hits.sum() < 100, hits.sum()  # a thin window, not a wall
    assert checker.path_certified(GRAZE_PATH, 0.003) is False
    assert checker.path_certified(GRAZE_PATH[2:4], 0.003) is False
    # the segments around it are free and certified as such
    assert checker.path_certified(GRAZE_PATH[:3], 0.003) is True
    assert checker.path_certified(GRAZE_PATH[3:], 0.003) is True


def test_a_plate_a_coarse_step_jumps_over_is_found_and_the_detour_certified_at_any_step():
    q0, q1, mid, scene = _thin_plate_problem()
    checker = CollisionChecker(robot(), scene)
    assert checker.path_valid(np.array([q0, q1]), 0.6) is True  # one step: only the ends are looked at
    assert checker.path_certified(np.array([q0, q1]), 0.6) is False
    assert checker.path_certified(np.array([q0, q1]), 0.01) is False
    detour = mid + np.array([0.0, -0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
    for step in (0.6, 0.05, 0.003):  # a coarse start only means more halving where the arm passes close
        assert checker.path_certified(np.array([q0, detour, q1]), step) is True, step
    assert checker.path_certified(np.array([q0, detour, q1]), 0.01, deadline=time.perf_counter() - 1.0) is None
    assert checker.path_certified(q0[None], 0.01) is True  # a one-state path: that state
    assert checker.path_certified(mid[None], 0.01) is False


def test_sweep_radii_bound_how_far_every_vertex_moves_along_a_segment():
    """|qb - qa| @ R[b] >= the length of the arc every vertex of body b travels (dense FK), on 60 random
    segments up to 0.8 rad; and the bound is not vacuous (the wrist's is within 3x)."""
    r = robot()
    state = RobotState.default()
    checker = empty_checker()
    R = checker._sweep
    assert R.shape == (NB, r.dof) and (R >= 0).all()
    assert (R[:7][np.triu_indices(7, 1)] == 0).all()  # a joint does not move the links before it
    rng = np.random.default_rng(5)
    offsets = r.finger_offsets(state)
    verts = []
    for b, name in enumerate(ARM_BODIES):
        v = np.asarray(r.body_meshes[r.mesh_key(name, state)].vertices)
        if b >= 7:
            v = v @ offsets[name][:3, :3].T + offsets[name][:3, 3]
        verts.append(v[::15])
    ratios = []
    for _ in range(60):
        qa = r.sample_uniform(rng, 1)[0]
        qb = np.clip(qa + rng.uniform(-0.8, 0.8, r.dof) * (rng.random(r.dof) < 0.7), *r.joint_limits.T)
        ts = np.linspace(0.0, 1.0, 81)
        poses = r.fk(qa + ts[:, None] * (qb - qa))
        for b in range(NB):
            link = min(b, 6)
            p = np.einsum("tij,vj->tvi", poses[:, link, :3, :3], verts[b]) + poses[:, link, None, :3, 3]
            travelled = np.linalg.norm(np.diff(p, axis=0), axis=2).sum(axis=0).max()
            bound = np.abs(qb - qa) @ R[b]
            assert travelled <= bound + 1e-9, (b, travelled, bound)
            if b == 6:
                ratios.append(travelled / bound)
    assert np.median(ratios) > 1 / 3, np.median(ratios)


def _ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    c = 0.5 * (points.min(0) + points.max(0))
    return c, float(np.linalg.norm(points - c, axis=1).max())


def _fcl_clearances(exact: CollisionChecker, q: np.ndarray, scene_lower, far: float = 0.05
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per arm body: the distance to the scene and to the robot's other bodies (NB,), and between checked
    arm-body pairs (NB, NB) (inf where not checked), at state q (7,): FCL's distance on the meshes, or a
    lower bound above ``far`` (balls around the posed vertices, ``scene_lower`` points -> a lower bound of the
    distance to the scene) where that already says "farther than any margin tested"."""
    r = exact.robot
    poses = r.fk(q[None])[0]
    state = exact.state
    world = r.body_poses(state)
    balls = {}
    for b, key in enumerate(exact._arm_keys):
        pose = poses[min(b, 6)] if b < 7 else poses[6] @ exact._finger_offsets[ARM_BODIES[b]]
        balls[b] = _ball(np.asarray(r.body_meshes[key].vertices) @ pose[:3, :3].T + pose[:3, 3])
    for name, key in exact._world_keys.items():
        balls[name] = _ball(np.asarray(r.body_meshes[key].vertices) @ world[name][:3, :3].T + world[name][:3, 3])
    body = np.full(NB, np.inf)
    pair = np.full((NB, NB), np.inf)
    for kind, i, other in exact._checks:
        (ci, ri) = balls[i]
        if kind == 0:
            lower = float(scene_lower(ci[None])[0]) - ri
        else:
            co, ro = balls[other]
            lower = float(np.linalg.norm(ci - co)) - ri - ro
        if lower > far:
            if kind == 2:
                pair[i, other] = lower
            else:
                body[i] = min(body[i], lower)
            continue
        a = exact._set_body(i, poses)
        if kind == 0:
            if exact._manager is None:
                exact._manager, exact._scene_objs = exact.scene.fcl_manager()
            data = fcl.DistanceData()
            exact._manager.distance(a, data, fcl.defaultDistanceCallback)
            body[i] = min(body[i], data.result.min_distance)
        elif kind == 1:
            body[i] = min(body[i], fcl.distance(a, exact._world_objects[other], fcl.DistanceRequest(),
                                                fcl.DistanceResult()))
        else:
            pair[i, other] = fcl.distance(a, exact._set_body(other, poses), fcl.DistanceRequest(), fcl.DistanceResult())
    return body, pair


def _small_trimmed_voxels(rng):
    """~60 voxels (a third trimmed to random sub-cells) where the forearm of a random free state is: FCL's
    distance against their boxes stays cheap enough to measure every state."""
    from service.scene import FULL_CELL, VoxelOccupancy
    from scipy.spatial import cKDTree

    from .engine_helpers import free_states, link_points

    v = 0.03
    q = free_states(rng, 1)[0]
    c = np.round(link_points(q, 5).mean(0) / v) * v + 0.0071
    block = np.stack(np.meshgrid(*[np.arange(-2, 3)] * 3, indexing="ij"), -1).reshape(-1, 3) * v + c
    centres = block[rng.random(len(block)) < 0.5]
    cells = np.full(len(centres), FULL_CELL, np.uint32)
    part = rng.random(len(centres)) < 0.35
    bits = rng.random((int(part.sum()), 27)) < 0.4
    bits[:, 13] = True
    cells[part] = (bits * (np.uint32(1) << np.arange(27, dtype=np.uint32))).sum(axis=1).astype(np.uint32)
    tree = cKDTree(centres)
    return Scene((VoxelOccupancy(centres, v, cells=cells),)), lambda p: tree.query(p)[0] - v * np.sqrt(3) / 2


def _analytic_primitives(rng):
    """The primitive scene without its mesh obstacle: every scene test of clear() then goes to the compiled
    margin test against primitives first (``_primitives.body_near``), FCL's distance only for the rest."""
    scene, _ = _primitive_scene(rng)
    obstacles = tuple(ob for ob in scene.obstacles if not isinstance(ob, MeshObstacle))
    return Scene(obstacles), lambda p: np.min([ob.signed_distance(p) for ob in obstacles], axis=0)


@pytest.mark.parametrize("make", [_small_trimmed_voxels, _primitive_scene, _analytic_primitives],
                         ids=["trimmed-voxels", "primitives", "analytic-primitives"])
def test_clear_never_claims_more_clearance_than_fcl_measures(make):
    """clear(q, m) True means every body is farther than its margin from everything (FCL distance on the
    meshes, per body and per arm pair): 300 states within 2 cm of obstacles or of the robot itself, margins
    0-15 mm, the floor in reach. And it is not vacuous: most states FCL measures clear by 1.5x the margin
    are cleared."""
    rng = np.random.default_rng(11)
    scene, dist = make(rng)
    floor = -0.45
    scene = Scene(scene.obstacles, floor_z=floor)
    fast = CollisionChecker(robot(), scene)
    exact = CollisionChecker(robot(), scene, fast=False)
    qs = _near_states(rng, dist, n_near=240, n_random=60)
    margins = rng.uniform(0.0, 0.015, (len(qs), NB)) * (rng.random((len(qs), 1)) < 0.9)
    got = fast.clear(qs, margins)
    wide = clear_wide = 0

    def scene_lower(p):
        return np.minimum(dist(p), p[:, 2] - floor)

    for q, m, ok in zip(qs, margins, got):
        body, pair = _fcl_clearances(exact, q, scene_lower)
        truly = (body > m).all() and (pair > m[:, None] + m[None, :]).all()
        assert truly or not ok, (q.tolist(), m.tolist(), body.tolist())
        if (body > 1.5 * m + 1e-3).all() and (pair > 1.5 * (m[:, None] + m[None, :]) + 1e-3).all():
            wide += 1
            clear_wide += ok
    assert wide >= 40 and clear_wide >= 0.8 * wide, (wide, clear_wide)
    # zero margins: the plain verdict
    np.testing.assert_array_equal(fast.clear(qs, np.zeros((len(qs), NB))), fast.check(qs))


@pytest.mark.parametrize("left", ["zero", "untucked"])
def test_clear_between_robot_bodies_never_claims_more_than_fcl_measures(left):
    """Margins between the right arm and the robot's own bodies (torso, head, pedestal, the left arm, the right
    arm's own links; the compiled triangle test with a gap decides every such pair): 200 free states that
    FCL measures within 2 cm of them, margins 0-10 mm per body. clear True only where FCL's distance on the
    meshes exceeds every margin (the sum of both for two arm bodies); and not vacuous: most states FCL
    measures clear by 1.5x the margin are cleared."""
    r = robot()
    state = RobotState.default() if left == "zero" else RobotState(
        np.zeros(7), left=np.array([0.4, -0.6, -0.9, 1.6, 0.5, 1.0, 0.3]))
    fast = CollisionChecker(r, state=state)
    exact = CollisionChecker(r, state=state, fast=False)
    rng = np.random.default_rng(17 if left == "zero" else 18)
    qs = r.sample_uniform(rng, 8000)
    qs = qs[fast.check(qs)]
    candidates = qs[~fast.clear(qs, np.full((len(qs), NB), 0.01))]  # a cheap pre-filter; FCL decides below
    near, measured = [], []
    for q in candidates[:1500]:
        body, pair = _fcl_clearances(exact, q, lambda p: np.full(len(p), np.inf))
        if min(body.min(), pair.min()) < 0.02:
            near.append(q)
            measured.append((body, pair))
        if len(near) == 200:
            break
    assert len(near) == 200, len(near)
    margins = rng.uniform(0.0, 0.01, (len(near), NB))
    got = fast.clear(np.array(near), margins)
    wide = clear_wide = 0
    for q, m, ok, (body, pair) in zip(near, margins, got, measured):
        limit = m[:, None] + m[None, :]
        truly = (body > m).all() and (pair > limit).all()
        assert truly or not ok, (q.tolist(), m.tolist(), body.tolist())
        if (body > 1.5 * m + 1e-3).all() and (pair > 1.5 * limit + 1e-3).all():
            wide += 1
            clear_wide += ok
    assert wide >= 30 and clear_wide >= 0.8 * wide, (wide, clear_wide)


def test_certified_segments_are_free_at_every_fine_sample():
    """150 segments from states near a trimmed voxel scene with a floor: every certified one is free at
    2,000 states (far finer than any contact the voxels allow), every one with a colliding state is refused,
    and the certificate refuses few of the free ones."""
    rng = np.random.default_rng(3)
    scene, dist = _trimmed_voxel_scene(rng)
    scene = Scene(scene.obstacles, floor_z=-0.45)
    checker = CollisionChecker(robot(), scene)
    starts = _near_states(rng, dist, n_near=400, n_random=0)
    starts = starts[checker.check(starts)][:150]
    ends = np.clip(starts + rng.normal(0.0, 0.25, starts.shape), *robot().joint_limits.T)
    ts = np.linspace(0.0, 1.0, 2001)
    free = certified_free = 0
    for q0, q1 in zip(starts, ends):
        dense = bool(checker.check(q0 + ts[:, None] * (q1 - q0)).all())
        cert = checker.path_certified(np.array([q0, q1]), 0.003)
        assert dense or not cert, (q0.tolist(), q1.tolist())
        free += dense
        certified_free += dense and cert
    assert 0.1 * len(starts) < free < 0.9 * len(starts), free
    assert certified_free >= 0.9 * free, (certified_free, free)


def test_the_planner_returns_only_certified_paths():
    """The plate problem planned with a 0.2 rad check step (the straight line steps over the plate at that
    step): the planner's answer is free at every fine sample, because its dense re-validation is the
    certificate, not a sampled check."""
    q0, q1, _, scene = _thin_plate_problem()
    checker = CollisionChecker(robot(), scene)
    assert checker.path_valid(np.array([q0, q1]), 0.2) is True  # what a sampled re-validation would accept
    settings = PlanSettings(planner=PlannerKind.RRTCONNECT, sampler=SamplerKind.UNIFORM, time_limit=10.0,
                            motion_resolution=0.2, validation_resolution=0.2, simplify=True)
    result = plan(PlanningProblem(q0, q1, checker), settings, np.random.default_rng(0))
    assert result.status is PlanStatus.SUCCESS, result.message
    path = result.path
    for a, b in zip(path[:-1], path[1:]):
        ts = np.linspace(0.0, 1.0, 2001)[:, None]
        assert checker.check(a + ts * (b - a)).all()
    assert checker.path_certified(path, 0.003) is True


@pytest.mark.parametrize("margin", [np.zeros((2, NB - 1)), np.zeros((3, NB)), -np.ones((2, NB)),
                                    np.full((2, NB), np.nan), np.full((2, NB), np.inf)],
                         ids=["columns", "rows", "negative", "nan", "inf"])
def test_clear_rejects_bad_margins(margin):
    with pytest.raises(CollisionInputError):
        empty_checker().clear(np.zeros((2, 7)), margin)


@pytest.mark.parametrize("path, resolution", [(np.zeros((0, 7)), 0.01), (np.zeros((2, 6)), 0.01),
                                              (np.full((2, 7), np.nan), 0.01), (np.zeros((2, 7)), 0.0),
                                              (np.zeros((2, 7)), "fine")],
                         ids=["empty", "dof", "nan", "zero-step", "text-step"])
def test_path_certified_rejects_bad_input(path, resolution):
    with pytest.raises(CollisionInputError):
        empty_checker().path_certified(path, resolution)


def test_sweep_radii_of_a_finger_include_its_offset_on_the_wrist():
    """The fingers ride on the wrist: their bound for the wrist's own joint is their distance from its axis
    at the state's opening (a wider opening: a larger bound)."""
    r = robot()
    checker = empty_checker()
    meshes = [np.asarray(r.body_meshes[k].vertices) for k in checker._arm_keys]
    closed = sweep_radii(r, meshes, r.finger_offsets(RobotState(np.zeros(7), right_gripper=0.0)))
    wide = sweep_radii(r, meshes, r.finger_offsets(RobotState(np.zeros(7), right_gripper=0.02)))
    assert (wide[7:, 6] > closed[7:, 6]).all()
    np.testing.assert_array_equal(wide[:7], closed[:7])


def test_a_checker_sweep_radii_equal_those_of_every_point_of_its_bodies():
    """A checker takes each link's sweep radii from two extreme points and each finger's from its hull: the
    same radii as ``sweep_radii`` over every triangle corner and vertex, at any opening."""
    from service.collision import _sweep_points

    r = robot()
    for opening in (None, 0.0, 0.0137, 0.02):
        state = RobotState(np.zeros(7), right_gripper=opening)
        checker = CollisionChecker(r, None, state=state)
        every = sweep_radii(r, [_sweep_points(r, k) for k in checker._arm_keys], r.finger_offsets(state))
        np.testing.assert_array_equal(checker._sweep, every)

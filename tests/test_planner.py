"""service.planner with real OMPL + FCL: paths around obstacles, MoveIt error codes, budgets, Algorithm 1 inside
OMPL's RRT / RRT*, fallback, reproducibility, time parameterisation.

Every plan here runs on one fixed seed (no retries: a planner that succeeds one time in three
fails), and every returned path is judged by benchmarks.truth, which shares no code with the
service's robot model or collision checker (yourdfpy + the raw visual meshes + FCL).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import service.planner as planner_mod
from service.collision import CollisionChecker
from service.planner import (
    PlannerKind,
    PlanningProblem,
    PlanSettings,
    PlanStatus,
    SamplerKind,
    path_length,
    plan,
    time_parameterize,
    quintic_profile,
    ACCELERATION_LIMITS,
)
from service.sampler import ExemplarSampler, SampleKind, SamplerSettings
from service.scene import Box, Scene, translation

from .engine_helpers import (BLOCKED_GOAL, BLOCKED_START, blocked_scene, link_points, robot, truth_checker,
                             truth_path_hits)

PLANNERS = ("rrt", "rrtstar", "rrtconnect")


@pytest.fixture(scope="module")
def scene():
    return blocked_scene()


@pytest.fixture(scope="module")
def judge(scene):
    """The independent truth for the blocked scene (benchmarks.truth; imports nothing from service)."""
    return truth_checker(scene)


@pytest.fixture(scope="module")
def checker(scene, judge):
    c = CollisionChecker(robot(), scene)
    # the problem is a real one, for the service and for the truth alike: start and goal free,
    # the straight segment blocked by the box, free without it
    assert c.is_valid(BLOCKED_START) and c.is_valid(BLOCKED_GOAL)
    assert not c.motion_valid(BLOCKED_START, BLOCKED_GOAL, 0.002)
    assert CollisionChecker(robot(), Scene()).motion_valid(BLOCKED_START, BLOCKED_GOAL, 0.01)
    assert truth_path_hits(judge, np.array([BLOCKED_START, BLOCKED_GOAL]))
    assert not truth_path_hits(judge, np.array([BLOCKED_START, BLOCKED_START]))
    assert not truth_path_hits(truth_checker(Scene()), np.array([BLOCKED_START, BLOCKED_GOAL]))
    return c


def _resample(path: np.ndarray, k: int) -> np.ndarray:
    """k points evenly spaced along a path's arc length."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], k)
    return np.stack([np.interp(s, cum, path[:, j]) for j in range(path.shape[1])], axis=1)


def _densify(path: np.ndarray, k: int) -> np.ndarray:
    """k states on a path that keep all of its vertices (M <= k), so each chord lies on the path and is as
    free as the path; evenly spaced arc-length resampling would cut its corners, and how much depends
    on how refined an anytime RRT* path is (on the machine's load)."""
    m = len(path)
    assert m <= k, f"path has {m} vertices, more than {k}"
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    extra = np.zeros(m - 1, int)
    for _ in range(k - m):  # each extra state goes to the segment whose pieces are longest
        extra[int(np.argmax(seg / (extra + 1)))] += 1
    rows = [path[0]]
    for i in range(m - 1):
        for t in np.linspace(0.0, 1.0, extra[i] + 2)[1:]:
            rows.append((1 - t) * path[i] + t * path[i + 1])
    return np.asarray(rows)


@pytest.fixture(scope="module")
def rrtstar_exemplars(checker):
    """Oracle exemplars: 8 states along an RRT* path of this very problem (seed 0)."""
    res = _plan(checker, "rrtstar", "uniform")
    assert res.ok, f"RRT* found no path for the oracle exemplars: {res.status.name} {res.message}"
    return _resample(res.path, 8)


EXEMPLARS = {
    "line": lambda request: np.linspace(BLOCKED_START, BLOCKED_GOAL, 8),
    "rrtstar": lambda request: request.getfixturevalue("rrtstar_exemplars"),
}


def _plan(checker, planner, sampler="uniform", exemplars=None, *, seed=0, again_if_timed_out=True, **settings):
    """One plan of the blocked problem on one seed: never another seed, so a planner that finds no path
    for this seed fails.

    RRT and RRT-Connect stop at their first solution (~0.1-1 s here), so their generous default
    budget only matters on a loaded machine; RRT* plans until 60% of its solve budget once it has a path (to
    the end without one), keeping the rest for the certificate and shortcut, which a very busy machine can
    still overrun (TIMED_OUT "while re-validating"). TIMED_OUT is the one outcome that depends on the machine and not on the seed, so
    it alone gets one more try, with the same seed (the same draws).
    """
    settings.setdefault("time_limit", 3.0 if planner == "rrtstar" else 10.0)
    problem = PlanningProblem(BLOCKED_START, BLOCKED_GOAL, checker, exemplars=exemplars)
    res = plan(problem, PlanSettings(planner=planner, sampler=sampler, **settings), np.random.default_rng(seed))
    if again_if_timed_out and res.status is PlanStatus.TIMED_OUT:
        res = plan(problem, PlanSettings(planner=planner, sampler=sampler, **settings), np.random.default_rng(seed))
    return res


def _assert_good_path(res, judge):
    assert res.status is PlanStatus.SUCCESS, (res.status, res.message)
    path = res.path
    assert path.ndim == 2 and path.shape[1] == 7 and len(path) >= 3  # it had to go around
    np.testing.assert_allclose(path[0], BLOCKED_START, atol=1e-9)
    np.testing.assert_allclose(path[-1], BLOCKED_GOAL, atol=1e-6)
    lim = robot().joint_limits
    assert np.all(path >= lim[:, 0] - 1e-9) and np.all(path <= lim[:, 1] + 1e-9)
    # the independent truth, every 5 mrad, both finger limits: not the planner's own acceptance step
    hits = truth_path_hits(judge, path)
    assert not hits, f"the truth finds a contact along the path: {hits[0]}; path {path.tolist()}"
    assert res.path_length == pytest.approx(float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()), rel=1e-12)
    assert res.path_length > np.linalg.norm(BLOCKED_GOAL - BLOCKED_START)  # a detour


# ----------------------------------------------------------------------------- paths around an obstacle


@pytest.mark.parametrize("planner", PLANNERS)
def test_uniform_planners_find_a_path_around_the_box(checker, judge, planner):
    res = _plan(checker, planner, "uniform")
    _assert_good_path(res, judge)
    assert res.sampler.learned == 0 and sum(res.sampler.draws_per_level) == 0


@pytest.mark.parametrize("source", ["line", "rrtstar"])
@pytest.mark.parametrize("planner", PLANNERS)
def test_learned_planners_find_a_path_around_the_box(request, checker, judge, planner, source):
    ex = EXEMPLARS[source](request)
    res = _plan(checker, planner, "learned", ex)
    _assert_good_path(res, judge)
    st = res.sampler
    assert np.asarray(st.exemplar_states).shape == (8, 7)  # what the caller gave, for judging them
    if planner == "rrtconnect":
        # The chain joined free exemplars to both ends; Algorithm 1 samples around the gap's rows only,
        # or, where two adjacent joined rows do not see each other, around those two.
        assert st.chain_nodes > 0
        assert st.chain_nodes + st.exemplars <= 8 or (not st.chain_complete and st.exemplars <= 2)
        assert st.chain_complete or st.learned + st.uniform + st.goal > 0
    else:
        assert st.exemplars == 8 and st.learned > 0 and st.draws_per_level[0] > 0
        assert st.learned + st.uniform + st.goal > 0


# ----------------------------------------------------------------------------- error codes


def test_status_values_are_moveits():
    assert {s.name: s.value for s in PlanStatus} == {
        "SUCCESS": 1, "PLANNING_FAILED": -1, "TIMED_OUT": -6, "START_STATE_IN_COLLISION": -10,
        "GOAL_IN_COLLISION": -12, "INVALID_ROBOT_STATE": -17, "START_STATE_INVALID": -26, "GOAL_STATE_INVALID": -27,
    }


MID = 0.5 * (BLOCKED_START + BLOCKED_GOAL)  # the arm inside the box
OUT = np.where(np.arange(7) == 3, -0.5, BLOCKED_START)  # right_e1 = -0.5, below its -0.05 limit
NAN = np.array([0.0, np.nan, 0.0, 1.0, 0.0, 0.8, 0.0])


@pytest.mark.parametrize(
    "start, goal, status",
    [
        (MID, BLOCKED_GOAL, PlanStatus.START_STATE_IN_COLLISION),
        (BLOCKED_START, MID, PlanStatus.GOAL_IN_COLLISION),
        (OUT, BLOCKED_GOAL, PlanStatus.START_STATE_INVALID),
        (BLOCKED_START, OUT, PlanStatus.GOAL_STATE_INVALID),
        (NAN, BLOCKED_GOAL, PlanStatus.INVALID_ROBOT_STATE),
        (BLOCKED_START, NAN, PlanStatus.INVALID_ROBOT_STATE),
        (np.inf * np.ones(7), BLOCKED_GOAL, PlanStatus.INVALID_ROBOT_STATE),
        (BLOCKED_START[:6], BLOCKED_GOAL, PlanStatus.INVALID_ROBOT_STATE),
        (BLOCKED_START, np.append(BLOCKED_GOAL, 0.0), PlanStatus.INVALID_ROBOT_STATE),
    ],
    ids=["start-collides", "goal-collides", "start-limits", "goal-limits", "start-nan", "goal-nan", "start-inf",
         "start-len6", "goal-len8"],
)
@pytest.mark.parametrize("planner", PLANNERS)
def test_bad_endpoints_give_the_right_error_code(checker, planner, start, goal, status):
    t0 = time.perf_counter()
    res = plan(PlanningProblem(start, goal, checker, exemplars=np.linspace(BLOCKED_START, BLOCKED_GOAL, 4)),
               PlanSettings(planner=planner, sampler="learned", time_limit=2.0), np.random.default_rng(0))
    assert res.status is status, res.message
    assert res.path is None and not res.ok and res.message
    assert time.perf_counter() - t0 < 0.5  # decided up front, no planning


def test_self_colliding_start_is_start_state_in_collision():
    r = robot()
    empty = CollisionChecker(r, Scene())
    qs = r.sample_uniform(np.random.default_rng(3), 200)
    bad = qs[~empty.check(qs)][0]
    res = plan(PlanningProblem(bad, BLOCKED_GOAL, empty), PlanSettings(sampler="uniform"), np.random.default_rng(0))
    assert res.status is PlanStatus.START_STATE_IN_COLLISION


def test_learned_sampler_without_exemplars_is_an_error(checker):
    with pytest.raises(ValueError):
        plan(PlanningProblem(BLOCKED_START, BLOCKED_GOAL, checker), PlanSettings(sampler="learned"),
             np.random.default_rng(0))


@pytest.mark.parametrize(
    "kwargs",
    [dict(time_limit=0.0), dict(time_limit=-1.0), dict(time_limit=1e3), dict(motion_resolution=0.0),
     dict(validation_resolution=0.05, motion_resolution=0.01), dict(velocity_scale=0.0), dict(velocity_scale=1.5),
     dict(planner="prm"), dict(sampler="gan")],
)
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError):
        PlanSettings(**kwargs)


# ----------------------------------------------------------------------------- budgets


@pytest.mark.parametrize("sampler", ["uniform", "learned"])
@pytest.mark.parametrize("planner", PLANNERS)
def test_a_50ms_budget_returns_within_100ms(checker, planner, sampler):
    hard = CollisionChecker(robot(), blocked_scene((0.25, 0.25, 0.3)))  # hard enough not to be solved in 50 ms
    problem = PlanningProblem(BLOCKED_START, BLOCKED_GOAL, hard, exemplars=np.linspace(BLOCKED_START, BLOCKED_GOAL, 8))
    settings = PlanSettings(planner=planner, sampler=sampler, time_limit=0.05)
    plan(problem, settings, np.random.default_rng(0))  # warm-up (imports, caches)
    walls = []
    for seed in range(3):
        t0 = time.perf_counter()
        res = plan(problem, settings, np.random.default_rng(seed))
        walls.append(time.perf_counter() - t0)
        assert res.status in (PlanStatus.SUCCESS, PlanStatus.TIMED_OUT), res.message
        assert res.planning_time <= walls[-1]
    assert max(walls) < 0.1, walls


# ----------------------------------------------------------------------------- Algorithm 1 inside the planners


def _inside_box_exemplars(checker) -> np.ndarray:
    ts = np.linspace(0.0, 1.0, 201)
    line = BLOCKED_START + ts[:, None] * (BLOCKED_GOAL - BLOCKED_START)
    inside = line[~checker.check(line)]
    return inside[np.linspace(0, len(inside) - 1, 6).astype(int)]


@pytest.mark.parametrize("planner", PLANNERS)
def test_exemplars_inside_the_obstacle_fall_back_and_still_solve(checker, judge, planner):
    ex = _inside_box_exemplars(checker)
    assert not checker.check(ex).any()
    m = SamplerSettings().samples_per_level
    # the paper's Algorithm 1 as published: no repair of the rows in collision (service.repair)
    res = _plan(checker, planner, "learned", ex, sampler_settings=SamplerSettings(repair_sigmas=()))
    _assert_good_path(res, judge)
    st = res.sampler
    if planner == "rrtconnect":
        # every row is in the box: the chain joins none, its gap is all of them, sampled from sigma_1 on
        assert st.chain_nodes == 0 and not st.chain_complete and st.exemplars == len(ex)
        assert st.draws_per_level[0] == 0 and st.draws_per_level[1] > 0
        assert st.learned + st.uniform > 0
        return
    assert st.fell_back and not st.exhausted
    assert st.valid_per_level[0] == 0 and st.learned == 0
    assert st.draws_per_level == [m] + [0] * (st.levels - 1)
    assert st.uniform > 0


@pytest.fixture
def goal_regions(monkeypatch):
    """Every _LearnedGoal the planner makes (a subclass that records itself; the real sampling is untouched)."""
    made = []

    class Recording(planner_mod._LearnedGoal):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(planner_mod, "_LearnedGoal", Recording)
    return made


@pytest.fixture
def sample_log(monkeypatch):
    """The kinds of every sample ExemplarSampler hands out, in order."""
    log = []
    original = ExemplarSampler.sample

    def sample(self):
        q, kind = original(self)
        log.append(kind)
        return q, kind

    monkeypatch.setattr(ExemplarSampler, "sample", sample)
    return log


@pytest.mark.parametrize("planner", ["rrt", "rrtstar"])
def test_ompl_rrt_and_rrtstar_draw_every_sample_from_algorithm_1(checker, goal_regions, sample_log, planner,
                                                                  rrtstar_exemplars):
    res = _plan(checker, planner, "learned", rrtstar_exemplars, time_limit=1.5, again_if_timed_out=False)
    assert len(goal_regions) == 1
    goal = goal_regions[0]
    st = res.sampler
    n = st.learned + st.uniform + st.goal
    assert goal.sample_calls > 0
    assert goal.sample_calls == n == len(sample_log)  # OMPL's sampleGoal is the only consumer
    print(f"\n{planner}: OMPL drew {goal.sample_calls} samples from Algorithm 1 "
          f"(learned {st.learned}, uniform {st.uniform}, goal {st.goal}); {res.status.name}")


def test_uniform_ompl_planners_draw_only_uniform_and_goal_samples(checker, goal_regions):
    """Uniform RRT also samples through our goal region (so the caller's rng decides every draw):
    Algorithm 1's uniform branch plus the 5% true-goal bias, never a learned sample."""
    res = _plan(checker, "rrt", "uniform", time_limit=0.5, again_if_timed_out=False)
    assert len(goal_regions) == 1
    st = res.sampler
    assert st.learned == 0 and st.uniform > 0
    assert goal_regions[0].sample_calls == st.uniform + st.goal


@pytest.mark.parametrize("planner", ["rrt", "rrtstar"])  # RRT-Connect: test_learned_rrtconnect_*
def test_sample_mix_is_algorithm_1s(checker, sample_log, rrtstar_exemplars, planner):
    """Good exemplars: learned samples first (level by level), uniform only after the k levels, ~5% true goal."""
    m = 8
    ss = SamplerSettings(samples_per_level=m)
    # RRT* keeps sampling for its whole budget, so it also shows the uniform phase.
    res = _plan(checker, planner, "learned", rrtstar_exemplars, time_limit=1.5, sampler_settings=ss,
                again_if_timed_out=False)
    st = res.sampler
    kinds = [k for k in sample_log if k is not SampleKind.GOAL]
    n_goal = len(sample_log) - len(kinds)
    assert n_goal == st.goal and kinds.count(SampleKind.LEARNED) == st.learned
    assert not st.fell_back  # the oracle exemplars are good
    assert kinds[0] is SampleKind.LEARNED
    if SampleKind.UNIFORM in kinds:
        first = kinds.index(SampleKind.UNIFORM)
        assert set(kinds[first:]) == {SampleKind.UNIFORM}  # never back to the exemplars
        assert st.exhausted and st.draws_per_level == [m] * ss.levels  # only after all k levels
    else:
        assert sum(st.draws_per_level) <= m * ss.levels
    # levels are filled in order
    d = st.draws_per_level
    assert all(d[i] == m for i in range(st.level_reached)) and all(x == 0 for x in d[st.level_reached + 1:])
    if planner == "rrtstar":
        assert SampleKind.UNIFORM in kinds
        n = len(sample_log)
        assert abs(n_goal / n - ss.goal_bias) < 5 * np.sqrt(ss.goal_bias * (1 - ss.goal_bias) / n) + 1.0 / n


# ----------------------------------------------------------------------------- reproducibility


@pytest.mark.parametrize("sampler", ["learned", "uniform"])
@pytest.mark.parametrize("planner", ["rrt", "rrtconnect"])
def test_same_seed_gives_the_same_path(checker, planner, sampler):
    ex = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)
    paths = []
    for _ in range(2):
        res = plan(PlanningProblem(BLOCKED_START, BLOCKED_GOAL, checker, exemplars=ex),
                   PlanSettings(planner=planner, sampler=sampler, time_limit=5.0), np.random.default_rng(5))
        assert res.ok, res.message
        paths.append(res.path)
    assert paths[0].shape == paths[1].shape and np.array_equal(paths[0], paths[1])


# ----------------------------------------------------------------------------- time parameterisation, length


@pytest.fixture(scope="module")
def solved(checker):
    res = _plan(checker, "rrtconnect", "learned", np.linspace(BLOCKED_START, BLOCKED_GOAL, 8), velocity_scale=0.5)
    assert res.ok
    return res


def test_time_parameterisation_respects_velocity_and_acceleration_limits(solved):
    """Default scaling 0.5 / 0.5: rest-to-rest quintics; sampled densely, no joint exceeds either scaled
    limit, and on every segment one of the two limits is reached (the timing is as fast as allowed)."""
    vmax, amax = robot().velocity_limits, ACCELERATION_LIMITS
    t, path = solved.times, solved.path
    assert t.shape == (len(path),) and t[0] == 0.0 and np.all(np.diff(t) > 0)
    ts = np.linspace(0.0, t[-1], 20_001)
    q, v, a = quintic_profile(path, t, ts)
    assert np.all(np.abs(v) <= 0.5 * vmax * (1 + 1e-6)) and np.all(np.abs(a) <= 0.5 * amax * (1 + 1e-6))
    np.testing.assert_allclose(q[0], path[0])
    np.testing.assert_allclose(q[-1], path[-1])
    for i in range(len(path) - 1):
        seg = (ts >= t[i]) & (ts <= t[i + 1])
        reached = max((np.abs(v[seg]) / (0.5 * vmax)).max(), (np.abs(a[seg]) / (0.5 * amax)).max())
        assert reached > 0.99, (i, reached)
    # the waypoints are stops: velocity and acceleration 0 there
    _, v_at, a_at = quintic_profile(path, t, t)
    np.testing.assert_allclose(v_at, 0.0, atol=1e-9)
    np.testing.assert_allclose(a_at, 0.0, atol=1e-9)


def test_scaling_factors_scale_the_timing(solved):
    vmax, path = robot().velocity_limits, solved.path
    full = time_parameterize(path, vmax, 1.0, ACCELERATION_LIMITS, 1.0)
    # velocity x 1/4 and acceleration x 1/16 stretch every quintic segment exactly 4-fold
    np.testing.assert_allclose(time_parameterize(path, vmax, 0.25, ACCELERATION_LIMITS, 1 / 16), 4 * full, rtol=1e-12)
    # a lower acceleration scale alone never makes it faster
    assert np.all(time_parameterize(path, vmax, 1.0, ACCELERATION_LIMITS, 0.1) >= full - 1e-12)
    # without acceleration limits: constant speed per segment (the old behaviour), faster still
    const = time_parameterize(path, vmax, 1.0)
    assert const[-1] < full[-1]
    speed = np.abs(np.diff(path, axis=0)) / np.diff(const)[:, None]
    np.testing.assert_allclose((speed / vmax).max(axis=1), 1.0, rtol=1e-9)


def test_plan_settings_refuse_bad_acceleration_scale():
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="acceleration_scale"):
            PlanSettings(acceleration_scale=bad)


def test_time_parameterize_by_hand():
    path = np.zeros((3, 7))
    path[1, 0] = 0.75  # right_s0 (1.5 rad/s) moves 0.75 rad: 1 s at half speed
    path[2, 0] = 0.75
    path[2, 6] = 2.0  # right_w2 (4 rad/s) moves 2 rad: 1 s at half speed
    np.testing.assert_allclose(time_parameterize(path, robot().velocity_limits, 0.5), [0.0, 1.0, 2.0])


def test_time_parameterisation_can_be_off(checker):
    res = _plan(checker, "rrtconnect", "uniform", time_parameterize=False)
    assert res.ok and res.times is None


def test_path_length_is_the_sum_of_segment_norms(solved):
    p = solved.path
    assert solved.path_length == pytest.approx(sum(np.linalg.norm(b - a) for a, b in zip(p[:-1], p[1:])), rel=1e-12)
    assert path_length(np.zeros((1, 7))) == 0.0
    sq = np.array([[0.0] * 7, [3.0, 4.0] + [0.0] * 5, [3.0, 4.0, 12.0] + [0.0] * 4])
    assert path_length(sq) == pytest.approx(17.0)


# ----------------------------------------------------------------------------- regressions found while testing


def test_dense_revalidation_failure_is_not_reported_as_a_planning_failure():
    """A path that passes the 0.01 rad motion checks but not the 0.004 rad re-validation made plan() give up
    (PLANNING_FAILED after ~0.3 s of a 2 s budget) in ~5% of problems. Learned RRT is deterministic per seed."""
    r = robot()
    mid = 0.5 * (BLOCKED_START + BLOCKED_GOAL)
    scene = Scene((Box((0.08, 0.08, 0.08), translation(link_points(mid, 6).mean(0))),))
    checker = CollisionChecker(r, scene)
    judge = truth_checker(scene)
    ex = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)
    outcomes = []
    for seed in range(4):
        res = plan(PlanningProblem(BLOCKED_START, BLOCKED_GOAL, checker, exemplars=ex),
                   PlanSettings(planner="rrt", sampler="learned", time_limit=5.0), np.random.default_rng(seed))
        hits = truth_path_hits(judge, res.path) if res.ok else None
        outcomes.append((seed, res.status.name, round(res.planning_time, 2), res.message, hits))
    assert all(o[1] == "SUCCESS" and o[4] == [] for o in outcomes), outcomes


def test_returned_paths_are_free_by_the_truth(checker, judge):
    """Learned RRT, seeds 6-9 (deterministic): every plan succeeds and every path is free by the independent
    truth, checked every 5 mrad at both finger limits."""
    ex = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)
    bad = []
    for seed in range(6, 10):
        res = plan(PlanningProblem(BLOCKED_START, BLOCKED_GOAL, checker, exemplars=ex),
                   PlanSettings(planner="rrt", sampler="learned", time_limit=5.0), np.random.default_rng(seed))
        if not res.ok:
            bad.append((seed, res.status.name, res.message))
        elif hits := truth_path_hits(judge, res.path):
            bad.append((seed, "collides", hits[0]))
    assert bad == [], bad


# The README's promise for the motion checks: collision meshes are padded by >= 5 mm and no point of the arm
# moves more than ~2 cm between two states a motion check looks at (0.01 rad steps, max-norm).
MAX_GAP = 0.025


def test_motion_checks_leave_no_gap_wider_than_2cm(checker, monkeypatch):
    """Every segment the planner motion-checks (OMPL's validator, RRT-Connect, shortcutting) is looked at in steps
    under which no vertex of the arm's 7 link meshes moves more than MAX_GAP. Measured with the robot's FK on the
    meshes' vertices, from the steps each call asks for (``motion_valid`` checks every ``resolution`` rad,
    max-norm)."""
    calls = []
    original = CollisionChecker.motion_valid

    def recording(self, q0, q1, resolution):
        calls.append((np.array(q0, float), np.array(q1, float), float(resolution)))
        return original(self, q0, q1, resolution)

    monkeypatch.setattr(CollisionChecker, "motion_valid", recording)
    for planner in ("rrt", "rrtconnect"):
        assert _plan(checker, planner, "uniform").ok
    assert len(calls) > 20
    gaps = []
    for q0, q1, res in calls[:: max(1, len(calls) // 40)]:
        steps = max(1, int(np.ceil(np.abs(q1 - q0).max() / res)))
        for k in {0, steps // 2, steps - 1}:  # a step at either end and one in the middle
            qa, qb = q0 + (q1 - q0) * (k / steps), q0 + (q1 - q0) * ((k + 1) / steps)
            gaps.append(max(np.linalg.norm(link_points(qb, b) - link_points(qa, b), axis=1).max() for b in range(7)))
    assert max(gaps) < MAX_GAP, f"largest move between checked states {max(gaps):.3f} m"


# ----------------------------------------------------------------------------- learned RRT-Connect: the exemplar chain


def test_exemplar_chain_stops_at_the_box_and_leaves_its_rows_as_the_gap(checker):
    """Exemplars on the blocked straight line: the start side joins the rows before the box, the goal
    side those after it, and the gap is exactly the rows in between (the ones in collision)."""
    line = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)
    free = checker.check(line)
    assert free[0] and free[-1] and not free.all()
    blocked = np.nonzero(~free)[0]
    chain = planner_mod.exemplar_chain(BLOCKED_START, BLOCKED_GOAL, line, checker, 0.01, time.perf_counter() + 30)
    assert not chain.complete
    # start + rows 1.. up to the box; goal + rows back to the box (rows 0 and 7 are start and goal themselves)
    np.testing.assert_array_equal(np.array(chain.prefix[1:]), line[: blocked[0]])
    np.testing.assert_array_equal(np.array(chain.suffix[1:]), line[blocked[-1] + 1 :][::-1])
    np.testing.assert_array_equal(chain.gap[0], line[blocked[0] : blocked[-1] + 1])
    for part in (chain.prefix, chain.suffix):  # every link of both chains is free
        assert all(checker.motion_valid(a, b, 0.003) for a, b in zip(part[:-1], part[1:]))


def test_exemplar_chain_broken_between_adjacent_free_rows_keeps_them_as_the_gap(checker):
    """Two free rows on either side of the box and nothing between them: the chord crosses the box, both
    ends join a row, and the gap is those two rows (Algorithm 1 samples around the break, not nowhere)."""
    line = np.linspace(BLOCKED_START, BLOCKED_GOAL, 40)
    free = checker.check(line)
    blocked = np.nonzero(~free)[0]
    rows = np.stack([line[blocked[0] - 1], line[blocked[-1] + 1]])
    assert checker.check(rows).all() and not checker.motion_valid(rows[0], rows[1], 0.01)
    chain = planner_mod.exemplar_chain(BLOCKED_START, BLOCKED_GOAL, rows, checker, 0.01, time.perf_counter() + 30)
    assert not chain.complete and chain.nodes == 2
    np.testing.assert_array_equal(chain.gap[0], rows)


def test_learned_rrtconnect_samples_only_around_the_gap(checker, judge, sample_log):
    line = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)
    gap = int((~checker.check(line)).sum())
    res = _plan(checker, "rrtconnect", "learned", line, sampler_settings=SamplerSettings(repair_sigmas=()))
    _assert_good_path(res, judge)
    st = res.sampler
    assert st.exemplars == gap and st.chain_nodes == 8 - gap and not st.chain_complete
    # the chain already checked the gap's rows: the schedule starts at sigma_1 around them, level by level
    m = SamplerSettings().samples_per_level
    d = st.draws_per_level
    assert d[0] == 0 and d[1] > 0 and sum(d) > 0
    assert all(x == m for x in d[1 : st.level_reached]) and all(x == 0 for x in d[st.level_reached + 1 :])
    assert sample_log.count(SampleKind.LEARNED) == st.learned == sum(st.valid_per_level)
    assert len(sample_log) == st.learned + st.uniform + st.goal


@pytest.fixture(scope="module")
def big_box():
    """A 30 cm box on the straight line: uniform RRT-Connect needs tens of samples and wanders."""
    c = CollisionChecker(robot(), blocked_scene((0.3, 0.3, 0.3)))
    assert c.is_valid(BLOCKED_START) and c.is_valid(BLOCKED_GOAL)
    assert not c.motion_valid(BLOCKED_START, BLOCKED_GOAL, 0.01)
    return c


@pytest.fixture(scope="module")
def big_box_detour(big_box):
    """A short detour (what a good generator outputs): 16 states along a shortcut RRT-Connect path of this
    problem, 1.8 rad long. Not RRT*'s: it stops on the clock, and on a slow hour its 4 s path was longer than
    uniform RRT-Connect's first on seed 0 (4.07 against 3.64), on a fast one shorter (3.17)."""
    res = _plan(big_box, "rrtconnect", "uniform", seed=3, simplify=True)
    assert res.ok, res.status.name
    assert res.path_length < 2.0
    return _densify(res.path, 16)


def test_learned_rrtconnect_on_the_true_detour_checks_fewer_states_than_uniform(big_box, big_box_detour):
    """Same seeds, same problem: the exemplar chain is the path, so learned RRT-Connect checks fewer states
    (search + validation) and returns a shorter path than uniform RRT-Connect on every seed."""
    judge = truth_checker(blocked_scene((0.3, 0.3, 0.3)))
    for seed in range(3):
        runs = {}
        for sampler, ex in (("uniform", None), ("learned", big_box_detour)):
            res = _plan(big_box, "rrtconnect", sampler, ex, seed=seed, simplify=False)
            assert res.ok, (sampler, seed, res.status.name)
            assert not truth_path_hits(judge, res.path)
            runs[sampler] = res
        u, g = runs["uniform"], runs["learned"]
        print(f"seed {seed}: states uniform {u.collision['states']} learned {g.collision['states']}; "
              f"length {u.path_length:.2f} vs {g.path_length:.2f}")
        assert g.sampler.chain_complete and g.sampler.chain_nodes == 16
        assert g.collision["states"] < u.collision["states"]
        assert g.path_length < u.path_length


def test_learned_rrtconnect_with_exemplars_far_off_still_solves(big_box, judge):
    """Exemplars nowhere near any path (the arm folded up at the joint limits) must not stop RRT-Connect:
    the chain joins none, Algorithm 1 falls back, the trees still meet."""
    lim = robot().joint_limits
    far = np.repeat(lim[:, 1][None] - 0.01, 6, axis=0)
    res = _plan(big_box, "rrtconnect", "learned", far)
    assert res.ok, res.status.name
    assert not truth_path_hits(truth_checker(blocked_scene((0.3, 0.3, 0.3))), res.path)


def _on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    """p lies on the closed segment a -> b (joint space)."""
    d = b - a
    t = float(np.clip((p - a) @ d / max(d @ d, 1e-300), 0.0, 1.0))
    return bool(np.linalg.norm(a + t * d - p) <= tol)


@pytest.mark.parametrize("seed", range(4))
def test_shortcut_marks_only_the_segments_that_lie_on_the_input(checker, seed):
    """_shortcut's ``kept`` flags carry the input's certificate over to the short path: a kept segment lies
    on one segment of the input, so the planner re-certifies only the others. The blocked problem's
    unsimplified RRT-Connect paths (around the box: the greedy pass leaves corners for the random rounds),
    shortcut with the real checker."""
    from service.planner import _shortcut

    res = _plan(checker, "rrtconnect", seed=seed, simplify=False)
    assert res.status is PlanStatus.SUCCESS, res.message
    raw = res.path
    short, kept = _shortcut(raw, checker, 0.01, np.random.default_rng(seed), time.perf_counter() + 5.0)
    assert kept.shape == (len(short) - 1,)
    assert path_length(short) < path_length(raw) and (~kept).any()
    for k in np.flatnonzero(kept):
        assert any(_on_segment(short[k], raw[i], raw[i + 1]) and _on_segment(short[k + 1], raw[i], raw[i + 1])
                   for i in range(len(raw) - 1)), k
    np.testing.assert_allclose(short[[0, -1]], raw[[0, -1]])


def test_rrtstar_with_a_path_stops_improving_before_the_end_of_its_budget():
    """RRT* is anytime: with a path in hand it stops at 60% of its solve budget (RRTSTAR_IMPROVE), so the
    certificate and shortcut get the rest; without the stop it would use the whole budget but the reserve."""
    from service.planner import RRTSTAR_IMPROVE

    checker = CollisionChecker(robot(), Scene())  # free space: RRT* has a path at once
    settings = PlanSettings(planner="rrtstar", sampler="uniform", time_limit=1.0)
    res = plan(PlanningProblem(BLOCKED_START, BLOCKED_GOAL, checker), settings, np.random.default_rng(0))
    assert res.status is PlanStatus.SUCCESS, res.message
    assert RRTSTAR_IMPROVE * 0.85 * 0.9 < res.timings["solve"] < 0.8, res.timings


# ----------------------------------------------------------------------------- exemplar repair, attempts


def test_exemplars_in_collision_are_moved_to_valid_states_next_to_them(checker, judge):
    from service.repair import repair_exemplars

    inside = _inside_box_exemplars(checker)
    free = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)[[0, 1, 7]]
    assert checker.check(free).all() and not checker.check(inside).any()
    ex = np.concatenate([free[:2], inside, free[2:]])[None]  # (1, 9, 7): one proposal in path order
    rng = np.random.default_rng(0)
    out, st = repair_exemplars(ex, checker.check, robot().joint_limits, rng, sigmas=(0.02, 0.05, 0.1, 0.2))
    assert out.shape == ex.shape and st.rows == 9 and st.invalid == len(inside)
    np.testing.assert_array_equal(out[0, [0, 1, 8]], ex[0, [0, 1, 8]])  # valid rows stay exactly
    moved = out[0, 2:8]
    ok = checker.check(moved)
    assert st.repaired == int(ok.sum()) >= len(inside) - 1, st  # the box is 10 cm: 0.2 rad draws leave it
    np.testing.assert_array_equal(moved[~ok], inside[~ok])  # rows with no valid draw near them stay
    # every moved row is one of its own draws: within a few sigmas of the row it replaces
    assert np.all(np.linalg.norm(moved - inside, axis=1) <= 0.2 * 5 * np.sqrt(7))
    # and free in the independent truth too (the checker is conservative, never the other way)
    for q in moved[ok]:
        assert not truth_path_hits(judge, np.array([q, q])), q


def test_repair_draws_nothing_for_valid_rows_and_can_be_off(checker):
    from service.repair import repair_exemplars

    free = np.linspace(BLOCKED_START, BLOCKED_GOAL, 8)[[0, 1, 7]]
    rng = np.random.default_rng(3)
    out, st = repair_exemplars(free, checker.check, robot().joint_limits, rng)
    np.testing.assert_array_equal(out, free)
    assert (st.invalid, st.repaired) == (0, 0)
    assert rng.random() == np.random.default_rng(3).random()  # no draw taken
    inside = _inside_box_exemplars(checker)
    out, st = repair_exemplars(inside, checker.check, robot().joint_limits, rng, sigmas=())
    np.testing.assert_array_equal(out, inside)
    assert st.repaired == 0


def test_the_learned_planner_reports_and_uses_the_repaired_exemplars(checker, judge):
    inside = _inside_box_exemplars(checker)
    res = _plan(checker, "rrt", "learned", inside)
    _assert_good_path(res, judge)
    st = res.sampler
    assert st.exemplars_invalid == len(inside) and st.exemplars_repaired > 0
    np.testing.assert_allclose(st.exemplar_states, inside, atol=1e-6)  # what the generator gave, as given
    used = np.asarray(st.sampled_exemplar_states)
    assert used.shape == inside.shape
    assert checker.check(used).sum() == st.exemplars_repaired
    # sigma_0 draws the exact rows: the repaired ones are valid, so the level is not lost to the box
    assert st.valid_per_level[0] > 0 and not (st.fell_back and st.level_reached == 0)


def test_more_attempts_give_a_path_no_longer_than_one(checker, judge):
    """Attempt 1 of N is the one-attempt plan (same seed, same draws); later ones are kept only if shorter."""
    one = _plan(checker, "rrtconnect", seed=5)
    many = _plan(checker, "rrtconnect", seed=5, attempts=6)
    _assert_good_path(one, judge)
    _assert_good_path(many, judge)
    assert one.timings["attempts"] == 1 and many.timings["attempts"] == 6
    assert many.path_length <= one.path_length + 1e-12
    print(f"lengths: 1 attempt {one.path_length:.3f}, 6 attempts {many.path_length:.3f}")


def test_attempts_stop_when_the_budget_runs_out(checker):
    t = time.perf_counter()
    res = _plan(checker, "rrtconnect", seed=1, attempts=64, time_limit=0.3, again_if_timed_out=False)
    wall = time.perf_counter() - t
    assert res.ok, res.status.name
    assert 1 <= res.timings["attempts"] < 64 and wall < 0.3 + 0.25


@pytest.mark.parametrize("attempts", [0, 65, 2.0, True])
def test_bad_attempts_are_refused(attempts):
    with pytest.raises(ValueError, match="attempts"):
        PlanSettings(attempts=attempts)

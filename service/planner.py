"""plan(problem, settings, rng) -> PlanResult: OMPL RRT / RRT* / RRTConnect with Algorithm 1.

* RRT and RRT* are OMPL's own. OMPL 2.0.1's Python bindings never call a
  Python state sampler from RRT/RRT*, so Algorithm 1 enters through the goal:
  a ``GoalSampleableRegion`` whose ``distanceGoal`` is the true goal test and
  whose ``sampleGoal`` is :class:`~service.sampler.ExemplarSampler`, with the
  goal bias at 1 so every sample the tree grows towards comes from it (the
  ordinary 5% true-goal bias is applied inside the sampler).
* RRTConnect grows two trees and would treat goal samples as new roots, so it
  is our own RRT-Connect over the same checker and the same sampler (uniform
  or learned), which also keeps every random draw in the caller's ``rng``.
  Learned RRT-Connect first walks the exemplar chain start -> e_1 -> ... ->
  e_K -> goal (:func:`exemplar_chain`): the exemplars joined to the start by
  free segments seed the start tree, those joined to the goal seed the goal
  tree, and Algorithm 1 then samples around the exemplars of the gap left
  between the two ends only. Drawing the two trees' targets from all the
  exemplars, as before, gave nothing over uniform on end-to-end problems: most
  draws landed where a tree already was. The search is still RRT-Connect with
  extra tree nodes, so it stays probabilistically complete.
* Every planner uses the same validity checker and a motion validator that
  checks segments in batches at ``motion_resolution``. The returned path is
  certified free between its samples too (``CollisionChecker.path_certified``:
  samples at most ``validation_resolution`` apart and closer where a body
  sweeps more than 8 mm between them, each interval's ends clearing
  everything by half of what any body can sweep along it, halved where they do
  not): a sampled check at any step can step over a graze thinner than the
  step. An approximate solution is a failure.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from ganplan_client.models import MoveItErrorCode
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from .collision import CollisionChecker
from .escape import escape_start
from .robot import InvalidRobotState, JointLimitError
from .repair import repair_exemplars
from .rrt_connect import rrt_connect
from .sampler import ExemplarSampler, SamplerSettings, SamplerStats, unique_exemplars

ou.setLogLevel(ou.LOG_WARN)


# The outcome of a plan is MoveIt's error code, the same enum the wire carries.
PlanStatus = MoveItErrorCode


class PlannerKind(str, Enum):
    RRT = "rrt"
    RRTSTAR = "rrtstar"
    RRTCONNECT = "rrtconnect"


class SamplerKind(str, Enum):
    LEARNED = "learned"
    UNIFORM = "uniform"


# A link point moves at most ~2.1 m per radian of joint-space (L2) motion (see
# collision.max_link_speed and the README): 0.01 rad keeps the worst-case gap between
# two motion-checked states at ~2 cm, the typical one (links near the shoulder) well
# under 1 cm. The returned path is certified from samples 0.003 rad apart: each
# interval's ends must clear everything by half the interval's sweep bound (a few mm),
# so nothing is left between samples (the meshes are Baxter's own, unpadded, issue 9).
DEFAULT_MOTION_RESOLUTION = 0.01
# The certificate's largest sample spacing (rad, max-norm); its margins set a finer one along almost every
# segment, so a finer value only adds samples (0.003 rad did: the certificate took 33% longer, the plan p50
# 144 vs 115 ms on 27 held-out answers). Re-plans after a failed certificate go finer, down to
# REPLAN_MIN_RESOLUTION.
DEFAULT_VALIDATION_RESOLUTION = 0.01
REPLAN_MIN_RESOLUTION = 0.003
# Share of its solve budget after which RRT* stops improving a path it has (it is anytime; the path's
# certificate and shortcut need the rest: at 0.1 s, planning to the end left too little, 15% vs RRT's 25%).
RRTSTAR_IMPROVE = 0.6
MAX_ATTEMPTS = 64

# Baxter's URDF gives velocity limits but no acceleration limits (MoveIt needs them for time
# parameterisation all the same): these are assumed, conservative values in rad/s^2 for the right
# arm (s0, s1, e0, e1 / w0, w1, w2). Scaled by max_acceleration_scaling_factor.
ACCELERATION_LIMITS = np.array([4.0, 4.0, 4.0, 4.0, 8.0, 8.0, 8.0])
# A rest-to-rest quintic s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 over a segment of length d and
# duration T peaks at 15/8 d/T in velocity and 10/sqrt(3) d/T^2 in acceleration.
_QUINTIC_PEAK_V = 15.0 / 8.0
_QUINTIC_PEAK_A = 10.0 / np.sqrt(3.0)


@dataclass(frozen=True)
class PlanSettings:
    planner: PlannerKind = PlannerKind.RRT
    sampler: SamplerKind = SamplerKind.LEARNED
    time_limit: float = 0.5  # seconds, for the whole call (setup + solve + simplify + validation)
    range: float = 0.6  # max extension per step, rad (L2)
    motion_resolution: float = DEFAULT_MOTION_RESOLUTION
    validation_resolution: float = DEFAULT_VALIDATION_RESOLUTION
    simplify: bool = True
    time_parameterize: bool = True
    velocity_scale: float = 0.5  # fraction of Baxter's joint velocity limits used for timing
    # fraction of ACCELERATION_LIMITS used for timing; None: constant speed per segment (no acceleration limit)
    acceleration_scale: float | None = 0.5
    sampler_settings: SamplerSettings = SamplerSettings()
    # MoveIt's num_planning_attempts: plan this many times (one after the other, within time_limit) and return
    # the shortest certified path. Attempts after the first start only while time is left.
    attempts: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.attempts, bool) or not isinstance(self.attempts, int) or not 1 <= self.attempts <= MAX_ATTEMPTS:
            raise ValueError(f"attempts must be an integer in [1, {MAX_ATTEMPTS}]")
        if not (0.0 < self.time_limit <= 120.0):
            raise ValueError("time_limit must be in (0, 120] s")
        if not (0.0 < self.motion_resolution <= 0.2 and 0.0 < self.validation_resolution <= self.motion_resolution):
            raise ValueError("need 0 < validation_resolution <= motion_resolution <= 0.2 rad")
        if not (0.0 < self.velocity_scale <= 1.0):
            raise ValueError("velocity_scale must be in (0, 1]")
        if self.acceleration_scale is not None and not (0.0 < self.acceleration_scale <= 1.0):
            raise ValueError("acceleration_scale must be in (0, 1] or None")
        object.__setattr__(self, "planner", PlannerKind(self.planner))
        object.__setattr__(self, "sampler", SamplerKind(self.sampler))


@dataclass(frozen=True)
class PlanningProblem:
    """start, goal: (7,) radians; checker: validity against one scene; exemplars: (K, 7) or (P, K, 7) radians."""

    start: np.ndarray
    goal: np.ndarray
    checker: CollisionChecker
    exemplars: np.ndarray | None = None
    # The scene less the voxels the start touches (perception.release_start): with it, a start in contact with
    # perceived voxels (not with the robot's own bodies) is left by a short certified step (service.escape).
    start_release: CollisionChecker | None = None


@dataclass
class PlanResult:
    status: PlanStatus
    path: np.ndarray | None = None  # (M, 7) radians
    times: np.ndarray | None = None  # (M,) seconds from start
    planning_time: float = 0.0
    path_length: float | None = None  # sum of joint-space segment norms, rad
    sampler: SamplerStats | None = None
    message: str = ""
    timings: dict = field(default_factory=dict)
    collision: dict = field(default_factory=dict)
    start_escape: float | None = None  # rad: the certified step off a start that touched perceived voxels

    @property
    def ok(self) -> bool:
        return self.status is PlanStatus.SUCCESS


def path_length(path: np.ndarray) -> float:
    """Sum of joint-space segment norms of a (M, 7) path, radians."""
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def time_parameterize(path: np.ndarray, velocity_limits: np.ndarray, scale: float,
                      acceleration_limits: np.ndarray | None = None, acceleration_scale: float = 1.0) -> np.ndarray:
    """Times (M,) of the waypoints of a (M, 7) path.

    Without ``acceleration_limits``: constant speed per segment, no joint above ``scale`` x its
    velocity limit. With them: every waypoint is a stop (velocity and acceleration 0) and each
    segment a rest-to-rest quintic, the shortest for which no joint exceeds ``scale`` x its velocity
    limit nor ``acceleration_scale`` x its acceleration limit anywhere on the segment.
    """
    dq = np.abs(np.diff(path, axis=0))
    dt = np.max(dq / (scale * np.asarray(velocity_limits)), axis=1)
    if acceleration_limits is not None:
        t_v = _QUINTIC_PEAK_V * dt
        t_a = np.sqrt(_QUINTIC_PEAK_A * dq / (acceleration_scale * np.asarray(acceleration_limits)))
        dt = np.maximum(t_v, t_a.max(axis=1))
    return np.concatenate([[0.0], np.cumsum(dt)])


def quintic_profile(path: np.ndarray, times: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities, accelerations (len(t), 7) of the rest-to-rest quintic timing at times ``t``."""
    t = np.clip(np.asarray(t, float), times[0], times[-1])
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    T = np.maximum(times[seg + 1] - times[seg], 1e-12)[:, None]
    tau = (t - times[seg])[:, None] / T
    d = path[seg + 1] - path[seg]
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2
    return path[seg] + s * d, ds * d, dds * d


# ----------------------------------------------------------------------------- OMPL adapters


def _to_np(state, dof: int) -> np.ndarray:
    return np.fromiter((state[i] for i in range(dof)), float, dof)


def _assign(state, q: np.ndarray) -> None:
    for i, v in enumerate(q):
        state[i] = float(v)


class _ValidityChecker(ob.StateValidityChecker):
    def __init__(self, si, checker: CollisionChecker):
        super().__init__(si)
        self.checker = checker
        self.dof = checker.robot.dof
        self.calls = 0

    def isValid(self, state) -> bool:  # noqa: N802 (OMPL's name)
        self.calls += 1
        return self.checker.is_valid(_to_np(state, self.dof))


class _MotionValidator(ob.MotionValidator):
    """Batched segment checks at a fixed joint-space resolution."""

    def __init__(self, si, checker: CollisionChecker, resolution: float):
        super().__init__(si)
        self.checker = checker
        self.resolution = resolution
        self.dof = checker.robot.dof
        self.calls = 0

    def checkMotion(self, s1, s2, *rest) -> bool:  # noqa: N802
        self.calls += 1
        return self.checker.motion_valid(_to_np(s1, self.dof), _to_np(s2, self.dof), self.resolution)


class _LearnedGoal(ob.GoalSampleableRegion):
    """True goal test, Algorithm-1 samples. Counts its calls (tests prove the planner draws from it)."""

    def __init__(self, si, goal: np.ndarray, sampler: ExemplarSampler, threshold: float = 1e-6):
        super().__init__(si)
        self.goal = goal
        self.sampler = sampler
        self.sample_calls = 0
        self.setThreshold(threshold)

    def distanceGoal(self, state) -> float:  # noqa: N802
        return float(np.linalg.norm(_to_np(state, len(self.goal)) - self.goal))

    def sampleGoal(self, state) -> None:  # noqa: N802
        self.sample_calls += 1
        q, _ = self.sampler.sample()
        _assign(state, q)

    def maxSampleCount(self) -> int:  # noqa: N802
        return 1 << 30


def _space(limits: np.ndarray):
    dof = len(limits)
    space = ob.RealVectorStateSpace(dof)
    bounds = ob.RealVectorBounds(dof)
    for i, (lo, hi) in enumerate(limits):
        bounds.setLow(i, float(lo))
        bounds.setHigh(i, float(hi))
    space.setBounds(bounds)
    return space


# ----------------------------------------------------------------------------- plan


def _validate_endpoints(problem: PlanningProblem) -> PlanResult | None:
    robot = problem.checker.robot
    for q, name, invalid in (
        (problem.start, "start", PlanStatus.START_STATE_INVALID),
        (problem.goal, "goal", PlanStatus.GOAL_STATE_INVALID),
    ):
        try:
            robot.validate(q, what=f"{name} state")
        except JointLimitError as exc:
            return PlanResult(invalid, message=str(exc))
        except InvalidRobotState as exc:
            return PlanResult(PlanStatus.INVALID_ROBOT_STATE, message=str(exc))
    if not problem.checker.is_valid(problem.start):
        return PlanResult(PlanStatus.START_STATE_IN_COLLISION, message="start state is in collision")
    if not problem.checker.is_valid(problem.goal):
        return PlanResult(PlanStatus.GOAL_IN_COLLISION, message="goal state is in collision")
    return None


def plan(problem: PlanningProblem, settings: PlanSettings, rng: np.random.Generator) -> PlanResult:
    """Plan a collision-free joint path from problem.start to problem.goal.

    The whole call (checks, solve, simplification, dense validation) stays within
    settings.time_limit plus a few milliseconds. Every random draw comes from
    ``rng`` (OMPL's planners only ever ask our goal region for samples), so a
    seeded call is reproducible. When a path fails the certified re-validation (it
    clipped an obstacle between two motion-checked states) planning resumes at
    half the motion-check step with the time that is left.
    """
    t0 = time.perf_counter()
    deadline = t0 + settings.time_limit
    checker = problem.checker
    robot = checker.robot
    stats0 = checker.stats.as_dict()
    bad = _validate_endpoints(problem)
    if bad is not None and bad.status is PlanStatus.START_STATE_IN_COLLISION and problem.start_release is not None:
        off = _plan_off_start(problem, settings, rng, t0, deadline)
        if off is not None:
            return off
    if bad is not None:
        bad.planning_time = time.perf_counter() - t0
        return bad
    start = np.asarray(problem.start, float)
    goal = np.asarray(problem.goal, float)
    learned = settings.sampler is SamplerKind.LEARNED
    if learned and problem.exemplars is None:
        raise ValueError("the learned sampler needs exemplars")
    generated = unique_exemplars(problem.exemplars) if learned else None
    exemplars, repair = None, None
    if learned:
        # Rows in collision moved to a valid state next to them (service.repair); their checks count against
        # the budget like every other check.
        sst = settings.sampler_settings
        exemplars, repair = repair_exemplars(problem.exemplars, checker.check, robot.joint_limits, rng,
                                             sst.repair_sigmas, sst.repair_draws)
    chain = None
    if learned and settings.planner is PlannerKind.RRTCONNECT:
        # The chain's checks count against the budget like every other check (deadline less the reserve below).
        chain = exemplar_chain(start, goal, exemplars, checker, settings.motion_resolution,
                               deadline - _reserve(settings.time_limit))
        centres = chain.gap
    else:
        centres = exemplars
    # The gap's rows were all checked by the chain (the free ones could not be joined, the others are in
    # collision): sigma_0's exact copies of them would only spend a level and trigger the fallback.
    first = 1 if chain is not None and settings.sampler_settings.levels > 1 else 0
    sampler = ExemplarSampler(
        centres, robot.joint_limits, checker.is_valid, settings.sampler_settings, rng, goal=goal, first_level=first,
        check_many=checker.check,
    )
    if generated is not None:
        # What the generator proposed (radians), so a caller can judge the exemplars themselves.
        sampler.stats.exemplar_states = np.round(generated, 6).tolist()
        sampler.stats.sampled_exemplar_states = np.round(unique_exemplars(exemplars), 6).tolist()
        sampler.stats.exemplars_invalid = repair.invalid
        sampler.stats.exemplars_repaired = repair.repaired
    if chain is not None:
        sampler.stats.chain_nodes = chain.nodes
        sampler.stats.chain_complete = chain.complete
    reserve = _reserve(settings.time_limit)
    timings: dict[str, float] = {"solve": 0.0}
    best: np.ndarray | None = None
    status, message = PlanStatus.TIMED_OUT, "no exact solution within the time limit"
    attempts = 0
    while attempts < settings.attempts and time.perf_counter() < deadline - reserve:
        # Later attempts search afresh (no exemplar chain: a complete chain would give the same path again).
        outcome, path, why = _attempt(start, goal, checker, sampler, chain if attempts == 0 else None,
                                      exemplars, settings, deadline, reserve, rng, timings,
                                      None if best is None else path_length(best))
        attempts += 1
        if path is not None and (best is None or path_length(path) < path_length(best)):
            best = path
        if best is None:  # the first attempt found nothing in the time it had
            status, message = outcome, why
            break
    timings["attempts"] = float(attempts)
    if best is not None:
        result = PlanResult(PlanStatus.SUCCESS, path=best, path_length=path_length(best), sampler=sampler.stats,
                            times=_times(best, robot, settings), timings=timings)
        return _finish(result, t0, checker, stats0)
    return _finish(PlanResult(status, message=message, sampler=sampler.stats, timings=timings), t0, checker, stats0)


def _attempt(start, goal, checker: CollisionChecker, sampler: ExemplarSampler, chain, exemplars,
             settings: PlanSettings, deadline: float, reserve: float, rng: np.random.Generator,
             timings: dict, shorter_than: float | None) -> tuple[PlanStatus, np.ndarray | None, str]:
    """One planning attempt: solve, certify, shortcut; re-planned at a finer motion-check step while a found
    path fails its certificate. Returns (status, certified path or None, message). With ``shorter_than``
    (the best path's length so far) a path that is not shorter is dropped before its certificate."""
    resolution = settings.motion_resolution
    message = "no exact solution within the time limit"
    while True:
        solve_budget = deadline - time.perf_counter() - reserve
        if solve_budget <= 1e-3:
            return PlanStatus.TIMED_OUT, None, message
        t_solve = time.perf_counter()
        if settings.planner is PlannerKind.RRTCONNECT:
            if chain is not None and resolution != settings.motion_resolution:
                # A re-plan at a finer step: the chain's segments were checked at the coarser one.
                chain = exemplar_chain(start, goal, exemplars, checker, resolution,
                                       time.perf_counter() + solve_budget)
            seeds = None if chain is None else (chain.prefix, chain.suffix)
            if chain is not None and chain.complete:
                raw = np.array(chain.prefix + chain.suffix[::-1])
            else:
                raw = rrt_connect(start, goal, checker, sampler, settings.range, solve_budget, resolution, seeds)
        else:
            raw = _solve_ompl(start, goal, checker, sampler, settings, solve_budget, resolution)
        timings["solve"] += time.perf_counter() - t_solve
        if raw is None:
            return PlanStatus.TIMED_OUT, None, message
        path = raw
        if shorter_than is not None:
            # Another path is in hand: shortcut first, and certify only a path shorter than it.
            t_s = time.perf_counter()
            short = _shortcut(raw, checker, resolution, rng, t_s + 0.5 * (deadline - t_s))[0] \
                if settings.simplify and len(raw) > 2 else raw
            timings["simplify"] = timings.get("simplify", 0.0) + time.perf_counter() - t_s
            if path_length(short) >= shorter_than:
                return PlanStatus.SUCCESS, None, ""
            t_v = time.perf_counter()
            ok = checker.path_certified(short, settings.validation_resolution, deadline)
            timings["validate"] = timings.get("validate", 0.0) + time.perf_counter() - t_v
            if ok is None:
                return PlanStatus.TIMED_OUT, None, "the time limit ran out while re-validating the path"
            return PlanStatus.SUCCESS, short if ok else None, ""  # a path is in hand: no finer re-plan
        else:
            # Certify the path as found first, so that a path in hand is never lost to polishing it; then
            # shortcut it with half of what is left and keep the shorter path only if it is certified as well.
            t_v = time.perf_counter()
            ok = checker.path_certified(raw, settings.validation_resolution, deadline)
            timings["validate"] = timings.get("validate", 0.0) + time.perf_counter() - t_v
            if ok is None:
                return PlanStatus.TIMED_OUT, None, "the time limit ran out while re-validating the path"
            if ok and settings.simplify and len(raw) > 2 and time.perf_counter() < deadline:
                t_s = time.perf_counter()
                short, kept = _shortcut(raw, checker, resolution, rng, t_s + 0.5 * (deadline - t_s))
                timings["simplify"] = timings.get("simplify", 0.0) + time.perf_counter() - t_s
                if path_length(short) < path_length(raw):
                    t_v = time.perf_counter()
                    # only the segments the shortcut made: the rest lie on the certified path
                    if all(checker.path_certified(short[k : k + 2], settings.validation_resolution, deadline)
                           is True for k in np.flatnonzero(~kept)):
                        path = short
                    timings["validate"] += time.perf_counter() - t_v
            if ok:
                return PlanStatus.SUCCESS, path, ""
        # The path clipped an obstacle (or came within 0.01 mm of one) between motion-checked states: plan
        # again, finer.
        resolution = max(resolution / 2.0, min(settings.validation_resolution, REPLAN_MIN_RESOLUTION))
        message = "every path found failed the certified re-validation"


def _plan_off_start(problem: PlanningProblem, settings: PlanSettings, rng: np.random.Generator, t0: float,
                    deadline: float) -> PlanResult | None:
    """A start in contact with perceived voxels: plan from a state a short certified step away (service.escape)
    and put the start in front of the path. None when no such step is found (the start stays refused)."""
    away = escape_start(problem.start, problem.checker, problem.start_release, rng,
                        deadline=deadline - _reserve(settings.time_limit))
    left = deadline - time.perf_counter()
    if away is None or left <= 1e-3:
        return None
    inner = plan(dataclasses.replace(problem, start=away, start_release=None),
                 dataclasses.replace(settings, time_limit=left), rng)
    start = np.asarray(problem.start, float)
    if inner.ok:
        inner.path = np.vstack([start, inner.path])
        inner.path_length = path_length(inner.path)
        inner.times = _times(inner.path, problem.checker.robot, settings)
    inner.start_escape = float(np.linalg.norm(away - start))
    inner.message = (inner.message + "; " if inner.message else "") + (
        f"the start touched perceived voxels: planned from a state {inner.start_escape:.3f} rad away, reached by a "
        "certified step through what the robot fills at the start")
    inner.planning_time = time.perf_counter() - t0
    return inner


def _times(path: np.ndarray, robot, settings: PlanSettings) -> np.ndarray | None:
    """The waypoint times of a returned path under the request's scaling (None when timing is off)."""
    if not settings.time_parameterize:
        return None
    accel = None if settings.acceleration_scale is None else ACCELERATION_LIMITS[: robot.dof]
    return time_parameterize(path, robot.velocity_limits, settings.velocity_scale, accel,
                             settings.acceleration_scale or 1.0)


def _reserve(time_limit: float) -> float:
    """Seconds kept back from the solve for the path's certificate and shortcut: 30% of the budget, within
    [0.01, 0.15]. A certificate took 10-80 ms in process (p50 ~20 ms, 60 held-out hard problems); 0.15 s leaves
    room for a loaded machine, where more would only stop the search early on hard problems."""
    return float(np.clip(0.3 * time_limit, 0.01, 0.15))


def _finish(result: PlanResult, t0: float, checker: CollisionChecker, stats0: dict) -> PlanResult:
    result.planning_time = time.perf_counter() - t0
    now = checker.stats.as_dict()
    result.collision = {k: now[k] - stats0[k] for k in now}
    return result


def _solve_ompl(start, goal, checker, sampler: ExemplarSampler, settings: PlanSettings, budget: float,
                resolution: float) -> np.ndarray | None:
    """OMPL RRT or RRT* whose every sample comes from ``sampler`` (goal region with goal bias 1)."""
    robot = checker.robot
    space = _space(robot.joint_limits)
    si = ob.SpaceInformation(space)
    svc = _ValidityChecker(si, checker)
    si.setStateValidityChecker(svc)
    mv = _MotionValidator(si, checker, resolution)
    si.setMotionValidator(mv)
    si.setup()
    pdef = ob.ProblemDefinition(si)
    s = si.allocState()
    _assign(s, start)
    pdef.addStartState(s)
    goal_obj = _LearnedGoal(si, goal, sampler)
    pdef.setGoal(goal_obj)
    planner = og.RRT(si) if settings.planner is PlannerKind.RRT else og.RRTstar(si)
    planner.setRange(settings.range)
    # Every sample the tree grows towards comes from Algorithm 1 (which applies the
    # ordinary true-goal bias itself), so OMPL's own RNG never decides anything.
    planner.setGoalBias(1.0)
    planner.setProblemDefinition(pdef)
    planner.setup()
    if settings.planner is PlannerKind.RRTSTAR:
        # RRT* is anytime: once it has a path it stops improving at 60% of its budget, so that the path's
        # certificate (often 20-50 ms) still fits the request's time; without a path it plans to the end.
        # (RRT* hands its path to the problem only when solve returns: its best cost says whether it has one)
        t_end = time.perf_counter() + budget
        t_soft = time.perf_counter() + RRTSTAR_IMPROVE * budget
        best = planner.bestCost

        def done() -> bool:
            now = time.perf_counter()
            return now >= t_end or (now >= t_soft and math.isfinite(best().value()))

        planner.solve(ob.PlannerTerminationCondition(done))
    else:
        planner.solve(budget)
    _keep = (svc, mv, goal_obj)  # the Python adapters must outlive solve()
    if not pdef.hasExactSolution():
        return None
    p = pdef.getSolutionPath()
    path = np.array([_to_np(p.getState(i), robot.dof) for i in range(p.getStateCount())])
    del _keep
    return path


def _shortcut(path: np.ndarray, checker: CollisionChecker, resolution: float, rng: np.random.Generator,
              deadline: float, rounds: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Random shortcutting: join two random points of the path when the straight segment is free.

    Returns the path (M', 7) and kept (M'-1,) bool: True where a segment lies on one of the input's segments
    (its certificate carries over), False where shortcutting made it (it needs its own)."""
    path = np.asarray(path, float)
    # Greedy pass first: from each waypoint jump to the farthest directly reachable one.
    out = [path[0]]
    kept = []
    i = 0
    while i < len(path) - 1:
        j = len(path) - 1
        while j > i + 1 and time.perf_counter() < deadline and not checker.motion_valid(path[i], path[j], resolution):
            j -= 1
        if time.perf_counter() >= deadline:
            return path, np.ones(len(path) - 1, bool)  # out of time: keep the path as planned
        out.append(path[j])
        kept.append(j == i + 1)
        i = j
    path = np.array(out)
    kept = np.array(kept, bool)
    for _ in range(rounds):
        if len(path) < 3 or time.perf_counter() >= deadline:
            break
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        a, b = np.sort(rng.uniform(0, cum[-1], 2))
        ia, ib = np.searchsorted(cum, a) - 1, np.searchsorted(cum, b) - 1
        ia, ib = max(ia, 0), min(max(ib, 0), len(seg) - 1)
        if ib <= ia:
            continue
        qa = path[ia] + (a - cum[ia]) / max(seg[ia], 1e-12) * (path[ia + 1] - path[ia])
        qb = path[ib] + (b - cum[ib]) / max(seg[ib], 1e-12) * (path[ib + 1] - path[ib])
        if np.linalg.norm(qa - qb) + 1e-9 >= b - a:
            continue
        if checker.motion_valid(qa, qb, resolution):
            path = np.concatenate([path[: ia + 1], [qa, qb], path[ib + 1 :]])
            # path[ia] -> qa lies on old segment ia, qb -> path[ib + 1] on old segment ib
            kept = np.concatenate([kept[: ia + 1], [False], kept[ib:]])
    return path, kept


@dataclass(frozen=True)
class ExemplarChain:
    """What walking start -> e_1 -> ... -> e_K -> goal with motion checks gave.

    prefix: start, then the exemplars joined to it one after the other by free segments;
    suffix: goal, then the exemplars joined to it walking the chain backwards;
    gap: (P, G, 7) the exemplar rows of every proposal strictly between the two ends, or the rows either
    side of the break when the ends are adjacent rows that do not see each other (None if complete
    with G = 0);
    complete: the last state of the prefix reaches the last of the suffix by a free segment, so
    prefix + reversed suffix is a path.
    """

    prefix: list
    suffix: list
    gap: np.ndarray | None
    complete: bool

    @property
    def nodes(self) -> int:
        """Exemplars joined to either end."""
        return len(self.prefix) + len(self.suffix) - 2


def exemplar_chain(start: np.ndarray, goal: np.ndarray, exemplars: np.ndarray, checker: CollisionChecker,
                   resolution: float, deadline: float) -> ExemplarChain:
    """Join the exemplars (K, 7) or (P, K, 7), in path order, to the start and to the goal.

    Of P proposals the one with the most free rows is walked (the others share its row indices
    for the gap): its free rows, forwards from the start while each segment is free, then
    backwards from the goal down to the row after the prefix's last. Invalid rows are skipped:
    they are centres for Algorithm 1, not states. Stops early (with what it has) at ``deadline``.
    """
    ex = np.asarray(exemplars, float)
    ex = ex[None] if ex.ndim == 2 else ex
    if ex.ndim != 3 or ex.shape[-1] != len(start):
        raise ValueError(f"exemplars must be (K, {len(start)}) or (P, K, {len(start)}), got {np.shape(exemplars)}")
    p, k, _ = ex.shape
    free = checker.check(ex.reshape(-1, ex.shape[-1])).reshape(p, k)
    best = int(np.argmax(free.sum(axis=1)))
    rows = [int(i) for i in np.nonzero(free[best])[0]]
    chain = ex[best]
    prefix, a = [np.asarray(start, float)], -1
    for i in rows:
        if time.perf_counter() > deadline or not checker.motion_valid(prefix[-1], chain[i], resolution):
            break
        prefix.append(chain[i])
        a = i
    suffix, b = [np.asarray(goal, float)], k
    for i in reversed(rows):
        if i <= a or time.perf_counter() > deadline or not checker.motion_valid(suffix[-1], chain[i], resolution):
            break
        suffix.append(chain[i])
        b = i
    # The two ends may see each other past rows that are in collision (or the whole chain is free).
    complete = time.perf_counter() <= deadline and checker.motion_valid(prefix[-1], suffix[-1], resolution)
    if b - a > 1:
        gap = ex[:, a + 1 : b]
    elif not complete:
        # The chain broke between two adjacent rows (the segment cuts a corner of the true path):
        # sample around the rows either side of the break, not uniformly.
        gap = ex[:, max(a, 0) : min(b, k - 1) + 1]
    else:
        gap = None
    return ExemplarChain(prefix=prefix, suffix=suffix, gap=gap, complete=bool(complete))

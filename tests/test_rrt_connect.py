"""service.rrt_connect: the compiled inner loop grows the same trees as the Python loop, on real checkers.

The compiled loop (``service._grow``) and the Python reference (``compiled=False``) are run from the same seed
on a perceived-style scene (a voxel occupancy, decided by the compiled tests alone) and on scenes of a mesh
box (FCL decides states near it: the compiled loop hands those steps back to Python; on the big box a loop that
took a handed-back state as free would grow through it). Same samples, same
verdicts: the same path, node for node. Every returned path is judged again segment by segment.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service import rrt_connect as rc
from service.collision import CollisionChecker
from service.sampler import ExemplarSampler, SamplerSettings
from service.scene import Scene, VoxelOccupancy

from .engine_helpers import BLOCKED_GOAL, BLOCKED_START, blocked_box, robot

STEP = 0.6
RES = 0.02


def _voxel_scene() -> Scene:
    """The blocked scene's box as 2 cm voxels of its volume (what perception gives), and the floor."""
    box = blocked_box((0.16, 0.16, 0.16))
    pts = trimesh.sample.volume_mesh(box.mesh(), 60000)
    vs = 0.02
    centres = np.unique(np.floor(pts / vs).astype(np.int64), axis=0) * vs + vs / 2
    return Scene((VoxelOccupancy(centres, vs),), floor_z=-0.9)


SCENES = {
    "voxels": _voxel_scene,
    "mesh_box": lambda: Scene((blocked_box((0.12, 0.12, 0.12)),)),
    # a box most EXTENDs towards the goal side run into: FCL decides contacts the compiled tests only flag
    "big_mesh_box": lambda: Scene((blocked_box((0.24, 0.24, 0.24)),)),
}


@pytest.fixture(scope="module", params=list(SCENES))
def checker(request):
    scene = SCENES[request.param]()
    c = CollisionChecker(robot(), scene)
    assert c.is_valid(BLOCKED_START) and c.is_valid(BLOCKED_GOAL)
    assert not c.motion_valid(BLOCKED_START, BLOCKED_GOAL, RES)  # the straight line is blocked: trees must grow
    return c


def _sampler(checker, seed: int) -> ExemplarSampler:
    r = checker.robot
    return ExemplarSampler(None, r.joint_limits, checker.is_valid, SamplerSettings(), np.random.default_rng(seed),
                           goal=BLOCKED_GOAL, check_many=checker.check)


def _plan(checker, seed: int, compiled: bool, seeds=None) -> np.ndarray | None:
    return rc.rrt_connect(BLOCKED_START, BLOCKED_GOAL, checker, _sampler(checker, seed), STEP, 20.0, RES,
                          seeds, compiled=compiled)


def _assert_path(checker, path):
    assert path is not None
    np.testing.assert_array_equal(path[0], BLOCKED_START)
    np.testing.assert_array_equal(path[-1], BLOCKED_GOAL)
    assert len(path) >= 3  # not the blocked straight line
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert (steps <= STEP + 1e-9).all()
    for a, b in zip(path[:-1], path[1:]):
        assert checker.motion_valid(a, b, RES)


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_loop_finds_the_python_loops_path(checker, seed):
    compiled = _plan(checker, seed, True)
    python = _plan(checker, seed, False)
    _assert_path(checker, compiled)
    np.testing.assert_array_equal(compiled, python)


def test_seeded_trees_give_the_same_path_too(checker):
    """The learned planner's trees start as exemplar chains: a start tree of two nodes here."""
    mid = BLOCKED_START + np.array([0.0, -0.3, 0.0, 0.2, 0.0, 0.0, 0.0])
    assert checker.motion_valid(BLOCKED_START, mid, RES)
    seeds = ([BLOCKED_START, mid], [BLOCKED_GOAL])
    compiled = _plan(checker, 5, True, seeds)
    _assert_path(checker, compiled)
    np.testing.assert_array_equal(compiled, _plan(checker, 5, False, seeds))


def test_trees_outgrowing_their_arrays_are_grown_and_the_path_is_the_same(checker, monkeypatch):
    monkeypatch.setattr(rc, "_TREE_CAP", 2)  # every few iterations the compiled loop asks for room
    compiled = _plan(checker, 6, True)
    _assert_path(checker, compiled)
    np.testing.assert_array_equal(compiled, _plan(checker, 6, False))


def test_the_compiled_loop_checks_its_motions_without_calling_back_into_python(monkeypatch):
    """On a voxel scene the checker's Python entry is called for the sampler's draws only: the loop's motion
    checks (several states each) never come back to Python; in the Python loop every one of them does."""
    c = CollisionChecker(robot(), _voxel_scene())
    calls = {"n": 0}
    inner = c._check

    def counted(*args, **kwargs):
        calls["n"] += 1
        return inner(*args, **kwargs)

    monkeypatch.setattr(c, "_check", counted)
    results = {}
    for compiled in (True, False):
        calls["n"] = 0
        s0 = c.stats.states
        results[compiled] = (_plan(c, 7, compiled), calls["n"], c.stats.states - s0)
    (path_c, calls_c, states_c), (path_p, calls_p, states_p) = results[True], results[False]
    np.testing.assert_array_equal(path_c, path_p)
    assert states_c > 0 and calls_p > 2 * calls_c  # the Python loop also calls per EXTEND and CONNECT
    assert states_c >= 5 * calls_c


def test_a_checker_that_sends_every_state_to_fcl_runs_the_python_loop():
    c = CollisionChecker(robot(), Scene((blocked_box((0.12, 0.12, 0.12)),)), fast=False)
    assert c.compiled_tests() is None
    _assert_path(c, _plan(c, 8, True))


def test_a_budget_of_nothing_returns_none_without_planning(checker):
    assert rc.rrt_connect(BLOCKED_START, BLOCKED_GOAL, checker, _sampler(checker, 9), STEP, 0.0, RES) is None

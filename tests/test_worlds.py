"""trainer.worlds: seeded random workspaces (human, table, boxes) and start/goal problems."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from service.collision import CollisionChecker
from service.robot import load_robot
from service.scene import Box, translation
from trainer.worlds import (
    FLOOR_Z,
    RIGHT_ARM_REST,
    SHOULDER_XY,
    World,
    WorldError,
    WorldGenerationError,
    random_problems,
    random_world,
    straight_line_report,
)

SEEDS = range(8)


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def worlds(robot):
    return [random_world(s, robot=robot) for s in SEEDS]


@pytest.fixture(scope="module")
def world_with_table(robot):
    return random_world(11, robot=robot, table_probability=1.0, max_boxes=2)


def test_reproducible_from_seed(robot, worlds):
    assert random_world(3, robot=robot) == worlds[3]
    a = random_world(np.random.default_rng(42), robot=robot)
    b = random_world(np.random.default_rng(42), robot=robot)
    assert a == b
    assert random_world(a.seed, robot=robot) == a  # the seed alone rebuilds it
    assert worlds[0] != worlds[1]


def test_human_within_reach_and_on_the_floor(worlds):
    for w in worlds:
        h = w.human
        x, y = h["position"]
        dist = math.hypot(x - SHOULDER_XY[0], y - SHOULDER_XY[1])
        assert 0.55 <= dist <= 1.15 and x > 0.3
        assert 1.5 <= h["height"] <= 1.95
        parts = w.obstacles_named("human")
        names = {ob.name for ob in parts}
        assert {"human_head", "human_torso", "human_neck", "human_left_leg", "human_right_leg",
                "human_left_upper_arm", "human_left_lower_arm", "human_right_upper_arm"} <= names
        pts = np.concatenate([ob.mesh().vertices for ob in parts])
        assert abs(pts[:, 2].min() - FLOOR_Z) < 0.02  # shoes on the floor
        head = next(ob for ob in parts if ob.name == "human_head")
        assert abs(head.pose[2, 3] + head.radius - (FLOOR_Z + h["height"])) < 0.05 * h["height"]
        assert all(0 <= c <= 255 for ob in parts for c in ob.color)


def test_nothing_touches_the_robot_at_rest(robot, worlds, world_with_table):
    # Independent of the generator's FCL-primitive test: mesh vs mesh through trimesh.
    manager = trimesh.collision.CollisionManager()
    manager.add_object("robot", robot.meshes_at(np.asarray(RIGHT_ARM_REST)))
    for w in worlds + [world_with_table]:
        assert not manager.in_collision_single(w.to_scene().to_trimesh()), w.seed


def test_table_and_boxes(world_with_table):
    w = world_with_table
    assert w.human["table"] is not None
    top = w.obstacles_named("table_top")
    assert len(top) == 1
    boxes = w.obstacles_named("box")
    assert len(boxes) == w.human["table"]["boxes"] <= 2
    table_top_z = FLOOR_Z + w.human["table"]["size"][2]
    for b in boxes:  # resting on the top
        assert abs(b.pose[2, 3] - b.size[2] / 2 - table_top_z) < 0.01


def test_round_trip_rebuilds_identical_scene(robot, world_with_table):
    w = world_with_table
    w2 = World.from_dict(json.loads(json.dumps(w.to_dict())))
    assert w2 == w and w2.seed == w.seed and w2.human == w.human
    m1, m2 = w.to_scene().to_trimesh(), w2.to_scene().to_trimesh()
    np.testing.assert_array_equal(m1.vertices, m2.vertices)
    np.testing.assert_array_equal(m1.faces, m2.faces)
    np.testing.assert_array_equal(m1.visual.face_colors, m2.visual.face_colors)
    qs = robot.sample_uniform(np.random.default_rng(0), 16)
    v1 = CollisionChecker(robot, w.to_scene(), fast=False).check(qs)
    v2 = CollisionChecker(robot, w2.to_scene(), fast=False).check(qs)
    np.testing.assert_array_equal(v1, v2)


def test_problems_are_collision_free(robot, world_with_table):
    w = world_with_table
    problems = random_problems(w, robot, np.random.default_rng(1), 4)
    assert len(problems) == 4
    qs = np.array([q for pair in problems for q in pair])
    assert qs.shape == (8, 7)
    for q in qs:
        robot.validate(q)
    assert CollisionChecker(robot, w.to_scene(), fast=False).check(qs).all()
    again = random_problems(w, robot, np.random.default_rng(1), 4)
    np.testing.assert_array_equal(np.array(again), np.array(problems))
    rep = straight_line_report(w, robot, problems)
    assert rep.blocked.shape == rep.blocked_by_world.shape == (4,)
    assert not np.any(rep.blocked_by_world & ~rep.blocked)
    # each verdict is the straight segment's, checked here state by state every 0.02 rad (max-norm)
    exact = CollisionChecker(robot, w.to_scene(), fast=False)
    for (a, b), blocked in zip(problems, rep.blocked):
        n = int(np.ceil(np.abs(b - a).max() / 0.02))
        assert blocked == (not exact.check(a + (b - a) * (np.arange(1, n + 1) / n)[:, None]).all())
    assert rep.fraction_blocked == rep.blocked.sum() / 4


def test_blocked_share_makes_pairs_whose_straight_line_is_blocked(robot, world_with_table):
    """blocked_share=1: every pair's straight segment collides (judged state by state by FCL on the meshes, not by
    the motion check that chose them); 0: exactly the pairs drawn without the option (same rng stream)."""
    w = world_with_table
    exact = CollisionChecker(robot, w.to_scene(), fast=False)
    blocked = random_problems(w, robot, np.random.default_rng(3), 6, blocked_share=1.0)
    assert len(blocked) == 6
    for a, b in blocked:
        assert exact.check(np.array([a, b])).all()  # start and goal free
        n = int(np.ceil(np.abs(b - a).max() / 0.02))
        assert not exact.check(a + (b - a) * (np.arange(1, n + 1) / n)[:, None]).all()
    as_drawn = random_problems(w, robot, np.random.default_rng(3), 6)
    np.testing.assert_array_equal(np.array(random_problems(w, robot, np.random.default_rng(3), 6, blocked_share=0.0)),
                                  np.array(as_drawn))
    again = random_problems(w, robot, np.random.default_rng(3), 6, blocked_share=1.0)
    np.testing.assert_array_equal(np.array(again), np.array(blocked))  # reproducible from the seed
    for bad in (-0.1, 1.5, float("nan"), True, "half"):
        with pytest.raises(WorldError):
            random_problems(w, robot, np.random.default_rng(3), 2, blocked_share=bad)


def test_bad_inputs(robot, worlds):
    with pytest.raises(WorldError):
        random_world("seven", robot=robot)
    with pytest.raises(WorldError):
        random_world(-1, robot=robot)
    with pytest.raises(WorldError):
        random_world(0, robot=robot, table_probability=1.5)
    with pytest.raises(WorldError):
        random_world(0, robot=robot, max_boxes=-1)
    with pytest.raises(WorldError):
        random_problems(worlds[0], robot, np.random.default_rng(0), 0)
    with pytest.raises(WorldError):
        random_problems(worlds[0], robot, 0, 3)
    with pytest.raises(WorldError):
        random_problems("world", robot, np.random.default_rng(0), 3)
    with pytest.raises(WorldError):
        straight_line_report(worlds[0], robot, [], resolution=0.0)
    with pytest.raises(WorldError):
        World.from_dict({"format": 99})
    d = worlds[0].to_dict()
    next(o for o in d["obstacles"] if o["type"] == "Capsule")["radius"] = -1.0
    with pytest.raises(WorldError):
        World.from_dict(d)
    del d["obstacles"]
    with pytest.raises(WorldError):
        World.from_dict(d)


def test_no_free_states_is_a_typed_error(robot):
    # a block around the shoulder mount: every state's upper shoulder is inside it
    walled = World(seed=0, obstacles=(Box(size=(0.5, 0.5, 0.5), pose=translation([0.06, -0.26, 0.25])),))
    with pytest.raises(WorldGenerationError):
        random_problems(walled, robot, np.random.default_rng(0), 2, max_tries=64)


# ----------------------------------------------------------------------------- the whole robot


def test_random_robot_state_draws_the_other_joints(robot, world_with_table):
    from service.robot import LEFT_ARM_REST, LEFT_JOINTS
    from trainer.worlds import left_arm_free, random_robot_state

    rng = np.random.default_rng(0)
    states = [random_robot_state(robot, rng, world_with_table) for _ in range(45)]
    untuck = [np.allclose(s.left, LEFT_ARM_REST) for s in states]
    assert 5 <= sum(untuck) <= 25  # 1/3 expected (15 of 45)
    b = robot.joint_bounds
    for s in states:
        assert all(b[j][0] <= v <= b[j][1] for j, v in zip(LEFT_JOINTS, s.left))
        assert b["head_pan"][0] <= s.head_pan <= b["head_pan"][1]
        assert 0.0 <= s.right_gripper <= b["r_gripper_l_finger_joint"][1]
        assert 0.0 <= s.left_gripper <= b["l_gripper_l_finger_joint"][1]
        assert left_arm_free(robot, s, world_with_table)
    assert len({round(s.head_pan, 6) for s in states}) == len(states)
    with pytest.raises(WorldError):
        random_robot_state(robot, 0)


def test_left_arm_free_sees_the_torso_and_the_world(robot):
    from service.robot import RobotState
    from trainer.worlds import left_arm_free

    untuck = RobotState.default()
    assert left_arm_free(robot, untuck)
    # the left arm folded into the torso: s1 forward-down with the elbow bent back
    rng = np.random.default_rng(1)
    lo = np.array([robot.joint_bounds[j][0] for j in ("left_s0", "left_s1", "left_e0", "left_e1", "left_w0",
                                                       "left_w1", "left_w2")])
    hi = np.array([robot.joint_bounds[j][1] for j in ("left_s0", "left_s1", "left_e0", "left_e1", "left_w0",
                                                       "left_w1", "left_w2")])
    verdicts = [left_arm_free(robot, RobotState(arm=np.zeros(7), left=rng.uniform(lo, hi))) for _ in range(60)]
    assert 0 < sum(verdicts) < 60  # some random left-arm poses hit the robot, most do not
    # an obstacle where the untucked left hand is
    hand = robot.body_poses(untuck)["left_wrist"][:3, 3]
    blocked = World(seed=0, obstacles=(Box(size=(0.2, 0.2, 0.2), pose=translation(hand), name="box"),))
    assert not left_arm_free(robot, untuck, blocked)


def test_full_problems_are_free_for_the_whole_robot_at_their_state(robot, world_with_table):
    from trainer.worlds import random_full_problems

    problems = random_full_problems(world_with_table, robot, np.random.default_rng(2), 6, per_state=3)
    assert len(problems) == 6
    states = [p.state for p, _ in problems]
    checkers = [c for _, c in problems]
    assert checkers[0] is checkers[2] and checkers[2] is not checkers[3]  # 3 problems per state
    assert states[0].same_fixed_joints(states[1]) and not states[0].same_fixed_joints(states[3])
    for p, c in problems:
        np.testing.assert_array_equal(p.state.arm, p.start)
        exact = CollisionChecker(robot, world_with_table.to_scene(), state=p.state, fast=False)
        assert exact.check(np.stack([p.start, p.goal])).all()
        assert c.state.same_fixed_joints(p.state)
    with pytest.raises(WorldError):
        random_full_problems(world_with_table, robot, np.random.default_rng(2), 2, per_state=0)


def test_a_state_that_leaves_the_right_arm_no_room_is_replaced(robot, world_with_table, monkeypatch):
    import trainer.worlds as W

    calls = []
    real = W.random_problems

    def flaky(*a, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise WorldGenerationError("only 0 of 4 collision-free states")
        return real(*a, **kw)

    monkeypatch.setattr(W, "random_problems", flaky)
    problems = W.random_full_problems(world_with_table, robot, np.random.default_rng(4), 2, per_state=2)
    assert len(problems) == 2 and len(calls) == 2
    monkeypatch.setattr(W, "random_problems", lambda *a, **kw: (_ for _ in ()).throw(WorldGenerationError("none")))
    with pytest.raises(WorldGenerationError):
        W.random_full_problems(world_with_table, robot, np.random.default_rng(4), 2, per_state=2)

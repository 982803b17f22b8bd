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
    assert 0.0 <= rep.fraction_blocked <= 1.0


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

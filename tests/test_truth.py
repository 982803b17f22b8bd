"""benchmarks.truth: the independent ground truth (yourdfpy + raw visual meshes + FCL); e2e_safety's judge; hard_worlds.

Real FCL, real meshes. Obstacles are built from the truth robot's own FK at the
untuck pose, so each test knows where the fingers are without the service's model.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from benchmarks import truth
from benchmarks.truth import (FULL_JOINTS, LEFT_UNTUCK, RIGHT_ARM_JOINTS, RIGHT_UNTUCK, JointStateError, TruthChecker,
                              TruthRobot, full_state, other_joints)

ROOT = Path(__file__).resolve().parents[1]
FINGERS = {"r_gripper_l_finger", "r_gripper_r_finger", "r_gripper_l_finger_tip", "r_gripper_r_finger_tip"}
TIPS = ("r_gripper_l_finger_tip", "r_gripper_r_finger_tip")
# Found by test_left_arm_pose_changes_the_self_verdict's search (seed 11, draw 58): at this right-arm
# state the wrist and forearm run into the left gripper's finger when the left arm is at untuck,
# and nothing is touched when the left arm is at zero (straight out).
LEFT_DEPENDENT = (0.7112, 0.8429, 2.1214, 0.9838, -0.7802, 1.8259, -0.6447)


@pytest.fixture(scope="module")
def robot() -> TruthRobot:
    return TruthRobot.load()


@pytest.fixture(scope="module")
def empty(robot) -> TruthChecker:
    return TruthChecker(robot, [], floor_z=truth.FLOOR_Z)


@pytest.fixture(scope="module")
def untuck_meshes(robot) -> dict[str, trimesh.Trimesh]:
    return robot.link_meshes(full_state())


def _box(centre, extents) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def _tip_low(meshes) -> np.ndarray:
    """The lowest fingertip vertex (base frame)."""
    v = np.concatenate([meshes[t].vertices for t in TIPS])
    return v[np.argmin(v[:, 2])]


# ----------------------------------------------------------------------------- independence


def test_truth_imports_nothing_from_service():
    tree = ast.parse((ROOT / "benchmarks" / "truth.py").read_text())
    modules = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            modules.add("." * node.level + (node.module or ""))
    assert modules, "no imports parsed"
    assert not [m for m in modules if m.split(".")[0] in ("service", "trainer") or m.startswith(".")], modules
    code = ("import sys, benchmarks.truth as t; t.TruthRobot.load(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('service', 'trainer')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


# ----------------------------------------------------------------------------- robot model


def test_robot_has_every_visual_link_and_19_joints(robot):
    assert set(robot.joint_names) == set(FULL_JOINTS) and len(FULL_JOINTS) == 19
    assert FINGERS <= set(robot.right_arm_links)
    assert {"torso", "pedestal", "head", "screen", "left_wrist", "l_gripper_l_finger_tip"} <= set(robot.link_names)
    assert sum(len(robot.visual[n].faces) for n in robot.right_arm_links) > 130_000  # raw, not decimated
    assert robot.group_of["right_gripper_base_link"] == "right_wrist"
    assert robot.group_of["r_gripper_l_finger_tip"] == "r_gripper_l_finger"
    assert robot.ignored("right_wrist", "r_gripper_l_finger")  # parent / child groups
    assert not robot.ignored("r_gripper_l_finger", "r_gripper_r_finger")  # siblings are checked
    assert not robot.ignored("right_upper_forearm", "right_wrist")  # grandparent is checked


def test_batch_fk_equals_yourdfpy_fk(robot):
    rng = np.random.default_rng(3)
    states = [robot.sample(rng) for _ in range(8)]
    for s in states:
        ref = robot.link_transforms(s)
        got = robot.batch_transforms(np.array([[s[n] for n in RIGHT_ARM_JOINTS]]), other_joints(s))
        for link, pose in ref.items():
            np.testing.assert_allclose(got[link][0], pose, atol=1e-9, err_msg=link)
    # many arm states at once, other joints fixed
    arm = np.array([[s[n] for n in RIGHT_ARM_JOINTS] for s in states])
    got = robot.batch_transforms(arm, other_joints(states[0]))
    ref = robot.link_transforms(robot.with_arm(states[0], arm[5]))
    np.testing.assert_allclose(got["r_gripper_r_finger_tip"][5], ref["r_gripper_r_finger_tip"], atol=1e-9)


def test_finger_joints_move_the_fingers(robot):
    closed = robot.link_transforms(full_state(right_gripper=0.0))
    opened = robot.link_transforms(full_state(right_gripper=truth.FINGER_MAX))
    moved = {n for n in closed if not np.allclose(closed[n], opened[n])}
    assert moved == FINGERS


def test_full_state_validation(robot):
    s = full_state()
    assert robot.full_state(s) == s
    partial = {k: v for k, v in s.items() if k != "r_gripper_r_finger_joint"}
    assert robot.full_state(partial)["r_gripper_r_finger_joint"] == -s["r_gripper_l_finger_joint"]
    with pytest.raises(JointStateError, match="missing"):
        robot.full_state({k: v for k, v in s.items() if k != "head_pan"})
    with pytest.raises(JointStateError, match="unknown"):
        robot.full_state({**s, "right_gripper": 0.0})
    with pytest.raises(JointStateError, match="outside"):
        robot.full_state({**s, "right_e1": -0.2})
    with pytest.raises(JointStateError, match="mimics"):
        robot.full_state({**s, "r_gripper_r_finger_joint": -0.001, "r_gripper_l_finger_joint": 0.01})
    with pytest.raises(JointStateError):
        TruthChecker(robot, []).path_collisions(np.zeros((3, 6)), other_joints(s))


# ----------------------------------------------------------------------------- verdicts


def test_empty_world_untuck_is_free(robot, empty):
    s = full_state(right=RIGHT_UNTUCK, left=LEFT_UNTUCK)
    assert empty.state_collisions(s) == []
    assert empty.state_collisions(s, whole_robot=True) == []
    # and the same checker does see a self-collision: the right wrist in the left gripper
    assert any(c.kind == "self" for c in empty.state_collisions(full_state(right=LEFT_DEPENDENT)))


def test_fingers_pushed_through_a_table_top_collide(robot, untuck_meshes):
    low = _tip_low(untuck_meshes)
    base_low = untuck_meshes["right_gripper_base_link"].vertices[:, 2].min()
    top = low[2] + 0.03  # 3 cm of finger inside the top
    assert top < base_low - 0.01, "the table must reach the fingers only"
    table = _box([low[0], low[1], top - 0.02], [0.6, 0.6, 0.04])
    hits = TruthChecker(robot, [table], names=["table_top"]).state_collisions(full_state())
    assert hits and all(c.kind == "world" and c.other == "table_top" for c in hits)
    assert {c.link for c in hits} <= FINGERS
    lowered = _box([low[0], low[1], low[2] - 0.01 - 0.02], [0.6, 0.6, 0.04])  # top 1 cm under the tips
    assert TruthChecker(robot, [lowered]).state_collisions(full_state()) == []


def test_only_the_fingertips_touching_a_thin_box_is_a_collision(robot, untuck_meshes):
    low = _tip_low(untuck_meshes)
    thin = _box([low[0], low[1], low[2] + 0.002 - 0.002], [0.2, 0.2, 0.004])  # top 2 mm above the lowest tip point
    hits = TruthChecker(robot, [thin]).state_collisions(full_state())
    assert hits and {c.link for c in hits} <= set(TIPS)
    below = _box([low[0], low[1], low[2] - 0.001 - 0.002], [0.2, 0.2, 0.004])  # top 1 mm below
    assert TruthChecker(robot, [below]).state_collisions(full_state()) == []


def test_left_arm_pose_changes_the_self_verdict(robot, empty):
    lo = np.array([robot.limits[n][0] for n in RIGHT_ARM_JOINTS])
    hi = np.array([robot.limits[n][1] for n in RIGHT_ARM_JOINTS])
    rng = np.random.default_rng(11)
    found = None
    for k in range(400):
        q = rng.uniform(lo, hi)
        at_untuck = empty.state_collisions(full_state(right=q, left=LEFT_UNTUCK))
        at_zero = empty.state_collisions(full_state(right=q, left=(0.0,) * 7))
        if bool(at_untuck) != bool(at_zero):
            found = (k, q)
            break
    assert found is not None
    assert found[0] == 58
    np.testing.assert_allclose(found[1], LEFT_DEPENDENT, atol=5e-5)
    at_untuck = empty.state_collisions(full_state(right=LEFT_DEPENDENT, left=LEFT_UNTUCK))
    at_zero = empty.state_collisions(full_state(right=LEFT_DEPENDENT, left=(0.0,) * 7))
    assert at_zero == []
    assert at_untuck and all(c.kind == "self" and c.other.startswith("l_gripper") for c in at_untuck)


def test_path_check_interpolates_between_free_waypoints(robot, untuck_meshes):
    a = np.array(RIGHT_UNTUCK)
    b = a.copy()
    b[0] -= 0.3  # swing the shoulder: the gripper sweeps sideways
    tips_a = np.concatenate([untuck_meshes[t].vertices for t in TIPS])
    mb = robot.link_meshes(robot.with_arm(full_state(), b))
    tips_b = np.concatenate([mb[t].vertices for t in TIPS])
    mid = (tips_a.mean(0) + tips_b.mean(0)) / 2
    step = tips_b.mean(0) - tips_a.mean(0)
    yaw = np.arctan2(step[1], step[0])
    wall = trimesh.creation.box(extents=[0.01, 0.12, 0.04])  # thin across the sweep, at the tips' height only
    wall.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
    wall.apply_translation([mid[0], mid[1], tips_a[:, 2].min() + 0.02])
    checker = TruthChecker(robot, [wall], names=["wall"])
    other = other_joints(full_state())
    assert checker.state_collisions(robot.with_arm(full_state(), a)) == []
    assert checker.state_collisions(robot.with_arm(full_state(), b)) == []
    hit = checker.path_collisions(np.stack([a, b]), other)
    assert hit is not None and hit.segment == 0 and 0.0 < hit.fraction < 1.0
    assert set(hit.links) <= FINGERS and all(c.other == "wall" for c in hit.contacts)
    assert checker.path_collisions(np.stack([a, b]), other, resolution=1.0) is None  # endpoints only


def test_truth_agrees_with_exact_point_to_mesh_distance(robot):
    """Spheres 3 mm inside or outside an arm surface: FCL's verdict equals trimesh's exact closest-point test."""
    rng = np.random.default_rng(5)
    state = full_state()
    meshes = robot.link_meshes(state)
    arm = [meshes[n] for n in robot.right_arm_links]
    r = 0.03
    verdicts = {True: 0, False: 0}
    for link in ("right_upper_forearm", "right_lower_elbow", "right_wrist", "r_gripper_l_finger_tip"):
        pts, faces = trimesh.sample.sample_surface(meshes[link], 3, seed=int(rng.integers(1 << 30)))
        normals = meshes[link].face_normals[faces]
        for p, n in zip(pts, normals):
            for delta in (0.003, -0.003):
                c = p + n * (r + delta)
                near = [m for m in arm if np.all(m.bounds[0] - r - 0.01 <= c) and np.all(c <= m.bounds[1] + r + 0.01)]
                exact = min(float(trimesh.proximity.closest_point(m, [c])[1][0]) for m in near)
                if abs(exact - r) < 0.001:
                    continue  # too close to call within the sphere's tessellation
                sphere = trimesh.creation.icosphere(subdivisions=4, radius=r)
                sphere.apply_translation(c)
                got = any(h.kind == "world" for h in TruthChecker(robot, [sphere]).state_collisions(state))
                assert got == (exact < r), (link, delta, exact)
                verdicts[got] += 1
    assert verdicts[True] >= 4 and verdicts[False] >= 4, verdicts


def test_world_meshes_follow_the_primitives():
    from service.scene import Box, Capsule, Sphere

    pose = np.eye(4)
    pose[:3, 3] = [0.7, -0.4, 0.1]
    obstacles = [Box(size=(0.2, 0.3, 0.4), pose=pose, name="crate"), Sphere(radius=0.1, pose=pose, name="head"),
                 Capsule(radius=0.05, length=0.3, pose=pose, name="arm")]
    meshes, names = truth.world_meshes(obstacles)
    assert names == ["crate", "head", "arm"]
    assert meshes[0].volume == pytest.approx(0.024, rel=1e-9)
    assert meshes[1].volume == pytest.approx(4 / 3 * np.pi * 0.1 ** 3, rel=0.005)
    assert meshes[2].volume == pytest.approx(np.pi * 0.05 ** 2 * (0.3 + 4 / 3 * 0.05), rel=0.005)
    np.testing.assert_allclose(meshes[1].vertices.mean(0), [0.7, -0.4, 0.1], atol=1e-6)
    with pytest.raises(truth.WorldMeshError):
        truth.primitive_mesh(object())


# ----------------------------------------------------------------------------- e2e judging


def test_e2e_judge_flags_a_claimed_path_through_the_table(robot, untuck_meshes):
    from ganplan_client.models import PlanResponse

    from benchmarks import e2e_safety

    low = _tip_low(untuck_meshes)
    table = _box([low[0], low[1], low[2] - 0.005 - 0.02], [0.6, 0.6, 0.04])  # 5 mm under the tips at untuck
    checker = TruthChecker(robot, [table], names=["table_top"])

    goal_arm = np.array(RIGHT_UNTUCK) + [0, 0.15, 0, 0, 0, 0, 0]  # shoulder down: the tips sink

    class Problem:  # the fields judge() reads
        start = full_state()
        goal = full_state(right=goal_arm)
        start_arm = np.array(RIGHT_UNTUCK)
        other = other_joints(full_state())

    Problem.goal_arm = goal_arm

    assert checker.state_collisions(Problem.goal)  # so this "plan" cannot be free
    ok = PlanResponse.model_validate({
        "error_code": {"val": 1, "name": "SUCCESS"},
        "trajectory": {"joint_names": list(RIGHT_ARM_JOINTS),
                       "points": [{"positions": list(Problem.start_arm)}, {"positions": list(Problem.goal_arm)}]}})
    row = e2e_safety.judge(Problem, checker, 200, ok, 0.005)
    assert row["outcome"] == "claimed_colliding" and set(row["links"]) <= FINGERS and row["others"] == ["table_top"]
    refused = PlanResponse.model_validate({"error_code": {"val": -10, "name": "START_STATE_IN_COLLISION"}})
    assert e2e_safety.judge(Problem, checker, 200, refused, 0.005)["outcome"] == "false_refusal"
    assert e2e_safety.judge(Problem, checker, 422, {"detail": "bad"}, 0.005)["code"] == "HTTP 422"


# ----------------------------------------------------------------------------- hard worlds


def test_hard_problems_are_reproducible_free_in_truth_and_hard(robot):
    from benchmarks.hard_worlds import SEED_TAG, assignment, hard_problem

    assert {assignment(i)[1] for i in range(4)} == {"training", "jittered", "side", "above"}
    near = hard_problem(0, 0, robot, render=False)
    table = hard_problem(0, 3, robot, render=False)
    again = hard_problem(0, 3, robot, render=False)
    assert (near.kind, table.kind) == ("near_person", "table_under_gripper")
    assert table.start == again.start and table.goal == again.goal and table.names == again.names
    assert hard_problem(1, 3, robot, render=False).start != table.start  # another stream
    assert SEED_TAG not in (0, 1)
    for p in (near, table):
        assert set(p.start) == set(FULL_JOINTS) and other_joints(p.start) == other_joints(p.goal)
        checker = TruthChecker(robot, list(p.meshes), names=p.names)
        assert checker.state_collisions(p.start, whole_robot=True) == []
        assert checker.state_collisions(p.goal, whole_robot=True) == []
    d, _, part = TruthChecker(robot, list(near.meshes), names=near.names).clearance(near.start)
    assert 0.02 <= d <= 0.15 and part.startswith("human")
    tips = robot.link_meshes(table.start)
    low = min(tips[t].vertices[:, 2].min() for t in TIPS)
    top = table.meshes[table.names.index("table_top")].vertices[:, 2].max()
    assert 0.01 - 1e-6 <= low - top <= 0.08 + 1e-6

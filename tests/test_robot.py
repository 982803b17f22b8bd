"""service.robot: Baxter's right arm as data -- FK against an independent FK, limits, state validation."""

from __future__ import annotations

import numpy as np
import pytest
import yourdfpy

from service.robot import ARM_JOINTS, ROBOT_DIR, InvalidRobotState, JointLimitError, load_robot

# Rethink Robotics' baxter_description (baxter_common) limits for the right arm.
BAXTER_LIMITS = {
    "right_s0": (-1.70167993878, 1.70167993878),
    "right_s1": (-2.147, 1.047),
    "right_e0": (-3.05417993878, 3.05417993878),
    "right_e1": (-0.05, 2.618),
    "right_w0": (-3.059, 3.059),
    "right_w1": (-1.57079632679, 2.094),
    "right_w2": (-3.059, 3.059),
}
BAXTER_VELOCITY = {"right_s0": 1.5, "right_s1": 1.5, "right_e0": 1.5, "right_e1": 1.5,
                   "right_w0": 4.0, "right_w1": 4.0, "right_w2": 4.0}


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def urdf():
    return yourdfpy.URDF.load(
        str(ROBOT_DIR / "baxter.urdf"), load_meshes=False, build_collision_scene_graph=False,
        load_collision_meshes=False,
    )


def test_fk_matches_yourdfpy_at_random_states(robot, urdf):
    rng = np.random.default_rng(1234)
    qs = robot.sample_uniform(rng, 50)
    ours = robot.fk(qs)  # batched
    worst = 0.0
    for q, poses in zip(qs, ours):
        urdf.update_cfg(dict(zip(robot.joint_names, q)))
        for i, link in enumerate(robot.link_names):
            ref = urdf.get_transform(frame_to=link, frame_from=urdf.base_link)
            worst = max(worst, float(np.abs(ref - poses[i]).max()))
    assert worst < 1e-9, worst


def test_fk_link_names_are_the_arm_joints_children(robot, urdf):
    children = [urdf.joint_map[j].child for j in ARM_JOINTS]
    assert list(robot.link_names) == children
    assert robot.joint_names == ARM_JOINTS


@pytest.mark.parametrize("shape", [(7,), (3, 7), (2, 3, 7)])
def test_fk_batched_shapes(robot, shape):
    rng = np.random.default_rng(7)
    q = rng.uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], size=shape)
    out = robot.fk(q)
    assert out.shape == shape[:-1] + (7, 4, 4)
    flat = q.reshape(-1, 7)
    flat_out = out.reshape(-1, 7, 4, 4)
    for k in range(len(flat)):  # every batch element equals the single-state FK
        np.testing.assert_allclose(flat_out[k], robot.fk(flat[k]), atol=1e-12)
    # rigid transforms
    r = flat_out[..., :3, :3]
    np.testing.assert_allclose(np.einsum("...ji,...jk->...ik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(flat_out[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], flat_out[..., 3, :].shape))


@pytest.mark.parametrize("shape", [(6,), (8,), (3, 6), (7, 1)])
def test_fk_wrong_shape_raises(robot, shape):
    with pytest.raises(InvalidRobotState):
        robot.fk(np.zeros(shape))


def test_joint_and_velocity_limits_are_baxters(robot):
    np.testing.assert_allclose(robot.joint_limits, [BAXTER_LIMITS[j] for j in ARM_JOINTS], atol=1e-8)
    np.testing.assert_allclose(robot.velocity_limits, [BAXTER_VELOCITY[j] for j in ARM_JOINTS])
    assert robot.dof == 7


def test_sample_uniform_stays_within_limits(robot):
    qs = robot.sample_uniform(np.random.default_rng(0), 5000)
    assert qs.shape == (5000, 7)
    assert np.all(qs >= robot.joint_limits[:, 0]) and np.all(qs <= robot.joint_limits[:, 1])
    # and it spans them (not a constant or a sub-box)
    span = (qs.max(0) - qs.min(0)) / (robot.joint_limits[:, 1] - robot.joint_limits[:, 0])
    assert np.all(span > 0.95)


def test_allowed_collisions_never_disable_the_arm_against_torso_head_or_left_arm(robot):
    from service.robot import ARM_BODIES, WORLD_BODIES

    # Only the upper shoulder, bolted to the torso (through the arm mount), is exempt from the torso.
    exempt = {(a, b) for a in ARM_BODIES for b in WORLD_BODIES if robot.allowed(a, b)}
    assert exempt == {("right_upper_shoulder", "torso")}
    # adjacent bodies are allowed; the wrist and the fingers are checked against the shoulder bodies
    for a, b in zip(ARM_BODIES[:6], ARM_BODIES[1:7]):
        assert robot.allowed(a, b)
    assert robot.allowed("right_wrist", "r_gripper_l_finger") and robot.allowed("right_wrist", "r_gripper_r_finger")
    for far in ("right_upper_shoulder", "right_lower_shoulder", "right_upper_elbow"):
        for b in ("right_wrist", "r_gripper_l_finger", "r_gripper_r_finger"):
            assert not robot.allowed(far, b), (far, b)


def test_collision_bodies_are_the_raw_visual_meshes_with_fingers(robot):
    import json

    meta = json.loads((ROBOT_DIR / "collision_meshes.json").read_text())
    for name, body in meta["bodies"].items():
        assert body["pad_m"] == 0.0 and body["max_outside_m"] == 0.0, name
    # the fingers are bodies of their own, with an envelope for an unknown opening
    for f in ("r_gripper_l_finger", "r_gripper_r_finger"):
        assert len(robot.body_meshes[f].faces) > 1000
        env = robot.body_meshes[f + "@envelope"]
        assert env.bounds[1][1] - env.bounds[0][1] > robot.body_meshes[f].extents[1] + 0.015  # 2 cm of travel


# ----------------------------------------------------------------------------- validate

GOOD = np.array([0.1, -0.5, 0.2, 1.0, -0.3, 0.8, 0.4])


def test_validate_returns_float_vector(robot):
    out = robot.validate(list(GOOD))
    assert out.dtype == np.float64 and out.shape == (7,)
    np.testing.assert_array_equal(out, GOOD)


def test_validate_accepts_the_limits_themselves(robot):
    robot.validate(robot.joint_limits[:, 0])
    robot.validate(robot.joint_limits[:, 1])


@pytest.mark.parametrize(
    "q",
    [
        np.zeros(6),
        np.zeros(8),
        np.zeros((1, 7)),
        np.zeros((7, 1)),
        [],
        "abcdefg",
        [0.0, 0.0, None, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, "x", 0.0, 0.0, 0.0, 0.0],
    ],
    ids=["len6", "len8", "2d-row", "2d-col", "empty", "string", "None", "str-element"],
)
def test_validate_malformed_raises_invalid_robot_state(robot, q):
    with pytest.raises(InvalidRobotState) as info:
        robot.validate(q)
    assert not isinstance(info.value, JointLimitError)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_validate_non_finite_raises(robot, bad):
    q = GOOD.copy()
    q[3] = bad
    with pytest.raises(InvalidRobotState, match="finite") as info:
        robot.validate(q)
    assert not isinstance(info.value, JointLimitError)


@pytest.mark.parametrize("joint", range(7))
@pytest.mark.parametrize("side", [0, 1])
def test_validate_outside_limits_raises_joint_limit_error(robot, joint, side):
    q = GOOD.copy()
    lo, hi = robot.joint_limits[joint]
    q[joint] = lo - 0.01 if side == 0 else hi + 0.01
    with pytest.raises(JointLimitError, match=ARM_JOINTS[joint]):
        robot.validate(q, what="goal state")


def test_validate_reorders_by_names(robot):
    perm = np.random.default_rng(3).permutation(7)
    names = [ARM_JOINTS[i] for i in perm]
    out = robot.validate(GOOD[perm], names=names)
    np.testing.assert_array_equal(out, GOOD)
    # names in the canonical order leave the vector alone
    np.testing.assert_array_equal(robot.validate(GOOD, names=list(ARM_JOINTS)), GOOD)


def test_validate_limits_apply_after_reordering(robot):
    # right_e1's lower limit is -0.05: -0.5 is fine for right_s1 but not for right_e1
    names = list(ARM_JOINTS)
    names[1], names[3] = names[3], names[1]  # position 1 is now right_e1
    q = GOOD.copy()
    q[1], q[3] = -0.5, 1.0  # right_e1 = -0.5 (bad)
    with pytest.raises(JointLimitError, match="right_e1"):
        robot.validate(q, names=names)
    q[1], q[3] = 1.0, -0.5  # right_e1 = 1.0, right_s1 = -0.5 (both fine)
    out = robot.validate(q, names=names)
    assert out[3] == 1.0 and out[1] == -0.5


@pytest.mark.parametrize(
    "names",
    [
        ["left_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2"],  # unknown
        ["right_s0", "right_s0", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2"],  # duplicate
        list(ARM_JOINTS[:6]),  # too few
        list(ARM_JOINTS) + ["right_w3"],  # too many
    ],
    ids=["unknown", "duplicate", "too-few", "too-many"],
)
def test_validate_bad_names_raise(robot, names):
    with pytest.raises(InvalidRobotState) as info:
        robot.validate(GOOD, names=names)
    assert not isinstance(info.value, JointLimitError)


def test_load_robot_is_cached_and_immutable(robot):
    assert load_robot() is robot
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        robot.joint_names = ("a",) * 7  # frozen dataclass


# ----------------------------------------------------------------------------- full joint state

ALL = ("right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2",
       "left_s0", "left_s1", "left_e0", "left_e1", "left_w0", "left_w1", "left_w2", "head_pan",
       "r_gripper_l_finger_joint", "r_gripper_r_finger_joint", "l_gripper_l_finger_joint", "l_gripper_r_finger_joint")


def test_parse_state_takes_a_full_joint_states_message_in_any_order(robot):
    urdf = yourdfpy.URDF.load(str(ROBOT_DIR / "baxter.urdf"), load_meshes=False, build_collision_scene_graph=False,
                              load_collision_meshes=False)
    movable = [j.name for j in urdf.robot.joints if j.type in ("revolute", "prismatic", "continuous")]
    assert sorted(movable) == sorted(ALL)  # all 19 movable joints of the URDF
    values = dict(zip(ALL, [0.1, -0.5, 0.2, 1.0, -0.3, 0.8, 0.4, 0.3, -0.2, -1.0, 1.5, 0.6, 1.0, -0.4, 0.25,
                            0.01, -0.01, 0.005, -0.005]))
    names = list(reversed(ALL))
    state = robot.parse_state(names, [values[n] for n in names])
    np.testing.assert_array_equal(state.arm, [values[n] for n in ALL[:7]])
    np.testing.assert_array_equal(state.left, [values[n] for n in ALL[7:14]])
    assert state.head_pan == 0.25 and state.right_gripper == 0.01 and state.left_gripper == 0.005


def test_parse_state_defaults_and_errors(robot):
    from service.robot import LEFT_ARM_REST

    s = robot.parse_state(list(ARM_JOINTS), GOOD)
    np.testing.assert_array_equal(s.left, LEFT_ARM_REST)
    assert s.head_pan == 0.0 and s.right_gripper is None and s.left_gripper is None
    with pytest.raises(InvalidRobotState, match="unknown joint"):
        robot.parse_state(list(ARM_JOINTS) + ["right_w3"], list(GOOD) + [0.0])
    with pytest.raises(InvalidRobotState, match="required"):
        robot.parse_state(list(ARM_JOINTS[:6]) + ["head_pan"], list(GOOD[:6]) + [0.0])
    with pytest.raises(JointLimitError, match="head_pan"):
        robot.parse_state(list(ARM_JOINTS) + ["head_pan"], list(GOOD) + [9.0])
    with pytest.raises(JointLimitError, match="r_gripper_l_finger_joint"):
        robot.parse_state(list(ARM_JOINTS) + ["r_gripper_l_finger_joint"], list(GOOD) + [0.05])
    with pytest.raises(InvalidRobotState, match="mimic"):
        robot.parse_state(list(ARM_JOINTS) + list(ALL[15:17]), list(GOOD) + [0.01, -0.002])
    # the mimic finger alone gives the opening
    assert robot.parse_state(list(ARM_JOINTS) + ["r_gripper_r_finger_joint"], list(GOOD) + [-0.012]).right_gripper == 0.012


def test_body_poses_match_yourdfpy_at_a_full_state(robot):
    from service.robot import RobotState

    urdf = yourdfpy.URDF.load(str(ROBOT_DIR / "baxter.urdf"), load_meshes=False, build_collision_scene_graph=False,
                              load_collision_meshes=False)
    state = RobotState(arm=GOOD, left=np.array([0.3, -0.2, -1.0, 1.5, 0.6, 1.0, -0.4]), head_pan=0.3,
                       right_gripper=0.015, left_gripper=0.004)
    urdf.update_cfg(state.joint_dict())
    for name, pose in robot.body_poses(state).items():
        ref = urdf.get_transform(frame_to=name, frame_from=urdf.base_link)
        np.testing.assert_allclose(pose, ref, atol=1e-9, err_msg=name)

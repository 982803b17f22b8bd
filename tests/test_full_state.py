"""The whole robot in collision checking: fingers, left arm, head and the full JointState request (issue 9).

Real FCL, real OMPL, real ONNX Runtime. The verdicts are cross-checked with
plain pairwise fcl.collide on the posed meshes (engine_helpers.direct_robot_hits).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.collision import CollisionChecker
from service.robot import ALL_JOINTS, ARM_JOINTS, LEFT_ARM_REST, InvalidRobotState, RobotState
from service.scene import Box, Scene, translation

from .engine_helpers import direct_robot_hits, empty_checker, robot


def _gripper_down_state(rng) -> tuple[np.ndarray, RobotState]:
    """A free right-arm state with the gripper pointing straight down, fingers open."""
    r = robot()
    empty = empty_checker()
    for _ in range(50):
        qs = r.sample_uniform(rng, 4000)
        poses = r.fk(qs)
        down = poses[:, 6, :3, 2] @ np.array([0.0, 0.0, -1.0])
        cand = qs[(down > 0.97) & (poses[:, 6, 2, 3] > -0.2)]
        cand = cand[empty.check(cand)] if len(cand) else cand
        if len(cand):
            return cand[0], RobotState(arm=cand[0], right_gripper=0.02)
    raise AssertionError("no gripper-down state found")


def _lowest(mesh: trimesh.Trimesh) -> float:
    return float(mesh.vertices[:, 2].min())


def test_fingers_through_a_table_top_are_in_collision():
    r = robot()
    q, state = _gripper_down_state(np.random.default_rng(3))
    meshes = r.body_meshes_at(state)
    finger_z = min(_lowest(meshes["r_gripper_l_finger"]), _lowest(meshes["r_gripper_r_finger"]))
    rest_z = min(_lowest(meshes[b]) for b in r.link_names)
    assert rest_z - finger_z > 0.05, "the fingers hang at least 5 cm below every other arm body"
    centre = 0.5 * (meshes["r_gripper_l_finger"].centroid + meshes["r_gripper_r_finger"].centroid)
    top = finger_z + 0.03  # 3 cm of finger inside the table, every other body above it
    table = Box((0.6, 0.6, 0.02), translation([centre[0], centre[1], top - 0.01]))
    checker = CollisionChecker(r, Scene((table,)), state=state)
    assert not checker.is_valid(q)
    assert not CollisionChecker(r, Scene((table,)), state=state, fast=False).is_valid(q)
    # the same table 2 cm below the fingertips is free
    lower = Box((0.6, 0.6, 0.02), translation([centre[0], centre[1], finger_z - 0.03]))
    assert CollisionChecker(r, Scene((lower,)), state=state).is_valid(q)


def test_unknown_gripper_opening_is_the_envelope():
    """A box between the closed fingers' and the open fingers' reach: free closed, in collision open and unknown."""
    r = robot()
    q, _ = _gripper_down_state(np.random.default_rng(5))
    closed = RobotState(arm=q, right_gripper=0.0)
    opened = RobotState(arm=q, right_gripper=0.020833)
    m_closed = r.body_meshes_at(closed)["r_gripper_l_finger"]
    m_open = r.body_meshes_at(opened)["r_gripper_l_finger"]
    # a small cube where the open finger is and the closed one is not
    free_of_closed = trimesh.proximity.signed_distance(m_closed, m_open.vertices) < -0.008
    assert free_of_closed.any()
    spot = m_open.vertices[free_of_closed][0]
    cube = Box((0.004, 0.004, 0.004), translation(spot))
    scene = Scene((cube,))
    assert CollisionChecker(r, scene, state=closed).is_valid(q)
    assert not CollisionChecker(r, scene, state=opened).is_valid(q)
    assert not CollisionChecker(r, scene, state=RobotState(arm=q)).is_valid(q)  # envelope


def test_a_worker_keeps_a_bounded_number_of_arm_parts():
    """Every request's measured gripper opening is its own (~16 MB of the arm's packed triangles each): a
    worker that saw many keeps only a few of them, and a checker still answers for its own opening."""
    import gc
    import weakref

    from service import collision

    r = robot()
    q, _ = _gripper_down_state(np.random.default_rng(5))
    scene = Scene((Box((0.2, 0.2, 0.2), translation([0.9, -0.9, 0.3])),))
    parts = []
    for k in range(3 * collision._ARM_PARTS):
        state = RobotState(arm=q, right_gripper=0.001 + 0.0013 * k, head_pan=0.01 * k)
        assert CollisionChecker(r, scene, state=state).is_valid(q)
        parts.append(weakref.ref(collision._arm_part(r, state.right_gripper, True)))  # the one it used
    gc.collect()
    assert sum(p() is not None for p in parts) <= collision._ARM_PARTS


def test_left_arm_at_zero_and_at_untuck_give_different_verdicts():
    r = robot()
    at_rest = RobotState(arm=np.zeros(7))
    at_zero = RobotState(arm=np.zeros(7), left=np.zeros(7))
    c_rest = CollisionChecker(r, state=at_rest)
    c_zero = CollisionChecker(r, state=at_zero)
    qs = r.sample_uniform(np.random.default_rng(17), 4000)
    v_rest, v_zero = c_rest.check(qs), c_zero.check(qs)
    only_zero_hits = qs[v_rest & ~v_zero]
    only_rest_hits = qs[~v_rest & v_zero]
    assert len(only_zero_hits) > 0 and len(only_rest_hits) > 0
    for q in only_zero_hits[:3]:
        hits = direct_robot_hits(q, at_zero)
        assert hits and all(other.startswith(("left_", "l_gripper")) for _, other in hits), hits
        assert direct_robot_hits(q, at_rest) == []
    for q in only_rest_hits[:3]:
        assert any(other.startswith(("left_", "l_gripper")) for _, other in direct_robot_hits(q, at_rest))


def test_head_pan_moves_the_head_body():
    r = robot()
    a = r.body_poses(RobotState(arm=np.zeros(7), head_pan=0.0))["head"]
    b = r.body_poses(RobotState(arm=np.zeros(7), head_pan=1.0))["head"]
    np.testing.assert_allclose(a[:3, 3], b[:3, 3], atol=1e-12)  # it turns in place
    assert np.degrees(np.arccos((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2)) == pytest.approx(57.2958, abs=1e-3)


# ----------------------------------------------------------------------------- through the pipeline


def _full_state(arm, left=LEFT_ARM_REST, head=0.1, r_grip=0.01, l_grip=0.02) -> dict:
    values = dict(zip(ARM_JOINTS, arm))
    values.update(zip([j.replace("right_", "left_") for j in ARM_JOINTS], left))
    values.update({"head_pan": head, "r_gripper_l_finger_joint": r_grip, "r_gripper_r_finger_joint": -r_grip,
                   "l_gripper_l_finger_joint": l_grip, "l_gripper_r_finger_joint": -l_grip})
    names = list(reversed(ALL_JOINTS))  # any order
    return {"name": names, "position": [float(values[n]) for n in names]}


def test_parse_states_goal_extras_must_equal_the_start():
    from ganplan_client import models as wire

    from service.pipeline import parse_states

    from .conftest import GOAL, START

    r = robot()
    start = wire.JointState(**_full_state(START))
    goal = wire.JointState(**_full_state(GOAL))
    s, g = parse_states(r, start, goal)
    np.testing.assert_array_equal(g.arm, GOAL)
    assert g.same_fixed_joints(s) and s.head_pan == 0.1 and s.left_gripper == 0.02
    # the goal may name just the arm
    s2, g2 = parse_states(r, start, wire.JointState(position=list(GOAL)))
    assert g2.same_fixed_joints(s2)
    with pytest.raises(InvalidRobotState, match="head_pan"):
        parse_states(r, start, wire.JointState(**_full_state(GOAL, head=0.3)))
    with pytest.raises(InvalidRobotState, match="gripper envelope"):
        parse_states(r, wire.JointState(position=list(START)), wire.JointState(**_full_state(GOAL)))


def test_a_full_joint_states_request_plans_over_http(live_server, plan_body):
    import httpx

    from .conftest import GOAL, START

    body = dict(plan_body, start_state=_full_state(START), goal_state=_full_state(GOAL), seed=3)
    with httpx.Client(base_url=live_server, timeout=60) as http:
        resp = http.post("/v1/plan", json=body)
        assert resp.status_code == 200, resp.text
        out = resp.json()
        assert out["error_code"]["name"] == "SUCCESS", out
        assert out["trajectory"]["joint_names"] == list(ARM_JOINTS)
        np.testing.assert_allclose(out["trajectory"]["points"][-1]["positions"], GOAL, atol=1e-9)
        # goal extras that differ from the start's: 422 problem+json naming the joint
        bad = dict(body, goal_state=_full_state(GOAL, head=0.5))
        resp = http.post("/v1/plan", json=bad)
        assert resp.status_code == 422 and "head_pan" in resp.json()["detail"]
        # an unknown joint name: 422, echoed only as a short excerpt
        unknown = _full_state(START)
        unknown["name"][0] = "x" * 5000
        resp = http.post("/v1/plan", json=dict(body, start_state=unknown))
        assert resp.status_code == 422 and len(resp.text) < 2000
        card = http.get("/v1/model").json()
        assert sorted(card["movable_joints"]) == sorted(ALL_JOINTS)
        assert card["default_joint_state"]["left_e1"] == LEFT_ARM_REST[3]
        assert card["default_joint_state"]["r_gripper_l_finger_joint"] is None


def test_the_pipeline_perceives_the_robot_at_the_requests_full_start_state():
    """The frame shows the left arm away from its default pose. Told the true left arm, the pipeline's
    self-filter removes it (no seen obstacle is left of it); told nothing (the default pose, elsewhere), its
    readings stay obstacles. A pipeline that perceived with the right arm alone would give both the same
    occupancy."""
    from ganplan_client import models as wire

    from service.camera import DEFAULT_CAMERA
    from service.pipeline import Pipeline
    from trainer.render import render_depth_only
    from trainer.worlds import World

    from .conftest import START, make_body

    r = robot()
    left = np.array(LEFT_ARM_REST) + [0.6, 0.3, 0.0, -0.5, 0.0, 0.0, 0.0]
    state = RobotState(arm=np.asarray(START, float), left=left, head_pan=0.1, right_gripper=0.01, left_gripper=0.02)
    depth = render_depth_only(World(seed=0), r, state, DEFAULT_CAMERA, np.random.default_rng(2), noise=True)
    depth_mm = np.round(np.nan_to_num(depth) * 1000).astype(np.uint16)
    rgb = np.full(depth.shape + (3,), 90, np.uint8)
    pipeline = Pipeline.load()
    body = make_body(rgb, depth_mm, camera=DEFAULT_CAMERA.to_dict(), sampler="uniform", allowed_planning_time=0.2)
    told = wire.PlanRequest(**dict(body, start_state=_full_state(START, left=left, head=0.1, r_grip=0.01,
                                                                 l_grip=0.02)))
    untold = wire.PlanRequest(**body)  # the right arm alone: the rest at the model's defaults
    from service import perception

    built = perception._raster.cache_info().misses
    voxels = [pipeline.plan(req, rgb, depth_mm).stats.model_dump()["occupied_voxels"] for req in (told, untold)]
    assert voxels[0] + 50 < voxels[1], voxels
    # warm-up built the robot's render for fingers given and enveloped: no request pays for one (~0.9 s)
    assert perception._raster.cache_info().misses == built


# ----------------------------------------------------------------------------- against the independent truth


def test_every_visual_surface_lies_on_its_collision_body():
    """Points on every raw visual mesh of every link (yourdfpy FK, benchmarks.truth) at random full states
    lie on the service's collision body for that link (within 0.5 mm: round primitives are circumscribed)."""
    from benchmarks.robot_model import outside_distances
    from service.robot import ARM_BODIES, WORLD_BODIES

    surface = outside_distances(2, 40, np.random.default_rng(8))
    assert set(surface) == set(ARM_BODIES + WORLD_BODIES)
    links = {link for s in surface.values() for link in s["links"]}
    for needed in ("r_gripper_l_finger_tip", "r_gripper_r_finger_tip", "right_hand_camera_link",
                   "right_hand_range_link", "right_gripper_base_link", "sonar_ring", "display"):
        assert needed in links, needed
    for body, s in surface.items():
        assert s["points_off_surface"] == 0 and s["max_outside_m"] < 5e-4, (body, s)


def test_verdicts_agree_with_the_truth_on_random_full_states():
    """Uniformly random full states (all 19 joints): every truth collision is rejected, >= 99% of truth-free accepted."""
    from benchmarks.robot_model import verdicts

    class _Quiet:
        no_progress = True

    v = verdicts(400, 40, np.random.default_rng(12), _Quiet())
    assert v["coll_truth"] > 50 and v["free_truth"] > 200
    assert v["rejected_of_colliding"] == 1.0, v["missed_collisions"][:2]
    assert v["accepted_of_free"] >= 0.99, v["refused_free_examples"][:2]

"""The contract as MoveIt users expect it, against the live server: velocity and acceleration scaling
factors, the waypoints as stops, ``GET /v1/limits``, request ids from the client, outcome metrics
labelled by planner and sampler."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from ganplan_client import BadRequest, Client, Limits, PlanRequest
from service.planner import ACCELERATION_LIMITS, quintic_profile

from .test_api_http import assert_problem, ok_plan

VMAX = np.array([1.5, 1.5, 1.5, 1.5, 4.0, 4.0, 4.0])


@pytest.fixture(scope="module")
def http(live_server):
    with httpx.Client(base_url=live_server, timeout=60) as client:
        yield client


def _timed(http, plan_body, **scaling) -> tuple[np.ndarray, np.ndarray, dict]:
    plan = ok_plan(http.post("/v1/plan", json={**plan_body, **scaling}))
    assert plan.error_code.name == "SUCCESS", plan.error_code
    pts = plan.trajectory.points
    return (np.array([p.positions for p in pts]), np.array([p.time_from_start for p in pts]),
            {"v": [p.velocities for p in pts], "a": [p.accelerations for p in pts]})


def test_scaling_factors_time_the_same_path(http, plan_body):
    q_def, t_def, rest = _timed(http, plan_body)  # defaults 0.5 / 0.5
    q_full, t_full, _ = _timed(http, plan_body, max_velocity_scaling_factor=1.0, max_acceleration_scaling_factor=1.0)
    q_slow, t_slow, _ = _timed(http, plan_body, max_velocity_scaling_factor=0.25,
                               max_acceleration_scaling_factor=0.0625)
    assert np.array_equal(q_def, q_full) and np.array_equal(q_def, q_slow)  # same seed, same path
    np.testing.assert_allclose(t_slow, 4 * t_full, rtol=1e-9)  # v/4, a/16: every quintic 4x as long
    assert t_full[-1] < t_def[-1] < t_slow[-1]
    assert all(v == [0.0] * 7 for v in rest["v"]) and all(a == [0.0] * 7 for a in rest["a"])  # stops
    # sampled as the controller would interpolate it, no joint exceeds the scaled limits
    ts = np.linspace(0, t_def[-1], 5001)
    _, v, a = quintic_profile(q_def, t_def, ts)
    assert np.all(np.abs(v) <= 0.5 * VMAX * (1 + 1e-6)) and np.all(np.abs(a) <= 0.5 * ACCELERATION_LIMITS * (1 + 1e-6))


@pytest.mark.parametrize("field, value", [("max_velocity_scaling_factor", 0.0),
                                          ("max_velocity_scaling_factor", 1.01),
                                          ("max_acceleration_scaling_factor", -0.5),
                                          ("num_planning_attempts", 0), ("num_planning_attempts", 65),
                                          ("num_planning_attempts", 2.5), ("num_planning_attempts", "many")])
def test_scaling_factors_outside_0_1_and_bad_attempts_are_422(http, plan_body, field, value):
    body = assert_problem(http.post("/v1/plan", json={**plan_body, field: value}), 422, "validation_error")
    assert body["errors"][0]["loc"] == ["body", field]


def test_limits_endpoint_and_client(live_server, http):
    resp = http.get("/v1/limits")
    assert resp.status_code == 200
    limits = Limits.model_validate(resp.json())
    assert limits.max_planning_time == 10.0 and limits.request_timeout == 15.0 and limits.body_timeout == 10.0
    assert limits.max_body_bytes == 20 * 1024 * 1024 and limits.max_image_pixels == 1920 * 1200
    assert limits.workers == 2 and limits.queue_size == 4 and limits.capacity == 6
    assert limits.installed_camera_size == [640, 480] and limits.min_image_side == 32
    with Client(live_server) as client:
        assert client.limits() == limits
    # what it says is what is enforced
    over = http.post("/v1/plan", content=b"{" + b" " * limits.max_body_bytes + b"}",
                     headers={"content-type": "application/json"})
    assert_problem(over, 413, "body_too_large")


def test_client_sets_the_request_id_and_gets_the_problem_code(live_server, plan_body):
    with Client(live_server) as client:
        request = PlanRequest.model_validate(plan_body)
        result = client.plan_request(request, request_id="controller-3.step-17")
        assert result.request_id == "controller-3.step-17"
        with pytest.raises(BadRequest) as info:
            client.plan_request(request.model_copy(update={"allowed_planning_time": 30.0}), request_id="too-long-1")
    assert info.value.status == 422 and info.value.code == "validation_error"
    assert info.value.request_id == "too-long-1"


def test_outcome_metrics_carry_planner_and_sampler(http, plan_body):
    ok_plan(http.post("/v1/plan", json={**plan_body, "planner": "rrt", "sampler": "uniform",
                                        "allowed_planning_time": 0.2}))
    assert_problem(http.post("/v1/plan", json={**plan_body, "planner": "rrtstar", "rgb": {"encoding": "png",
                                                                                          "data": "!!"}}), 422)
    text = http.get("/metrics").text
    assert 'planner="rrt",sampler="uniform"' in text
    assert 'ganplan_plan_results_total{error_code="bad_base64",planner="rrtstar",sampler="learned"}' in text
    assert "process_resident_memory_bytes" in text and "ganplan_cancelled_total" in text

"""The HTTP contract against a real uvicorn server (``live_server``): plans, probes, card,
metrics, and every bad-input class answered with its 4xx ``application/problem+json``."""

from __future__ import annotations

import base64
import copy
import io
import json

import httpx
import numpy as np
import pytest
from PIL import Image

from ganplan_client.models import ModelCard, MoveItErrorCode, PlanResponse, Problem

from .conftest import GOAL, START, empty_frame, make_body, npy_b64, png_b64

PROBLEM = "application/problem+json"
NAMES = ["right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2"]


@pytest.fixture(scope="module")
def http(live_server):
    with httpx.Client(base_url=live_server, timeout=60) as client:
        yield client


def assert_problem(resp: httpx.Response, status: int, code: str | None = None) -> dict:
    assert resp.status_code == status, resp.text[:500]
    assert resp.headers["content-type"].startswith(PROBLEM), resp.headers
    body = resp.json()
    problem = Problem.model_validate(body)
    assert problem.status == status and problem.title and problem.type.startswith("urn:ganplan:problem:")
    assert problem.request_id and resp.headers["x-request-id"] == problem.request_id
    if code is not None:
        assert body["code"] == code, body
    text = resp.text
    assert "Traceback" not in text and 'File "' not in text
    return body


def ok_plan(resp: httpx.Response) -> PlanResponse:
    assert resp.status_code == 200, resp.text[:800]
    assert resp.headers["content-type"].startswith("application/json")
    return PlanResponse.model_validate_json(resp.content)


# ------------------------------------------------------------------ probes, card


def test_probes_card_and_docs(http):
    assert http.get("/healthz").json()["status"] == "ok"
    ready = http.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    card = ModelCard.model_validate(http.get("/v1/model").json())
    assert card.joint_names == NAMES and len(card.joint_limits) == 7
    assert card.input_shape == [5, 32, 32] and card.k >= 1
    schema = http.get("/openapi.json").json()
    content = schema["paths"]["/v1/plan"]["post"]["requestBody"]["content"]
    assert {"application/json", "multipart/form-data"} <= set(content)
    assert "PlanRequest" in schema["components"]["schemas"]
    assert http.get("/docs").status_code == 200


# ------------------------------------------------------------------------ plans


def test_plan_json_success(http, plan_body):
    resp = http.post("/v1/plan", json=plan_body, headers={"X-Request-ID": "test-req-1"})
    plan = ok_plan(resp)
    assert resp.headers["x-request-id"] == "test-req-1" and plan.request_id == "test-req-1"
    assert plan.error_code.val == MoveItErrorCode.SUCCESS and plan.error_code.name == "SUCCESS"
    pts = np.array([p.positions for p in plan.trajectory.points])
    assert np.allclose(pts[0], START, atol=1e-6) and np.allclose(pts[-1], GOAL, atol=1e-6)
    assert plan.trajectory.joint_names == NAMES
    assert {"decode", "total"} <= set(plan.timings) and plan.timings["decode"] > 0
    assert plan.model and plan.stats is not None
    # a lone request's collision tests run on its worker's share of the cores: all of them (at most 8), or one
    # thread where numba has no thread-safe layer
    from service.collision import default_check_threads

    assert plan.stats.model_extra["collision_threads"] == default_check_threads()
    assert "decode;dur=" in resp.headers.get("server-timing", "")


def test_plan_generates_a_request_id(http, plan_body):
    resp = http.post("/v1/plan", json=plan_body, headers={"X-Request-ID": "bad id with spaces"})
    plan = ok_plan(resp)
    assert plan.request_id == resp.headers["x-request-id"] != "bad id with spaces"


def _png_bytes(arr) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _npy_bytes(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


@pytest.mark.parametrize("depth_kind", ["png16_mm", "npy_f32_m"])
def test_plan_multipart(http, plan_body, depth_kind):
    rgb, depth_mm = empty_frame()
    depth = _png_bytes(depth_mm) if depth_kind == "png16_mm" else _npy_bytes(depth_mm.astype(np.float32) / 1000)
    meta = {k: v for k, v in plan_body.items() if k not in ("rgb", "depth")}
    resp = http.post("/v1/plan", data={"request": json.dumps(meta)},
                     files={"rgb": ("rgb.png", _png_bytes(rgb), "image/png"),
                            "depth": ("depth.bin", depth, "application/octet-stream")})
    assert ok_plan(resp).error_code.name == "SUCCESS"


def test_plan_with_named_joints_in_another_order(http, plan_body):
    body = copy.deepcopy(plan_body)
    order = [6, 0, 5, 1, 4, 2, 3]
    body["goal_state"] = {"name": [NAMES[i] for i in order], "position": [GOAL[i] for i in order]}
    plan = ok_plan(http.post("/v1/plan", json=body))
    assert plan.error_code.name == "SUCCESS"
    assert np.allclose(plan.trajectory.points[-1].positions, GOAL, atol=1e-6)


# --------------------------------------------------------- collision outcomes


@pytest.fixture(scope="module")
def self_colliding() -> np.ndarray:
    """A state within the joint limits where the arm hits itself or the robot's body."""
    from service.collision import CollisionChecker
    from service.robot import load_robot

    robot = load_robot()
    qs = robot.sample_uniform(np.random.default_rng(0), 200)
    bad = qs[~CollisionChecker(robot).check(qs)]
    assert len(bad), "no self-colliding state found"
    return bad[0]


def test_start_and_goal_in_collision_are_200_with_error_code(http, plan_body, self_colliding):
    q = [float(v) for v in self_colliding]
    start_bad = ok_plan(http.post("/v1/plan", json={**plan_body, "start_state": {"position": q}}))
    assert start_bad.error_code.name == "START_STATE_IN_COLLISION"
    assert start_bad.error_code.val == MoveItErrorCode.START_STATE_IN_COLLISION
    goal_bad = ok_plan(http.post("/v1/plan", json={**plan_body, "goal_state": {"position": q}}))
    assert goal_bad.error_code.name == "GOAL_IN_COLLISION"
    assert goal_bad.error_code.val == MoveItErrorCode.GOAL_IN_COLLISION


# ----------------------------------------------------------- refused fields


def _with(body: dict, path: str, value) -> dict:
    out = copy.deepcopy(body)
    *head, last = path.split(".")
    node = out
    for key in head:
        node = node[key]
    node[last] = value
    return out


_RGB, _DEPTH = empty_frame()
BAD_FIELDS = [
    # (id, change, status, code)
    ("wrong-joint-count", lambda b: _with(b, "start_state.position", [0.0] * 6), 422, "invalid_robot_state"),
    ("too-many-joints", lambda b: _with(b, "goal_state.position", [0.0] * 8), 422, "invalid_robot_state"),
    ("names-length-mismatch", lambda b: _with(b, "start_state", {"name": NAMES[:6], "position": list(START)}),
     422, "validation_error"),
    ("unknown-joint-name", lambda b: _with(b, "goal_state", {"name": NAMES[:6] + ["left_w2"], "position": list(GOAL)}),
     422, "invalid_robot_state"),
    ("joint-above-limit", lambda b: _with(b, "goal_state.position", [3.0] + list(GOAL[1:])), 422,
     "joint_out_of_limits"),
    ("joint-below-limit", lambda b: _with(b, "start_state.position", list(START[:3]) + [-1.0] + list(START[4:])),
     422, "joint_out_of_limits"),
    ("bad-base64", lambda b: _with(b, "rgb.data", "!!!not base64!!!"), 422, "bad_base64"),
    ("bad-base64-depth", lambda b: _with(b, "depth.data", "QUJ"), 422, "bad_base64"),
    ("not-a-png", lambda b: _with(b, "rgb.data", base64.b64encode(b"definitely not a png").decode()), 422,
     "bad_image"),
    ("truncated-png", lambda b: _with(b, "rgb.data", base64.b64encode(base64.b64decode(b["rgb"]["data"])[:100]).decode()),
     422, "bad_image"),
    ("depth-8-bit-png", lambda b: _with(b, "depth.data", png_b64((_DEPTH // 100).astype(np.uint8))), 422,
     "bad_depth_format"),
    ("depth-npy-float64", lambda b: _with(b, "depth", {"encoding": "npy_f32_m", "data": npy_b64(_DEPTH / 1e3)}),
     422, "bad_depth_format"),
    ("depth-npy-junk", lambda b: _with(b, "depth", {"encoding": "npy_f32_m",
                                                    "data": base64.b64encode(b"\x93NUMPY junk").decode()}),
     422, "bad_depth_format"),
    ("depth-size-not-rgb-size", lambda b: _with(b, "depth.data", png_b64(_DEPTH[:240, :320])), 422, "size_mismatch"),
    ("frame-not-camera-size", lambda b: _with(b, "camera", {
        "width": 320, "height": 240, "k": [300.0, 0, 160, 0, 300.0, 120, 0, 0, 1],
        "pose": {"position": [1.5, 0, 0.6], "orientation": [0, 0, 0, 1]}}), 422, "size_mismatch"),
    ("bad-quaternion", lambda b: _with(b, "camera", {
        "width": 640, "height": 480, "k": [600.0, 0, 320, 0, 600.0, 240, 0, 0, 1],
        "pose": {"position": [1.5, 0, 0.6], "orientation": [0, 0, 0, 2]}}), 422, "validation_error"),
    ("rgb-wrong-encoding", lambda b: _with(b, "rgb.encoding", "png16_mm"), 422, "validation_error"),
    ("unknown-planner", lambda b: _with(b, "planner", "prm"), 422, "validation_error"),
    ("planning-time-negative", lambda b: _with(b, "allowed_planning_time", -1), 422, "validation_error"),
    ("planning-time-above-cap", lambda b: _with(b, "allowed_planning_time", 30.0), 422, "validation_error"),
    ("extra-field", lambda b: _with(b, "surprise", 1), 422, "validation_error"),
    ("missing-goal", lambda b: {k: v for k, v in b.items() if k != "goal_state"}, 422, "validation_error"),
]


@pytest.mark.parametrize("change, status, code", [p[1:] for p in BAD_FIELDS], ids=[p[0] for p in BAD_FIELDS])
def test_bad_fields(http, plan_body, change, status, code):
    body = assert_problem(http.post("/v1/plan", json=change(plan_body)), status, code)
    if code == "validation_error" or code.startswith(("invalid", "joint", "bad", "size")):
        assert body.get("errors"), body
        for err in body["errors"]:
            assert err["loc"][0] == "body" and err["msg"] and "input" not in err


def _raw(http, content: bytes | str, ctype: str = "application/json") -> httpx.Response:
    return http.post("/v1/plan", content=content, headers={"content-type": ctype})


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_nan_and_inf_joints_422(http, plan_body, token):
    text = json.dumps(plan_body).replace('"position": [0.0,', f'"position": [{token},', 1)
    assert token in text
    body = assert_problem(_raw(http, text), 422, "validation_error")
    assert body["errors"][0]["loc"][:3] == ["body", "start_state", "position"]


def test_nan_in_camera_422(http, plan_body):
    camera = {"width": 640, "height": 480, "k": [600.0, 0, 320, 0, 600.0, 240, 0, 0, 1],
              "pose": {"position": [1.5, 0, 0.6], "orientation": [0, 0, 0, 1]}}
    text = json.dumps({**plan_body, "camera": camera}).replace('"position": [1.5,', '"position": [NaN,')
    assert_problem(_raw(http, text), 422, "validation_error")


@pytest.mark.parametrize("content", ["{not json", "", "[1, 2", '{"start_state": }'])
def test_bad_json_400(http, content):
    assert_problem(_raw(http, content), 400, "bad_json")


def test_json_not_an_object_422(http):
    assert_problem(_raw(http, "[1, 2, 3]"), 422, "validation_error")


@pytest.mark.parametrize("ctype", ["text/plain", "application/x-www-form-urlencoded", "image/png", ""])
def test_wrong_content_type_415(http, plan_body, ctype):
    resp = http.post("/v1/plan", content=json.dumps(plan_body), headers={"content-type": ctype})
    assert_problem(resp, 415, "unsupported_media_type")


def test_multipart_refusals(http, plan_body):
    rgb, depth = empty_frame()
    meta = json.dumps({k: v for k, v in plan_body.items() if k not in ("rgb", "depth")})
    files = {"rgb": ("rgb.png", _png_bytes(rgb), "image/png"), "depth": ("d.png", _png_bytes(depth), "image/png")}
    # missing part
    assert_problem(http.post("/v1/plan", data={"request": meta}, files={"rgb": files["rgb"]}), 422,
                   "validation_error")
    # depth file that is neither 16-bit PNG nor .npy
    bad = {**files, "depth": ("d.txt", b"hello", "text/plain")}
    assert_problem(http.post("/v1/plan", data={"request": meta}, files=bad), 422, "bad_image")
    # request part is not JSON
    assert_problem(http.post("/v1/plan", data={"request": "{nope"}, files=files), 422, "validation_error")
    # request part fails validation: field path under body.request
    wrong = json.dumps({**json.loads(meta), "planner": "prm"})
    body = assert_problem(http.post("/v1/plan", data={"request": wrong}, files=files), 422, "validation_error")
    assert body["errors"][0]["loc"][:2] == ["body", "request"]
    # broken multipart framing
    resp = http.post("/v1/plan", content=b"--xyz\r\ngarbage",
                     headers={"content-type": "multipart/form-data; boundary=xyz"})
    assert resp.status_code in (400, 422) and resp.headers["content-type"].startswith(PROBLEM)


# ------------------------------------------------------------------ body cap


def test_huge_body_413_from_content_length(http):
    resp = http.post("/v1/plan", content=b"A" * (21 * 1024 * 1024), headers={"content-type": "application/json"})
    assert_problem(resp, 413, "body_too_large")


def test_huge_body_413_while_streaming(http):
    def chunks():  # no Content-Length: chunked transfer, cut off once past the cap
        yield b'{"rgb": {"encoding": "png", "data": "'
        for _ in range(30):
            yield b"A" * (1024 * 1024)
        yield b'"}}'

    resp = http.post("/v1/plan", content=chunks(), headers={"content-type": "application/json"})
    assert_problem(resp, 413, "body_too_large")


def test_huge_body_413_multipart_streaming(http, plan_body):
    def chunks():
        yield b'--b\r\nContent-Disposition: form-data; name="rgb"; filename="x.png"\r\n\r\n'
        for _ in range(30):
            yield b"\0" * (1024 * 1024)
        yield b"\r\n--b--\r\n"

    resp = http.post("/v1/plan", content=chunks(), headers={"content-type": "multipart/form-data; boundary=b"})
    assert_problem(resp, 413, "body_too_large")


def test_too_many_pixels_422(http, plan_body):
    rgb = np.zeros((1300, 2000, 3), np.uint8)
    depth = np.zeros((1300, 2000), np.uint16)
    body = make_body(rgb, depth)
    assert_problem(http.post("/v1/plan", json=body), 422, "image_too_large")


# ----------------------------------------------------------------- routes


def test_unknown_route_404_and_method_405(http):
    assert_problem(http.get("/v1/nope"), 404, "not_found")
    assert_problem(http.get("/v1/plan"), 405, "method_not_allowed")
    resp = http.delete("/v1/model")
    assert_problem(resp, 405, "method_not_allowed")
    assert "GET" in resp.headers.get("allow", "")


# ----------------------------------------------------------------- metrics


def test_metrics_expose_counters(http, plan_body):
    ok_plan(http.post("/v1/plan", json=plan_body))
    assert_problem(http.post("/v1/plan", json=_with(plan_body, "rgb.data", "!!")), 422)
    resp = http.get("/metrics")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain")
    text = resp.text
    for needle in (
        'ganplan_http_requests_total{method="POST",route="/v1/plan",status="200"}',
        'ganplan_http_requests_total{method="POST",route="/v1/plan",status="422"}',
        'ganplan_plan_results_total{error_code="SUCCESS",planner="rrtconnect",sampler="learned"}',
        'ganplan_plan_results_total{error_code="bad_base64",planner="rrtconnect",sampler="learned"}',
        "process_resident_memory_bytes",
        "process_cpu_seconds_total",
        "ganplan_planning_seconds_count",
        'ganplan_stage_seconds_count{stage="decode"}',
        "ganplan_queue_depth",
        "ganplan_in_flight",
        "ganplan_workers_ready",
        "ganplan_sampler_fallback_total",
        "ganplan_sampler_fallback_ratio",
        "ganplan_learned_plans_total",
    ):
        assert needle in text, needle

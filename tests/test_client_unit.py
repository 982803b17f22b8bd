"""Unit tests of the client alone, against ``httpx.MockTransport`` (no server)."""

from __future__ import annotations

import base64
import importlib
import inspect
import io
import json
import math

import httpx
import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

import ganplan_client
from ganplan_client import (
    APIError,
    AsyncClient,
    BadRequest,
    CameraInfo,
    Client,
    GanplanError,
    JointState,
    Limits,
    MoveItErrorCode,
    PlanRequest,
    PlanResponse,
    Problem,
    ServerError,
    ServiceUnavailable,
    TransportError,
    Unauthorized,
    build_plan_request,
    encode_depth,
    encode_rgb,
)

H, W = 48, 64
START = [0.0, -0.5, 0.0, 1.0, 0.0, 0.5, 0.0]
GOAL = [0.5, -0.2, 0.1, 0.8, -0.1, 0.7, 0.2]
CAMERA = {
    "width": W,
    "height": H,
    "k": [60.0, 0.0, 32.0, 0.0, 60.0, 24.0, 0.0, 0.0, 1.0],
    "pose": {"position": [1.5, 0.0, 0.5], "orientation": [0.0, 0.0, 0.0, 1.0]},
}


def frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 4.0, size=(H, W)).astype(np.float32)
    depth[0, :5] = np.nan
    depth[1, :5] = 0.0
    return rgb, depth


def success_body(n: int = 3, *, timed: bool = True) -> dict:
    path = np.linspace(START, GOAL, n)
    return {
        "error_code": {"val": 1, "name": "SUCCESS"},
        "trajectory": {
            "joint_names": list(ganplan_client.DEFAULT_JOINT_NAMES),
            "points": [
                {"positions": p.tolist(), "time_from_start": (0.5 * i if timed else None)}
                for i, p in enumerate(path)
            ],
        },
        "planning_time": 0.12,
        "path_length": 1.5,
        "stats": {"sampler": "learned", "exemplars": 8, "levels": 3, "level_reached": 1,
                  "samples_per_level": [10, 10], "future_field": 1},
        "model": "ganplan-wgan 0.1.0",
        "request_id": "abc",
        "timings": {"decode": 0.01, "planning": 0.12, "total": 0.15},
    }


class Recorder:
    """A MockTransport handler that answers from a list and keeps the requests."""

    def __init__(self, *answers: httpx.Response) -> None:
        self.answers = list(answers)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        return self.answers.pop(0) if len(self.answers) > 1 else self.answers[0]


def client_with(handler, **kwargs) -> Client:
    return Client("http://planner.test", transport=httpx.MockTransport(handler), **kwargs)


def problem(status: int, title: str, **extra) -> httpx.Response:
    body = {"type": "about:blank", "title": title, "status": status, **extra}
    return httpx.Response(
        status, content=json.dumps(body), headers={"content-type": "application/problem+json"}
    )


# ------------------------------------------------------------------------ encoding


def test_rgb_png_decodes_to_same_array():
    rgb, _ = frame()
    img = encode_rgb(rgb)
    assert img.encoding == "png"
    back = np.asarray(Image.open(io.BytesIO(base64.b64decode(img.data))))
    assert back.dtype == np.uint8 and np.array_equal(back, rgb)


def test_depth_float32_npy_round_trip_keeps_nan():
    _, depth = frame()
    img = encode_depth(depth)
    assert img.encoding == "npy_f32_m"
    back = np.load(io.BytesIO(img.to_bytes()), allow_pickle=False)
    assert back.dtype == np.float32 and back.shape == depth.shape
    assert np.array_equal(back, depth, equal_nan=True)


def test_depth_uint16_png16_round_trip():
    depth = np.random.default_rng(1).integers(0, 65536, size=(H, W), dtype=np.uint16)
    img = encode_depth(depth)
    assert img.encoding == "png16_mm"
    raw = img.to_bytes()
    assert raw[24] == 16 and raw[25] == 0  # IHDR: 16-bit greyscale
    back = np.asarray(Image.open(io.BytesIO(raw)))  # Pillow < 10.1 reads it as int32 ("I"), newer as "I;16"
    assert np.array_equal(back.astype(np.int64), depth.astype(np.int64))


@pytest.mark.parametrize(
    "rgb, message",
    [
        (np.zeros((H, W), np.uint8), "shape"),
        (np.zeros((H, W, 4), np.uint8), "shape"),
        (np.zeros((H, W, 3), np.float32), "uint8"),
        ([[0, 0, 0]], "numpy array"),
    ],
)
def test_bad_rgb_raises_value_error(rgb, message):
    with pytest.raises(ValueError, match=message):
        encode_rgb(rgb)


@pytest.mark.parametrize(
    "depth, message",
    [
        (np.zeros((H, W, 1), np.float32), "shape"),
        (np.zeros((H, W), np.float64), "float32 metres or uint16"),
        (np.zeros((H, W), np.int32), "float32 metres or uint16"),
    ],
)
def test_bad_depth_raises_value_error(depth, message):
    with pytest.raises(ValueError, match=message):
        encode_depth(depth)


def test_build_request_validates_joints_and_never_resizes():
    rgb, depth = frame()
    with pytest.raises(ValueError, match="7 joint positions"):
        build_plan_request(rgb, depth, START[:6], GOAL)
    with pytest.raises(ValueError, match="finite"):
        build_plan_request(rgb, depth, [math.nan, *START[1:]], GOAL)
    with pytest.raises(ValueError):
        build_plan_request(rgb, depth, START, GOAL, time=0.0)
    with pytest.raises(ValueError):
        build_plan_request(rgb, depth, START, GOAL, seed=-1)
    # a depth image of another size is sent as it is; the service decides
    small = depth[: H // 2]
    req = build_plan_request(rgb, small, START, GOAL)
    assert np.load(io.BytesIO(req.depth.to_bytes())).shape == small.shape


def test_wire_models_reject_nan_inf_and_extra_fields():
    with pytest.raises(ValidationError):
        JointState(position=[0.0, math.inf])
    with pytest.raises(ValidationError):
        JointState.model_validate_json('{"position": [NaN]}')
    with pytest.raises(ValidationError):
        JointState(position=[0.0], velocity=[0.0])
    with pytest.raises(ValidationError, match="entries"):
        JointState(name=["a", "b"], position=[0.0])
    with pytest.raises(ValidationError):
        JointState(position=[0.0] * 65)
    with pytest.raises(ValidationError, match="unit quaternion"):
        CameraInfo.model_validate({**CAMERA, "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 0]}})
    with pytest.raises(ValidationError, match="focal"):
        CameraInfo.model_validate({**CAMERA, "k": [0.0] * 8 + [1.0]})
    # responses keep working when a newer server adds fields
    resp = PlanResponse.model_validate({**success_body(), "new_field": 1})
    assert resp.stats is not None and resp.stats.model_extra == {"future_field": 1}


# ----------------------------------------------------------------------- requests


def test_plan_sends_the_contract_and_parses_result():
    rec = Recorder(httpx.Response(200, json=success_body(4)))
    rgb, depth = frame()
    with client_with(rec, token="s3cret") as client:
        result = client.plan(rgb, depth, START, GOAL, camera=CAMERA, planner="rrtconnect",
                             sampler="uniform", time=1.5, seed=7)
    (req,) = rec.requests
    assert req.method == "POST" and req.url.path == "/v1/plan"
    assert req.headers["authorization"] == "Bearer s3cret"
    assert req.headers["content-type"] == "application/json"
    body = json.loads(req.content)
    parsed = PlanRequest.model_validate(body)  # what was sent is a valid request
    assert body["planner"] == "rrtconnect" and body["sampler"] == "uniform"
    assert body["allowed_planning_time"] == 1.5 and body["seed"] == 7
    assert body["start_state"] == {"position": START}
    assert parsed.camera == CameraInfo.model_validate(CAMERA)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(parsed.rgb.to_bytes()))), rgb)

    assert result.ok and result.error_code is MoveItErrorCode.SUCCESS
    assert result.positions.shape == (4, 7) and result.positions.dtype == np.float64
    assert np.allclose(result.positions[0], START) and np.allclose(result.positions[-1], GOAL)
    assert result.times is not None and result.times.shape == (4,)
    assert result.joint_names[0] == "right_s0"
    assert result.planning_time == 0.12 and result.path_length == 1.5
    assert result.stats.exemplars == 8 and result.model.startswith("ganplan")
    assert result.timings["total"] == 0.15 and result.request_id == "abc"
    assert isinstance(result.response, PlanResponse)


def test_plan_without_camera_seed_or_times():
    rec = Recorder(httpx.Response(200, json=success_body(2, timed=False)))
    rgb, depth = frame()
    with client_with(rec) as client:
        result = client.plan(rgb, depth, np.array(START), tuple(GOAL))
    body = json.loads(rec.requests[0].content)
    assert "camera" not in body and "seed" not in body and "authorization" not in rec.requests[0].headers
    assert result.ok and result.times is None


def test_failed_plan_is_a_result_not_an_error():
    body = {"error_code": {"val": -10, "name": "START_STATE_IN_COLLISION"}, "planning_time": 0.0}
    rgb, depth = frame()
    with client_with(Recorder(httpx.Response(200, json=body))) as client:
        result = client.plan(rgb, depth, START, GOAL)
    assert not result.ok
    assert result.error_code is MoveItErrorCode.START_STATE_IN_COLLISION
    assert result.positions.shape == (0, 7) and result.times is None


def test_model_health_ready():
    card = {"name": "g", "version": "0.1.0", "joint_names": ["right_s0"], "joint_limits": [[-1.7, 1.7]],
            "k": 8, "input_shape": [5, 32, 32], "diffusion_t": 50, "beta_hat_t": 0.3, "extra": "kept"}

    def handler(request: httpx.Request) -> httpx.Response:
        return {
            "/v1/model": httpx.Response(200, json=card),
            "/healthz": httpx.Response(200, json={"status": "ok"}),
            "/readyz": problem(503, "Not ready"),
        }[request.url.path]

    with client_with(handler, max_retries=0) as client:
        assert client.model().k == 8 and client.model().model_extra == {"extra": "kept"}
        assert client.health().status == "ok"
        assert client.ready() is False


def test_env_configuration(monkeypatch):
    monkeypatch.setenv("GANPLAN_URL", "http://envhost:9000/")
    monkeypatch.setenv("GANPLAN_TOKEN", "s3cr3t-env")
    monkeypatch.setenv("GANPLAN_TIMEOUT", "7.5")
    with Client() as client:
        assert client.base_url == "http://envhost:9000" and client.token == "s3cr3t-env" and client.timeout == 7.5
        assert "s3cr3t" not in repr(client)
    with Client("http://arg:1", token="t2", timeout=2) as client:
        assert (client.base_url, client.token, client.timeout) == ("http://arg:1", "t2", 2.0)
    monkeypatch.setenv("GANPLAN_TIMEOUT", "soon")
    with pytest.raises(ValueError, match="GANPLAN_TIMEOUT"):
        Client()


# ------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "status, exc_type",
    [(400, BadRequest), (404, BadRequest), (413, BadRequest), (415, BadRequest), (422, BadRequest),
     (401, Unauthorized), (500, ServerError), (503, ServiceUnavailable)],
)
def test_typed_errors(status, exc_type):
    errors = [{"loc": ["body", "start_state", "position"], "msg": "wrong length"}]
    rec = Recorder(problem(status, "Nope", detail="because", errors=errors, request_id="r1"))
    rgb, depth = frame()
    with client_with(rec, max_retries=0) as client:
        with pytest.raises(exc_type) as info:
            client.plan(rgb, depth, START, GOAL)
    err = info.value
    assert isinstance(err, APIError) and isinstance(err, GanplanError)
    assert err.status == status and err.problem.title == "Nope" and err.problem.detail == "because"
    assert err.errors == errors and err.request_id == "r1"
    assert "because" in str(err)


def test_error_without_problem_body_still_typed():
    rec = Recorder(httpx.Response(422, json={"detail": [{"loc": ["body"], "msg": "bad"}]}))
    with client_with(rec) as client:
        with pytest.raises(BadRequest) as info:
            client.model()
    assert info.value.errors == [{"loc": ["body"], "msg": "bad"}]
    rec = Recorder(httpx.Response(502, text="<html>bad gateway</html>"))
    with client_with(rec, max_retries=0) as client:
        with pytest.raises(ServerError, match="bad gateway"):
            client.model()


def test_transport_error_and_malformed_answer():
    def refuse(request):
        raise httpx.ConnectError("refused", request=request)

    sleeps: list[float] = []
    with client_with(refuse, max_retries=2) as client:
        client._sleep = sleeps.append
        with pytest.raises(TransportError):
            client.health()  # health is not retried
        with pytest.raises(TransportError):
            client.model()
        assert len(sleeps) == 2
        assert client.ready() is False
    with client_with(Recorder(httpx.Response(200, json={"nope": 1}))) as client:
        with pytest.raises(GanplanError, match="malformed PlanResponse"):
            rgb, depth = frame()
            client.plan(rgb, depth, START, GOAL)


# ------------------------------------------------------------------------ retries


def busy(after: str | None) -> httpx.Response:
    resp = problem(503, "Busy")
    if after is not None:
        resp.headers["Retry-After"] = after
    return resp


def test_retry_honours_retry_after_then_succeeds():
    rec = Recorder(busy("2"), busy("1"), httpx.Response(200, json=success_body()))
    sleeps: list[float] = []
    rgb, depth = frame()
    with client_with(rec) as client:
        client._sleep = sleeps.append
        result = client.plan(rgb, depth, START, GOAL)
    assert result.ok and sleeps == [2.0, 1.0] and len(rec.requests) == 3
    assert rec.requests[0].content == rec.requests[2].content  # the same request resent


def test_retry_stops_after_max_retries_with_capped_wait():
    rec = Recorder(busy("120"))
    sleeps: list[float] = []
    with client_with(rec, max_retries=2, max_retry_wait=5.0) as client:
        client._sleep = sleeps.append
        with pytest.raises(ServiceUnavailable) as info:
            client.model()
    assert len(rec.requests) == 3 and sleeps == [5.0, 5.0]
    assert info.value.retry_after == 120.0


def test_retry_after_http_date_and_missing():
    rec = Recorder(busy("Wed, 21 Oct 2015 07:28:00 GMT"), busy(None), busy("0"))
    sleeps: list[float] = []
    with client_with(rec, max_retries=2) as client:
        client._sleep = sleeps.append
        with pytest.raises(ServiceUnavailable) as info:
            client.model()
    assert sleeps[0] == 0.0  # a date in the past: retry now
    assert 0 < sleeps[1] <= 10.0  # no header: bounded backoff
    assert info.value.retry_after == 0.0


def test_only_connection_failures_are_retried():
    """Nothing reached the service: retried with backoff (0.25 s, 0.5 s, ...). A read timeout may have: not retried."""
    calls: list[httpx.Request] = []

    def slow(request):
        calls.append(request)
        raise httpx.ReadTimeout("slow", request=request)

    sleeps: list[float] = []
    with client_with(slow, max_retries=3) as client:
        client._sleep = sleeps.append
        with pytest.raises(TransportError, match="GET /v1/model failed"):
            client.model()
    assert len(calls) == 1 and sleeps == []


@pytest.mark.anyio
async def test_async_client_retries_by_the_same_policy():
    answers = [httpx.ConnectError("refused"), busy("3"), httpx.Response(200, json=success_body())]
    seen: list[httpx.Request] = []

    def handler(request):
        seen.append(request)
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    sleeps: list[float] = []

    async def fake_sleep(s: float) -> None:
        sleeps.append(s)

    async with AsyncClient("http://planner.test", transport=httpx.MockTransport(handler), max_retries=2,
                           max_retry_wait=2.0) as client:
        client._sleep = fake_sleep
        rgb, depth = frame()
        result = await client.plan(rgb, depth, START, GOAL)
    assert result.ok and len(seen) == 3 and sleeps == [0.25, 2.0]  # backoff, then Retry-After capped at 2 s
    refused = AsyncClient("http://planner.test", transport=httpx.MockTransport(handler), max_retries=1)
    answers[:] = [httpx.ConnectError("refused")] * 2
    refused._sleep = fake_sleep
    with pytest.raises(TransportError, match="cannot reach http://planner.test"):
        await refused.model()
    await refused.aclose()


def test_no_retry_on_4xx():
    rec = Recorder(problem(422, "Bad"))
    with client_with(rec) as client:
        with pytest.raises(BadRequest):
            client.model()
    assert len(rec.requests) == 1


# -------------------------------------------------------------------------- async


@pytest.mark.anyio
async def test_async_plan_and_retry():
    rec = Recorder(busy("1"), httpx.Response(200, json=success_body()))
    sleeps: list[float] = []

    async def fake_sleep(s: float) -> None:
        sleeps.append(s)

    rgb, depth = frame()
    async with AsyncClient("http://planner.test", transport=httpx.MockTransport(rec)) as client:
        client._sleep = fake_sleep
        result = await client.plan(rgb, depth, START, GOAL, seed=3)
        assert result.ok and result.positions.shape == (3, 7) and sleeps == [1.0]
    assert json.loads(rec.requests[-1].content)["seed"] == 3


@pytest.mark.anyio
async def test_async_typed_errors():
    rec = Recorder(problem(401, "Unauthorized"))
    async with AsyncClient("http://planner.test", transport=httpx.MockTransport(rec)) as client:
        with pytest.raises(Unauthorized):
            await client.model()
        assert await client.ready() is False


@pytest.fixture
def anyio_backend():
    return "asyncio"


def test_async_surface_equals_sync_surface():
    def public(cls):
        return {n: m for n, m in inspect.getmembers(cls) if not n.startswith("_") and callable(m)}

    sync, asy = public(Client), public(AsyncClient)
    assert set(sync) - {"close"} == set(asy) - {"aclose"}
    for name in set(sync) - {"close"}:
        s, a = inspect.signature(sync[name]), inspect.signature(asy[name])
        assert list(s.parameters) == list(a.parameters), name
        for p in s.parameters:
            if p == "transport":
                continue
            assert s.parameters[p].default == a.parameters[p].default, (name, p)
            assert s.parameters[p].kind == a.parameters[p].kind, (name, p)
        if name != "__init__":
            assert inspect.iscoroutinefunction(asy[name]), name
    assert hasattr(Client, "__enter__") and hasattr(AsyncClient, "__aenter__")


# --------------------------------------------------------------------- packaging


def test_all_is_honest():
    for mod_name in ("ganplan_client", "ganplan_client.models", "ganplan_client._client",
                     "ganplan_client._encoding", "ganplan_client._exceptions"):
        mod = importlib.import_module(mod_name)
        names = set(mod.__all__)
        assert len(names) == len(mod.__all__), f"{mod_name}: duplicates in __all__"
        for name in names:
            assert hasattr(mod, name), f"{mod_name}.__all__ lists missing {name}"
        defined_here = {
            n for n, v in vars(mod).items()
            if not n.startswith("_") and getattr(v, "__module__", None) == mod_name
            and (inspect.isclass(v) or inspect.isfunction(v))
        }
        assert defined_here <= names, f"{mod_name}: public names not in __all__: {defined_here - names}"
    top = set(ganplan_client.__all__)
    for sub in ("ganplan_client.models", "ganplan_client._client", "ganplan_client._encoding",
                "ganplan_client._exceptions"):
        missing = set(importlib.import_module(sub).__all__) - top
        assert not missing, f"ganplan_client does not re-export {missing}"
    public_top = {n for n in dir(ganplan_client) if not n.startswith("_")} - {"models"}
    assert public_top <= top, public_top - top
    ns: dict = {}
    exec("from ganplan_client import *", ns)
    assert top - {"__version__"} <= set(ns)


def test_exception_tree():
    assert issubclass(TransportError, GanplanError) and issubclass(APIError, GanplanError)
    for exc in (BadRequest, Unauthorized, ServiceUnavailable, ServerError):
        assert issubclass(exc, APIError)


def test_py_typed_shipped():
    from importlib.resources import files

    assert files("ganplan_client").joinpath("py.typed").is_file()


# ------------------------------------------------------- request ids, limits, problem codes


LIMITS = {"max_planning_time": 10.0, "request_timeout": 15.0, "body_timeout": 10.0, "max_body_bytes": 20971520,
          "max_image_pixels": 2304000, "min_image_side": 32, "max_camera_side": 4096,
          "installed_camera_size": [640, 480], "max_joints": 64, "max_joint_name_length": 64, "workers": 2,
          "queue_size": 4, "capacity": 6, "planners": ["rrt", "rrtstar", "rrtconnect"],
          "samplers": ["learned", "uniform"], "a_newer_field": 1}


def test_request_id_and_scaling_factors_are_sent():
    rec = Recorder(httpx.Response(200, json=success_body()), httpx.Response(200, json=success_body()))
    rgb, depth = frame()
    with client_with(rec) as client:
        client.plan(rgb, depth, START, GOAL, request_id="cell-7:pick.42", max_velocity_scaling_factor=0.2,
                    max_acceleration_scaling_factor=0.1, num_planning_attempts=4)
        client.plan(rgb, depth, START, GOAL)
        with pytest.raises(ValueError, match="request_id"):
            client.plan(rgb, depth, START, GOAL, request_id="has spaces")
        with pytest.raises(ValueError, match="request_id"):
            client.plan_request(build_plan_request(rgb, depth, START, GOAL), request_id="x" * 129)
        with pytest.raises(ValidationError):
            client.plan(rgb, depth, START, GOAL, max_velocity_scaling_factor=0.0)
    first, second = rec.requests
    assert first.headers["x-request-id"] == "cell-7:pick.42" and "x-request-id" not in second.headers
    body = json.loads(first.content)
    assert body["max_velocity_scaling_factor"] == 0.2 and body["max_acceleration_scaling_factor"] == 0.1
    assert body["num_planning_attempts"] == 4 and json.loads(second.content)["num_planning_attempts"] == 1
    assert json.loads(second.content)["max_velocity_scaling_factor"] == 0.5
    assert len(rec.requests) == 2  # nothing was sent for the refused arguments


@pytest.mark.anyio
async def test_async_request_id_and_limits():
    rec = Recorder(httpx.Response(200, json=success_body()), httpx.Response(200, json=LIMITS))
    rgb, depth = frame()
    async with AsyncClient("http://planner.test", transport=httpx.MockTransport(rec)) as client:
        await client.plan(rgb, depth, START, GOAL, request_id="async-1")
        limits = await client.limits()
    assert rec.requests[0].headers["x-request-id"] == "async-1"
    assert rec.requests[1].url.path == "/v1/limits"
    assert limits.max_planning_time == 10.0 and limits.capacity == 6 and limits.installed_camera_size == [640, 480]


def test_limits_and_problem_code():
    rec = Recorder(httpx.Response(200, json=LIMITS),
                   problem(422, "No camera for this frame", code="no_camera", detail="set GANPLAN_CAMERA"),
                   problem(408, "Request body not received in time", code="body_timeout"))
    rgb, depth = frame()
    with client_with(rec) as client:
        limits = client.limits()
        assert isinstance(limits, Limits) and limits.body_timeout == 10.0
        with pytest.raises(BadRequest) as info:
            client.plan(rgb, depth, START, GOAL)
        assert info.value.code == "no_camera" and info.value.problem.code == "no_camera"
        with pytest.raises(BadRequest) as info:
            client.plan(rgb, depth, START, GOAL)
        assert info.value.status == 408 and info.value.code == "body_timeout"
    assert Problem(title="t", status=500).code is None

"""The client against a real uvicorn server (no mocks): plans, typed errors, retries.

Uses ``live_server`` (tests/conftest.py: base URL of the service on a free port) and,
for auth and overload, ``server_factory`` servers with their own GANPLAN_* settings.
"""

from __future__ import annotations

import math

import anyio
import httpx
import numpy as np
import pytest

from ganplan_client import (
    AsyncClient,
    BadRequest,
    Client,
    ImageData,
    JointState,
    MoveItErrorCode,
    PlanRequest,
    Problem,
    ServiceUnavailable,
    Unauthorized,
    build_plan_request,
)

from . import conftest

ROOT = conftest.ROOT
SAMPLE = ROOT / "examples" / "sample_frame.npz"
START, GOAL = np.array(conftest.START), np.array(conftest.GOAL)
TIMING_KEYS = {"decode", "perception", "encoding", "inference", "collision_setup", "planning", "total"}


def empty_frame(h: int = 480, w: int = 640) -> tuple[np.ndarray, np.ndarray]:
    """A workspace with nothing in reach: a far wall 4.2 m from the camera (behind the robot)."""
    return np.full((h, w, 3), 90, np.uint8), np.full((h, w), 4.2, np.float32)


@pytest.fixture
def anyio_backend():
    return "asyncio"


# ----------------------------------------------------------------------- planning


def _check_success(result, start, goal) -> None:
    assert result.error_code is MoveItErrorCode.SUCCESS, result.response
    assert result.ok
    assert result.positions.ndim == 2 and result.positions.shape[1] == 7
    assert len(result.positions) >= 2
    assert np.allclose(result.positions[0], start, atol=1e-6)
    assert np.allclose(result.positions[-1], goal, atol=1e-6)
    assert result.joint_names[0] == "right_s0" and len(result.joint_names) == 7
    assert result.times is not None  # the service times every path it returns
    assert result.times.shape == (len(result.positions),) and result.times[0] == 0 and np.all(np.diff(result.times) > 0)
    assert result.planning_time > 0 and result.path_length is not None
    steps = np.linalg.norm(np.diff(result.positions, axis=0), axis=1).sum()
    assert math.isclose(result.path_length, steps, rel_tol=1e-6)
    assert set(result.timings) <= TIMING_KEYS and "total" in result.timings
    assert result.stats is not None and result.model and result.request_id


def test_sync_plan(live_server):
    rgb, depth = empty_frame()
    with Client(live_server, timeout=60) as client:
        assert client.health().status and client.ready()
        card = client.model()
        result = client.plan(rgb, depth, START, GOAL, time=5.0, seed=1)
    _check_success(result, START, GOAL)
    assert card.name in result.model or card.version in result.model
    assert result.stats.sampler == "learned"


def test_sync_plan_sample_frame_uint16_depth(live_server):
    with np.load(SAMPLE) as f:  # shipped with the repository: a missing file is a failure
        rgb, depth, start, goal = f["rgb"], f["depth"], f["start"], f["goal"]
    depth_mm = np.nan_to_num(depth * 1000.0, nan=0.0).clip(0, 65535).astype(np.uint16)
    with Client(live_server, timeout=60) as client:
        result = client.plan(rgb, depth_mm, start, goal, planner="rrtconnect", time=5.0, seed=2)
    _check_success(result, start, goal)


@pytest.mark.anyio
async def test_async_plan(live_server):
    rgb, depth = empty_frame()
    async with AsyncClient(live_server, timeout=60) as client:
        assert (await client.health()).status and await client.ready()
        card = await client.model()
        results = await _gather(
            client.plan(rgb, depth, START, GOAL, time=5.0, seed=3),
            client.plan(rgb, depth, GOAL, START, sampler="uniform", time=5.0, seed=4),
        )
    _check_success(results[0], START, GOAL)
    _check_success(results[1], GOAL, START)
    assert results[1].stats.sampler == "uniform"
    assert len(card.joint_names) == 7


async def _gather(*coros):
    out: list = [None] * len(coros)

    async def run(i, c):
        out[i] = await c

    async with anyio.create_task_group() as tg:
        for i, c in enumerate(coros):
            tg.start_soon(run, i, c)
    return out


def test_same_seed_same_path(live_server):
    rgb, depth = empty_frame()
    with Client(live_server, timeout=60) as client:
        a = client.plan(rgb, depth, START, GOAL, time=5.0, seed=11)
        b = client.plan(rgb, depth, START, GOAL, time=5.0, seed=11)
    assert a.ok and b.ok and np.array_equal(a.positions, b.positions)


# ------------------------------------------------------------------ refused input


def _assert_problem(err: BadRequest, statuses: tuple[int, ...]) -> None:
    assert err.status in statuses, err
    assert err.problem.status == err.status and err.problem.title
    assert err.problem.type


def test_wrong_size_depth_refused(live_server):
    rgb, _ = empty_frame()
    _, small_depth = empty_frame(240, 320)  # the client sends it as it is
    with Client(live_server, max_retries=0) as client:
        with pytest.raises(BadRequest) as info:
            client.plan(rgb, small_depth, START, GOAL)
    _assert_problem(info.value, (400, 422))
    assert "depth" in (str(info.value) + str(info.value.errors)).lower()


def test_depth_not_matching_camera_refused(live_server):
    rgb, depth = empty_frame()
    camera = {"width": 320, "height": 240, "k": [300.0, 0, 160, 0, 300.0, 120, 0, 0, 1],
              "pose": {"position": [1.5, 0, 0.6], "orientation": [0, 0, 0, 1]}}
    with Client(live_server, max_retries=0) as client:
        with pytest.raises(BadRequest) as info:
            client.plan(rgb, depth, START, GOAL, camera=camera)
    _assert_problem(info.value, (400, 422))


@pytest.mark.parametrize(
    "mutate",
    [
        pytest.param(lambda r: r.model_copy(update={"start_state": JointState(position=[0.0] * 6)}),
                     id="wrong-length"),
        pytest.param(lambda r: r.model_copy(update={"goal_state": JointState(position=[3.0] + [0.0] * 6)}),
                     id="joint-outside-limits"),
        pytest.param(lambda r: r.model_copy(update={"goal_state": JointState(
            name=["right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "nope"],
            position=[0.0] * 7)}), id="unknown-joint-name"),
        pytest.param(lambda r: r.model_copy(update={"rgb": ImageData(encoding="png", data="!!!!")}),
                     id="bad-base64"),
        pytest.param(lambda r: r.model_copy(update={"rgb": ImageData.from_bytes("png", b"not a png")}),
                     id="bad-png"),
        pytest.param(lambda r: r.model_copy(update={"depth": ImageData.from_bytes("npy_f32_m", b"\x93NUMPY junk")}),
                     id="bad-npy"),
    ],
)
def test_bad_fields_are_typed_4xx(live_server, mutate):
    rgb, depth = empty_frame()
    request: PlanRequest = mutate(build_plan_request(rgb, depth, START, GOAL))
    with Client(live_server, max_retries=0) as client:
        with pytest.raises(BadRequest) as info:
            client.plan_request(request)
    _assert_problem(info.value, (400, 422))


def _raw_post(url: str, **kwargs) -> httpx.Response:
    with httpx.Client(base_url=url, timeout=30) as http:
        return http.post("/v1/plan", **kwargs)


def test_nan_and_extra_fields_refused_as_problem_json(live_server):
    rgb, depth = empty_frame()
    body = build_plan_request(rgb, depth, START, GOAL).model_dump_json(exclude_none=True)
    nan_body = body.replace('"position":[0.0,', '"position":[NaN,', 1)
    assert nan_body != body
    for content in (nan_body, body[:-1] + ',"surprise":1}', "{not json"):
        resp = _raw_post(live_server, content=content, headers={"content-type": "application/json"})
        assert resp.status_code in (400, 422), resp.text[:300]
        assert resp.headers["content-type"].startswith("application/problem+json")
        problem = Problem.model_validate(resp.json())
        assert problem.status == resp.status_code


def test_wrong_content_type_415(live_server):
    resp = _raw_post(live_server, content=b"hello", headers={"content-type": "text/plain"})
    assert resp.status_code == 415
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert Problem.model_validate(resp.json()).status == 415


def test_body_too_large_413(live_server):
    rgb, depth = empty_frame()
    request = build_plan_request(rgb, depth, START, GOAL).model_copy(
        update={"rgb": ImageData(encoding="png", data="A" * (64 << 20))}
    )
    with Client(live_server, max_retries=0, timeout=60) as client:
        with pytest.raises(BadRequest) as info:
            client.plan_request(request)
    _assert_problem(info.value, (413,))


def test_unknown_route_404(live_server):
    with httpx.Client(base_url=live_server) as http:
        resp = http.get("/v1/nope")
    assert resp.status_code == 404


# ----------------------------------------------------------------- auth, overload


def test_token_required_when_set(server_factory):
    rgb, depth = empty_frame()
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_TOKEN="t0ken-for-test") as srv:
        url = srv.url
        with Client(url, token="", max_retries=0) as anon:
            assert anon.health().status  # probes stay open
            with pytest.raises(Unauthorized) as info:
                anon.model()
            assert info.value.status == 401
        with Client(url, token="wrong", max_retries=0) as wrong:
            with pytest.raises(Unauthorized):
                wrong.plan(rgb, depth, START, GOAL)
        with Client(url, token="t0ken-for-test", timeout=60) as good:
            assert good.model().name
            assert good.plan(rgb, depth, START, GOAL, time=5.0, seed=5).ok


@pytest.mark.anyio
async def test_overload_503_retry_after_then_stop(server_factory):
    """One worker, a queue of one: concurrent RRT* plans (they use all their time) overflow it. Once the service
    has refused one, a client with max_retries=1 is refused too, waits what Retry-After says (>= 1 s, capped at
    its max_retry_wait of 1 s) exactly once, tries again, and then stops."""
    rgb, depth = empty_frame()
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_QUEUE_SIZE="1") as srv:
        url = srv.url

        class Counting(httpx.AsyncHTTPTransport):
            def __init__(self):
                super().__init__()
                self.plans = 0

            async def handle_async_request(self, request):
                self.plans += request.url.path == "/v1/plan"
                return await super().handle_async_request(request)

        class Recording(AsyncClient):
            def __init__(self, *args, **kwargs):
                self.transport = Counting()
                super().__init__(*args, transport=self.transport, **kwargs)
                self.waits: list[float] = []

            async def _sleep(self, seconds: float) -> None:
                self.waits.append(seconds)
                await super()._sleep(seconds)

        outcomes: dict[int, object] = {}
        refused = anyio.Event()

        async def one(client: AsyncClient, seed: int):
            try:
                outcomes[seed] = await client.plan(rgb, depth, START, GOAL, planner="rrtstar", time=2.0, seed=seed)
            except ServiceUnavailable as exc:
                outcomes[seed] = exc
                refused.set()

        async with Recording(url, timeout=60, max_retries=0) as no_retry, \
                Recording(url, timeout=60, max_retries=1, max_retry_wait=1.0) as retrying:
            async with anyio.create_task_group() as tg:
                for s in range(4):
                    tg.start_soon(one, no_retry, s)
                with anyio.fail_after(60):
                    await refused.wait()  # the service is full now: two RRT* plans of 2 s each
                tg.start_soon(one, retrying, 9)

        first = [outcomes[s] for s in range(4)]
        refused_first = [o for o in first if isinstance(o, ServiceUnavailable)]
        served = [o for o in first if not isinstance(o, ServiceUnavailable)]
        assert len(refused_first) == 2 and len(served) == 2, first  # capacity = 1 worker + 1 queued
        for exc in refused_first:
            assert exc.status == 503 and exc.retry_after is not None and exc.retry_after >= 1
        assert all(o.error_code is MoveItErrorCode.SUCCESS for o in served), [o.error_code for o in served]
        assert no_retry.waits == [] and no_retry.transport.plans == 4
        # the retrying client was refused, waited min(Retry-After, 1 s) once, and sent the request once more
        assert retrying.waits == [1.0] and retrying.transport.plans == 2
        last = outcomes[9]
        assert isinstance(last, ServiceUnavailable) or last.error_code is MoveItErrorCode.SUCCESS, last

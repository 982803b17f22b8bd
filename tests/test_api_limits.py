"""Limits against real servers with their own settings: bearer auth, overload (503 at once
while admitted requests succeed), the hard per-request cap (504, worker replaced), and a
worker that dies (500 with a request id for its request only, worker replaced)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time

import httpx
import pytest

from ganplan_client.models import PlanResponse

from .test_api_http import assert_problem

TOKEN = "t0ken-for-limits-test"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SLOW = {"planner": "rrtstar", "allowed_planning_time": 1.5}  # RRT* uses all of its time


@pytest.fixture(scope="module")
def tight(server_factory):
    """One worker, no queue, a token, a 4 s hard cap."""
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_QUEUE_SIZE="0", GANPLAN_TOKEN=TOKEN,
                        GANPLAN_REQUEST_TIMEOUT="4", GANPLAN_MAX_PLANNING_TIME="10") as server:
        yield server


def wait_ready(url: str, workers: int = 1, timeout: float = 120) -> dict:
    deadline = time.monotonic() + timeout
    with httpx.Client(base_url=url, timeout=5) as http:
        while time.monotonic() < deadline:
            resp = http.get("/readyz")
            if resp.status_code == 200 and resp.json().get("workers_ready") == workers:
                return resp.json()
            time.sleep(0.25)
    raise AssertionError(f"{url} not ready with {workers} workers after {timeout} s")


def _ok(resp: httpx.Response) -> PlanResponse:
    assert resp.status_code == 200, resp.text[:500]
    return PlanResponse.model_validate_json(resp.content)


# ---------------------------------------------------------------------- auth


def test_bearer_token(tight, plan_body):
    with httpx.Client(base_url=tight.url, timeout=60) as http:
        assert http.get("/healthz").status_code == 200  # probes stay open
        assert http.get("/readyz").status_code == 200
        assert http.get("/metrics").status_code == 200
        missing = http.get("/v1/model")
        assert_problem(missing, 401, "unauthorized")
        assert missing.headers["www-authenticate"].startswith("Bearer")
        for header in (f"Bearer {TOKEN}x", "Bearer", f"Basic {TOKEN}", TOKEN, f"Bearer {TOKEN[:-1]}"):
            wrong = http.get("/v1/model", headers={"Authorization": header})
            assert_problem(wrong, 401, "unauthorized")
            assert "Bearer" in wrong.headers["www-authenticate"]
        assert_problem(http.post("/v1/plan", json=plan_body), 401, "unauthorized")
        assert http.get("/v1/model", headers=AUTH).status_code == 200
        assert http.get("/v1/model", headers={"Authorization": f"bearer {TOKEN}"}).status_code == 200
        assert _ok(http.post("/v1/plan", json=plan_body, headers=AUTH)).error_code.name == "SUCCESS"


# ------------------------------------------------------------------ overload


def test_overload_503_at_once_while_admitted_request_succeeds(tight, plan_body):
    wait_ready(tight.url)

    async def scenario():
        async with httpx.AsyncClient(base_url=tight.url, timeout=60, headers=AUTH) as http:
            admitted = asyncio.create_task(http.post("/v1/plan", json={**plan_body, **SLOW}))
            for _ in range(100):  # until the slow one holds the only slot
                await asyncio.sleep(0.05)
                status = (await http.get("/readyz")).json()
                if status["in_flight"] == 1:
                    break
            refused = []
            for _ in range(3):
                t0 = time.perf_counter()
                resp = await http.post("/v1/plan", json=plan_body)
                refused.append((resp, time.perf_counter() - t0))
            return await admitted, refused

    admitted, refused = asyncio.run(scenario())
    assert _ok(admitted).error_code.name in ("SUCCESS", "TIMED_OUT", "PLANNING_FAILED")
    for resp, seconds in refused:
        body = assert_problem(resp, 503, "overloaded")
        assert int(resp.headers["retry-after"]) >= 1
        assert seconds < 0.5, f"503 took {seconds:.3f} s"
        assert body["detail"]
    with httpx.Client(base_url=tight.url, timeout=5) as http:
        text = http.get("/metrics").text
    assert 'ganplan_rejected_total{reason="overloaded"}' in text


# ----------------------------------------------------------------- hard cap


def test_budget_above_the_hard_cap_is_cut_to_fit(tight, plan_body):
    """allowed_planning_time 9 s under a 4 s hard cap: planned with the time left (less a margin for decoding
    and perception) and answered before the cap, not killed at it."""
    wait_ready(tight.url)
    with httpx.Client(base_url=tight.url, timeout=60, headers=AUTH) as http:
        t0 = time.perf_counter()
        resp = http.post("/v1/plan", json={**plan_body, "planner": "rrtstar", "allowed_planning_time": 9.0})
        seconds = time.perf_counter() - t0
        plan = _ok(resp)
        assert plan.planning_time < 3.6 and seconds < 4.0, (plan.planning_time, seconds)
        assert 'ganplan_worker_restarts_total{reason="timeout"}' not in http.get("/metrics").text


def test_hard_cap_504_and_worker_replaced(tight, plan_body):
    """A worker that hangs (SIGSTOP: stuck in native code) is killed at the hard cap: 504, then replaced."""
    wait_ready(tight.url)

    async def scenario():
        async with httpx.AsyncClient(base_url=tight.url, timeout=60, headers=AUTH) as http:
            task = asyncio.create_task(http.post("/v1/plan", json={**plan_body, **SLOW},
                                                 headers={"X-Request-ID": "too-slow-1"}))
            for _ in range(100):
                await asyncio.sleep(0.05)
                if (await http.get("/readyz")).json()["in_flight"] == 1:
                    break
            await asyncio.sleep(0.3)
            (pid,) = tight.worker_pids()
            t0 = time.perf_counter()
            os.kill(pid, signal.SIGSTOP)
            resp = await task
            return resp, time.perf_counter() - t0

    resp, seconds = asyncio.run(scenario())
    body = assert_problem(resp, 504, "plan_timeout")
    assert body["request_id"] == "too-slow-1"
    assert 2.5 < seconds < 5.0, seconds
    wait_ready(tight.url)
    with httpx.Client(base_url=tight.url, timeout=60, headers=AUTH) as http:
        assert _ok(http.post("/v1/plan", json=plan_body)).error_code.name == "SUCCESS"
        assert 'ganplan_worker_restarts_total{reason="timeout"}' in http.get("/metrics").text
    assert "too-slow-1" in tight.log(200_000)


# ------------------------------------------------------------ worker crash


def _crash_one_of(server, plan_body, n_requests: int, workers: int) -> list[httpx.Response]:
    """Start n slow requests, kill one busy worker, return the answers."""

    async def scenario():
        async with httpx.AsyncClient(base_url=server.url, timeout=60, headers=AUTH) as http:
            tasks = [asyncio.create_task(http.post("/v1/plan", json={**plan_body, **SLOW,
                                                                      "allowed_planning_time": 3.0},
                                                   headers={"X-Request-ID": f"crash-{i}"}))
                     for i in range(n_requests)]
            for _ in range(100):
                await asyncio.sleep(0.05)
                status = (await http.get("/readyz")).json()
                if status["in_flight"] == n_requests and status["queued"] == 0:
                    break
            await asyncio.sleep(0.3)  # the jobs are in the workers now
            pids = server.worker_pids()
            assert len(pids) == workers, pids
            os.kill(pids[0], signal.SIGKILL)
            return await asyncio.gather(*tasks)

    return asyncio.run(scenario())


def test_worker_crash_fails_its_request_only_and_is_replaced(tight, plan_body):
    wait_ready(tight.url)
    (resp,) = _crash_one_of(tight, plan_body, 1, 1)
    body = assert_problem(resp, 500, "worker_crashed")
    assert body["request_id"] == "crash-0"
    wait_ready(tight.url)
    with httpx.Client(base_url=tight.url, timeout=60, headers=AUTH) as http:
        assert _ok(http.post("/v1/plan", json=plan_body)).error_code.name == "SUCCESS"
    lines = [json.loads(line) for line in tight.log(400_000).splitlines() if line.startswith("{")]
    assert any(line.get("msg") == "worker replaced" and line.get("request_id") == "crash-0" for line in lines)
    assert any(line.get("msg") == "request" and line.get("request_id") == "crash-0" and line.get("status") == 500
               for line in lines)


@pytest.mark.slow
def test_worker_crash_leaves_the_other_workers_request_alone(server_factory, plan_body):
    with server_factory(GANPLAN_WORKERS="2", GANPLAN_QUEUE_SIZE="0", GANPLAN_TOKEN=TOKEN) as server:
        answers = _crash_one_of(server, plan_body, 2, 2)
        statuses = sorted(r.status_code for r in answers)
        assert statuses == [200, 500], [r.text[:200] for r in answers]
        crashed = next(r for r in answers if r.status_code == 500)
        assert_problem(crashed, 500, "worker_crashed")
        wait_ready(server.url, workers=2)
        with httpx.Client(base_url=server.url, timeout=60, headers=AUTH) as http:
            assert _ok(http.post("/v1/plan", json=plan_body)).error_code.name == "SUCCESS"

"""Faults: who is to blame (caller 4xx / service 500, by exception type), a corrupt or mismatched model
at start-up, SIGTERM draining in-flight work within the deploy files' grace period, and clients
that go away (a queued job never runs; a running one stops at its own deadline).

A killed worker (only its request fails, the pool recovers) is in test_api_limits.py; its
recovery time is measured by ``python -m benchmarks.faults``.
"""

from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from service.api.errors import Failure, caller_fault_types, classify_exception, problem_from_failure

from .conftest import ROOT, export_tiny_model
from .test_api_http import assert_problem

# ------------------------------------------------------------------ who is at fault


def test_caller_faults_are_an_explicit_tuple_of_types():
    from service.camera import CameraError, CameraSizeMismatch, NoCameraError
    from service.codec import CodecError, ImageTooLarge
    from service.perception import BadFrame
    from service.pipeline import PlanningTimeTooLong
    from service.robot import InvalidRobotState, JointLimitError

    types = caller_fault_types()
    assert ValueError not in types and Exception not in types
    for exc, code in [(CodecError("x", "rgb.data", "bad_base64"), "bad_base64"),
                      (ImageTooLarge("x", "rgb.data"), "image_too_large"),
                      (InvalidRobotState("start_state: bad"), "invalid_robot_state"),
                      (JointLimitError("goal_state: joint right_s0 = 9"), "joint_out_of_limits"),
                      (BadFrame("no depth"), "bad_frame"), (CameraError("bad k"), "bad_camera"),
                      (NoCameraError("none"), "no_camera"), (CameraSizeMismatch("320x240"), "size_mismatch"),
                      (PlanningTimeTooLong("30 s > 10 s"), "validation_error")]:
        failure = classify_exception(exc)
        assert failure.code == code, (exc, failure)
        assert 400 <= problem_from_failure(failure).status < 500


def _raised(fn) -> BaseException:
    try:
        fn()
    except Exception as exc:  # noqa: BLE001 - the exception is what is under test
        return exc
    raise AssertionError("did not raise")


def test_value_errors_from_service_code_that_are_not_caller_faults_are_500():
    """Real ValueErrors out of our own modules, as a bad model or a bug would cause them: 500, not 422."""
    from service import encoding
    from service.collision import CollisionChecker, CollisionInputError
    from service.encoding import EncodingError
    from service.inference import InferenceInputError, Generator
    from service.robot import load_robot

    robot = load_robot()
    nan_exemplars = _raised(lambda: CollisionChecker(robot).check(np.full((2, 7), np.nan)))  # NaN exemplars
    assert isinstance(nan_exemplars, CollisionInputError) and isinstance(nan_exemplars, ValueError)
    bad_matrix = _raised(lambda: encoding.matrix_to_exemplars(np.zeros((3, 5)), robot.joint_limits))
    assert isinstance(bad_matrix, EncodingError)
    bad_y0 = _raised(lambda: Generator._check_y0(None, np.full((5, 32, 32), 2.0, np.float32)))
    assert isinstance(bad_y0, InferenceInputError)
    for exc in (nan_exemplars, bad_matrix, bad_y0, ValueError("raised by service code")):
        failure = classify_exception(exc)
        assert failure.code == "internal_error", (exc, failure)
        problem = problem_from_failure(failure)
        assert problem.status == 500 and str(exc) not in (problem.detail or "")


def test_worker_answers_500_for_a_service_bug(monkeypatch):
    """worker.plan with a pipeline that hits an internal ValueError: a 500 Failure, never 422."""
    from service.api import worker
    from service.encoding import EncodingError

    from .conftest import empty_frame, make_body
    from ganplan_client.models import PlanRequest

    class BrokenPipeline:
        def plan(self, *args, **kwargs):
            raise EncodingError("exemplar matrix must end in 7 columns, got (4, 64, 5)")

    monkeypatch.setitem(worker._state, "pipeline", BrokenPipeline())
    monkeypatch.setitem(worker._state, "config", worker.WorkerConfig(model_path="unused"))
    body = make_body(*empty_frame())
    req = PlanRequest.model_validate(body)
    job = worker.PlanJob(req, body["rgb"]["data"], "png", body["depth"]["data"], "png16_mm", "rid-bug")
    failure = worker.plan(job)
    assert isinstance(failure, Failure) and failure.code == "internal_error"
    assert problem_from_failure(failure).status == 500


# ------------------------------------------------------------------ model at start-up


def _serve(model: Path, tmp_path: Path) -> subprocess.CompletedProcess:
    from .conftest import free_port

    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "GANPLAN_MODEL_PATH": str(model),
           "GANPLAN_PORT": str(free_port()), "GANPLAN_WORKERS": "1", "HOME": str(tmp_path)}
    return subprocess.run([sys.executable, "-m", "service.cli", "serve"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def test_corrupt_model_never_ready_one_clear_line(tmp_path):
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 500)
    t0 = time.perf_counter()
    out = _serve(bad, tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert time.perf_counter() - t0 < 60
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ganplan serve: cannot serve model"), out.stderr
    assert "corrupt.onnx" in lines[0] and "Traceback" not in out.stderr
    assert "serving" not in out.stdout  # no server was started, so it was never ready


def test_mismatched_model_never_ready_one_clear_line(tmp_path):
    import onnx  # the [train] extra, which `make test` always installs

    path = export_tiny_model(tmp_path / "other-robot.onnx")
    model = onnx.load(str(path))
    for prop in model.metadata_props:
        if prop.key == "ganplan_card":
            card = json.loads(prop.value)
            card["joint_limits"][0] = [-0.5, 0.5]  # trained for another arm
            prop.value = json.dumps(card)
    onnx.save(model, str(path))
    out = _serve(path, tmp_path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot serve model" in lines[0] and "Mismatch" in lines[0], out.stderr


# ---------------------------------------------------------------------- SIGTERM


def _grace(doc: dict, *keys: str) -> float:
    for k in keys:
        doc = doc[k]
    return float(str(doc).rstrip("s"))


def test_deploy_grace_periods_cover_the_drain():
    from service.api.settings import Settings
    from service.cli import graceful_shutdown_seconds

    drain = graceful_shutdown_seconds(Settings(workers=1))
    assert drain == 26  # 15 s request cap + 10 s body deadline + 1
    compose = yaml.safe_load((ROOT / "deploy" / "compose.yaml").read_text())
    assert _grace(compose, "services", "planner", "stop_grace_period") >= drain + 2
    deployment = yaml.safe_load((ROOT / "deploy" / "k8s" / "deployment.yaml").read_text())
    assert _grace(deployment, "spec", "template", "spec", "terminationGracePeriodSeconds") >= drain + 2


def test_sigterm_drains_the_in_flight_plan(server_factory, plan_body):
    with server_factory(GANPLAN_WORKERS="1") as server:
        async def scenario():
            async with httpx.AsyncClient(base_url=server.url, timeout=60) as http:
                slow = {**plan_body, "planner": "rrtstar", "allowed_planning_time": 2.0}
                task = asyncio.create_task(http.post("/v1/plan", json=slow, headers={"X-Request-ID": "drain-1"}))
                for _ in range(100):
                    await asyncio.sleep(0.05)
                    if (await http.get("/readyz")).json().get("in_flight") == 1:
                        break
                await asyncio.sleep(0.3)
                t_term = time.perf_counter()
                server.proc.send_signal(signal.SIGTERM)
                await asyncio.sleep(0.3)
                refused = None
                try:
                    async with httpx.AsyncClient(base_url=server.url, timeout=2) as fresh:
                        refused = (await fresh.get("/healthz")).status_code
                except httpx.TransportError:
                    refused = "refused"
                return await task, t_term, refused

        resp, t_term, refused = asyncio.run(scenario())
        assert resp.status_code == 200, resp.text[:300]  # finished, not cut off
        assert resp.json()["request_id"] == "drain-1"
        assert refused == "refused"  # no new work once draining
        server.proc.wait(timeout=30)
        assert time.perf_counter() - t_term < 26
        assert server.proc.returncode in (0, -signal.SIGTERM)  # uvicorn re-raises the signal once drained
        assert "Traceback" not in server.log(400_000)


# ------------------------------------------------------------------ clients that leave


def _records(server, msg: str) -> list[dict]:
    return [r for r in (json.loads(ln) for ln in server.log(2_000_000).splitlines() if ln.startswith("{"))
            if r.get("msg") == msg]


def test_client_leaving_drops_a_queued_job_and_bounds_a_running_one(server_factory, plan_body):
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_QUEUE_SIZE="2") as server:
        slow = {**plan_body, "planner": "rrtstar", "allowed_planning_time": 1.5}
        quick = {**plan_body, "allowed_planning_time": 0.3}

        async def scenario():
            async with httpx.AsyncClient(base_url=server.url, timeout=60) as http:
                running = asyncio.create_task(http.post("/v1/plan", json=slow, headers={"X-Request-ID": "run-a"}))
                await asyncio.sleep(0.4)
                queued = asyncio.create_task(http.post("/v1/plan", json=slow, headers={"X-Request-ID": "queued-b"}))
                await asyncio.sleep(0.3)
                queued.cancel()  # B's client leaves while B waits for the worker
                await asyncio.gather(queued, return_exceptions=True)
                first = await running
                t0 = time.perf_counter()
                after = await http.post("/v1/plan", json=quick)
                waited = time.perf_counter() - t0
                # a running job whose client leaves
                gone = asyncio.create_task(http.post("/v1/plan", json={**slow, "allowed_planning_time": 1.0},
                                                     headers={"X-Request-ID": "gone-c"}))
                await asyncio.sleep(0.4)
                gone.cancel()
                await asyncio.gather(gone, return_exceptions=True)
                return first, after, waited

        first, after, waited = asyncio.run(scenario())
        assert first.status_code == 200 and after.status_code == 200
        # had the dropped job run, the next one would wait its 1.5 s of RRT* and then its own 0.3 s budget
        assert waited < 1.7, f"the next request waited {waited:.2f} s: the dropped job ran"
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not _records(server, "plan finished after its client left"):
            time.sleep(0.1)
        assert [r["request_id"] for r in _records(server, "queued plan dropped: its client left")] == ["queued-b"]
        (done,) = _records(server, "plan finished after its client left")
        assert done["request_id"] == "gone-c"
        assert done["planning_overrun_ms"] <= 50, done
        assert done["stopped_after_deadline_ms"] <= 150, done  # includes both process hops
        metrics = httpx.get(server.url + "/metrics").text
        assert re.search(r'ganplan_cancelled_total\{stage="queued"\} 1\.0', metrics)
        assert re.search(r'ganplan_cancelled_total\{stage="running"\} 1\.0', metrics)
        lines = [json.loads(ln) for ln in server.log(2_000_000).splitlines() if ln.startswith("{")]
        assert any(r.get("msg") == "request" and r.get("request_id") == "queued-b" and r.get("status") == 499
                   for r in lines)

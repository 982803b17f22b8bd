"""Unit tests of the HTTP layer's parts that need no server: settings, error mapping,
body-cap middleware, the CLI."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from service.api.errors import PROBLEMS, ApiProblem, classify_exception, problem_body
from service.api.middleware import BodySizeLimit
from service.api.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ settings


def test_settings_defaults_and_derived(monkeypatch):
    for key in list(__import__("os").environ):
        if key.startswith("GANPLAN_"):
            monkeypatch.delenv(key)
    s = Settings(workers=3)
    assert (s.host, s.port, s.ort_threads) == ("127.0.0.1", 8000, 1)
    assert s.queue_size == 6 and s.capacity == 9
    assert s.request_timeout == pytest.approx(s.max_planning_time + 5)
    assert s.max_body_bytes == 20 * 1024 * 1024 and s.max_image_pixels == 1920 * 1200
    assert s.token is None and s.resolved_model_path().name == "ganplan.onnx"
    assert Settings().workers >= 1


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("GANPLAN_WORKERS", "2")
    monkeypatch.setenv("GANPLAN_QUEUE_SIZE", "0")
    monkeypatch.setenv("GANPLAN_TOKEN", "abc")
    monkeypatch.setenv("GANPLAN_LOG_LEVEL", "DEBUG")
    monkeypatch.setenv("GANPLAN_MODEL_PATH", str(tmp_path / "m.onnx"))
    monkeypatch.setenv("GANPLAN_MAX_PLANNING_TIME", "3")
    monkeypatch.setenv("GANPLAN_BORDER_REACH", "0")
    s = Settings()
    assert s.border_reach == 0.0
    assert s.workers == 2 and s.queue_size == 0 and s.capacity == 2
    assert s.token_value == "abc" and "abc" not in repr(s)
    assert s.log_level == "debug" and s.request_timeout == 8.0
    assert s.resolved_model_path() == (tmp_path / "m.onnx").resolve()
    monkeypatch.setenv("GANPLAN_TOKEN", "")
    assert Settings().token is None  # empty = auth off


@pytest.mark.parametrize("field, value", [("workers", 0), ("port", 70000), ("queue_size", -1),
                                          ("max_planning_time", 0), ("log_level", "loud"),
                                          ("border_reach", -0.1), ("border_reach", 3.0)])
def test_settings_refuse_bad_values(field, value):
    with pytest.raises(ValidationError) as info:
        Settings(**{field: value})
    assert info.value.errors()[0]["loc"] == (field,)


def test_border_reach_setting_reaches_the_planning_workers():
    """GANPLAN_BORDER_REACH (perception rule 6c) is handed to every worker's perception settings."""
    from service.api.metrics import Metrics
    from service.api.pool import PlannerPool

    s = Settings(workers=1, border_reach=0.25)
    pool = PlannerPool(s, Metrics(), s.resolved_model_path())
    assert pool.config.border_reach == 0.25
    assert Settings(workers=1).border_reach == 0.9  # on by default


@pytest.mark.parametrize("field", ["escape_start", "overlap"])
def test_boolean_settings_reach_the_planning_workers(monkeypatch, field):
    """GANPLAN_ESCAPE_START (service.escape) and GANPLAN_OVERLAP (PipelineConfig.overlap) are on by default and
    handed to every worker's pipeline; a value that is not a boolean is refused."""
    from service.api.metrics import Metrics
    from service.api.pool import PlannerPool

    assert getattr(Settings(workers=1), field) is True
    monkeypatch.setenv(f"GANPLAN_{field.upper()}", "false")
    s = Settings(workers=1)
    assert getattr(s, field) is False
    assert getattr(PlannerPool(s, Metrics(), s.resolved_model_path()).config, field) is False
    with pytest.raises(ValidationError):
        Settings(workers=1, **{field: "sometimes"})


def test_check_threads_setting_reaches_the_workers_and_is_shared_among_running_plans():
    """GANPLAN_CHECK_THREADS (0: one per core) is each worker's most; a plan gets its share of it among the
    plans running when it starts."""
    from service.api.metrics import Metrics
    from service.api.pool import PlannerPool, check_threads_share

    assert 1 <= Settings(workers=1).check_threads <= 8
    s = Settings(workers=2, check_threads=4)
    assert PlannerPool(s, Metrics(), s.resolved_model_path()).config.check_threads == 4
    assert [check_threads_share(4, n) for n in (1, 2, 3, 4, 5)] == [4, 2, 1, 1, 1]
    assert check_threads_share(1, 1) == 1 and check_threads_share(2, 0) == 2
    for bad in (-1, 9, "many"):
        with pytest.raises(ValidationError):
            Settings(workers=1, check_threads=bad)


def _camera() -> dict:
    from service.camera import DEFAULT_CAMERA

    return DEFAULT_CAMERA.to_dict()


def test_settings_camera_unset_file_and_inline(monkeypatch, tmp_path):
    monkeypatch.delenv("GANPLAN_CAMERA", raising=False)
    assert Settings().camera is None
    monkeypatch.setenv("GANPLAN_CAMERA", "  ")
    assert Settings().camera is None  # empty = unset
    monkeypatch.setenv("GANPLAN_CAMERA", json.dumps(_camera()))
    inline = Settings().camera
    assert inline.camera == _camera() and inline.source == "inline JSON"
    assert inline.describe() == "GANPLAN_CAMERA inline JSON"
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(_camera()))
    monkeypatch.setenv("GANPLAN_CAMERA", str(path))
    from_file = Settings().camera
    assert from_file.camera == _camera() and from_file.source == f"file {path}"
    assert Settings(camera=_camera()).camera.camera == _camera()  # a dict (e.g. from code) is inline JSON


def _bad(change) -> str:
    cam = _camera()
    change(cam)
    return json.dumps(cam)


@pytest.mark.parametrize("value, reason", [
    (_bad(lambda c: c["pose"].update(orientation=[0.0, 0.0, 0.0, 2.0])), "unit quaternion"),
    (_bad(lambda c: c["pose"].update(orientation=[0.0, 0.0, 0.0, 1.004])), "unit quaternion"),  # Camera's check
    (_bad(lambda c: c.update(k=c["k"][:8])), "k: List should have at least 9 items"),
    (_bad(lambda c: c["k"].__setitem__(0, -1.0)), "focal lengths"),
    (_bad(lambda c: c.update(width=0)), "width"),
    (_bad(lambda c: c.pop("pose")), "pose: Field required"),
    ('{"width": 640, "height": 480, "k": [NaN, 0, 320, 0, 600, 240, 0, 0, 1], '
     '"pose": {"position": [0, 0, 1], "orientation": [0, 0, 0, 1]}}', "k.0: Input should be a finite number"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "must be a JSON object"),
    ("/nonexistent/camera.json", "no such file /nonexistent/camera.json"),
], ids=["quaternion-2", "quaternion-1.004", "k-8", "fx-negative", "width-0", "no-pose", "nan", "not-json",
        "not-object", "missing-file"])
def test_settings_refuse_bad_camera(monkeypatch, value, reason):
    monkeypatch.setenv("GANPLAN_CAMERA", value)
    with pytest.raises(ValidationError) as info:
        Settings()
    (err,) = info.value.errors()
    assert err["loc"] == ("camera",) and reason in str(err["ctx"]["error"]), err


# -------------------------------------------------------------------- errors


def test_problem_table_and_body():
    for code, (status, title) in PROBLEMS.items():
        assert 400 <= status < 600 and title
    body = problem_body("overloaded", None, "rid-1")
    assert body == {"type": "urn:ganplan:problem:overloaded", "title": "Service overloaded", "status": 503,
                    "detail": "Service overloaded", "code": "overloaded", "request_id": "rid-1"}
    with pytest.raises(KeyError):
        ApiProblem("no_such_code")


def test_classify_exception_bad_input_vs_bugs():
    from service.camera import NO_CAMERA, CameraError, CameraSizeMismatch, NoCameraError
    from service.codec import CodecError
    from service.perception import BadFrame
    from service.robot import InvalidRobotState, JointLimitError, load_robot

    assert classify_exception(CodecError("x", "rgb.data", "bad_base64")).loc == ("body", "rgb", "data")
    lim = classify_exception(JointLimitError("goal_state: joint right_s0 = 9 rad is outside"))
    assert lim.code == "joint_out_of_limits" and lim.loc == ("body", "goal_state", "position")
    assert classify_exception(InvalidRobotState("start_state: expected 7")).loc == ("body", "start_state", "position")
    assert classify_exception(BadFrame("no depth")).code == "bad_frame"
    assert classify_exception(CameraError("bad k")).code == "bad_camera"
    no_camera = classify_exception(NoCameraError(NO_CAMERA))
    assert no_camera.code == "no_camera" and no_camera.loc == ("body", "camera") and "GANPLAN_CAMERA" in no_camera.detail
    assert classify_exception(CameraSizeMismatch("images are 320x240")).code == "size_mismatch"
    # Decided by the exception's type, never by where it was raised: a caller-fault type raised by service code
    # is bad input ...
    with pytest.raises(InvalidRobotState) as info:
        load_robot().validate(np.zeros(3), what="start state")
    assert type(info.value) is InvalidRobotState
    bad = classify_exception(info.value)
    assert (bad.code, bad.loc) == ("invalid_robot_state", ("body", "start_state", "position"))
    # ... while a plain ValueError is a bug (500, its message not echoed), raised by service code ...
    from service.planner import PlanSettings

    with pytest.raises(ValueError, match="time_limit") as info:
        PlanSettings(time_limit=0.0)
    assert type(info.value) is ValueError
    failure = classify_exception(info.value)
    assert failure.code == "internal_error" and "time_limit" not in failure.detail
    # ... or by a library
    with pytest.raises(ValueError, match="reshape") as info:
        np.zeros(3).reshape(2, 2)
    failure = classify_exception(info.value)
    assert failure.code == "internal_error" and "reshape" not in failure.detail
    assert classify_exception(RuntimeError("boom")).code == "internal_error"


# ---------------------------------------------------------------- middleware


async def _echo_app(scope, receive, send):
    body = b""
    while True:
        msg = await receive()
        body += msg.get("body", b"")
        if not msg.get("more_body"):
            break
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": str(len(body)).encode()})


def _call(app, chunks, headers=()):
    sent = []
    messages = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]

    async def receive():
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(msg):
        sent.append(msg)

    scope = {"type": "http", "method": "POST", "path": "/", "headers": list(headers), "state": {}}
    asyncio.run(app(scope, receive, send))
    return sent[0]["status"], b"".join(m.get("body", b"") for m in sent[1:])


def test_body_limit_streaming_and_content_length():
    app = BodySizeLimit(_echo_app, max_bytes=100)
    assert _call(app, [b"a" * 60, b"b" * 40]) == (200, b"100")
    status, body = _call(app, [b"a" * 60, b"b" * 41])
    assert status == 413 and json.loads(body)["code"] == "body_too_large"
    status, _ = _call(app, [b""], headers=[(b"content-length", b"101")])
    assert status == 413


# ----------------------------------------------------------------------- cli


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})


def test_cli_serve_help_lists_every_option():
    out = _cli("serve", "--help")
    assert out.returncode == 0
    for flag in ("--host", "--port", "--workers", "--queue-size", "--model-path", "--ort-threads",
                 "--max-body-bytes", "--max-image-pixels", "--max-planning-time", "--request-timeout",
                 "--log-level", "--token-file", "--camera", "GANPLAN_WORKERS", "GANPLAN_TOKEN", "GANPLAN_CAMERA"):
        assert flag in out.stdout, flag


def test_cli_serve_refuses_missing_model_and_bad_settings(tmp_path):
    out = _cli("serve", "--model-path", str(tmp_path / "none.onnx"))
    assert out.returncode == 2 and "model file not found" in out.stderr
    out = _cli("serve", "--workers", "0")
    assert out.returncode == 2 and "workers" in out.stderr
    assert out.stderr.strip().count("\n") == 0 and "GANPLAN_WORKERS (--workers)" in out.stderr


def test_cli_other_subcommands_delegate():
    out = _cli("--help")
    assert out.returncode == 0 and all(c in out.stdout for c in ("serve", "plan", "bench", "check"))
    # each subcommand reaches its own module's parser (its prog name in the usage line), --help included
    for name in ("plan", "check"):
        out = _cli(name, "--help")
        assert out.returncode == 0 and f"usage: ganplan {name}" in out.stdout, (name, out.stdout[:300], out.stderr)
    out = _cli("bench", "--help")
    assert out.returncode == 0 and out.stdout.startswith("usage: ganplan bench {"), out.stdout[:300]


def test_cli_subcommand_missing_from_the_build_is_one_line(monkeypatch, capsys):
    from service import cli

    monkeypatch.setitem(cli._DELEGATED, "plan", ("service.cli_no_such_module", "plan one problem"))
    assert cli.main(["plan", "--whatever"]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "ganplan plan: not available in this build" in err, err

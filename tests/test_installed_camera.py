"""The installed camera (GANPLAN_CAMERA) against real ``ganplan serve`` processes over HTTP.

A request without ``camera`` is perceived from the service's installed camera; a
service without one answers 422 ``no_camera`` (never the training camera,
silently); ``GET /v1/model`` shows the camera in force; a bad GANPLAN_CAMERA stops
start-up with one line. The default test servers (tests/conftest.py) install the
training camera inline; the file server below installs one that looks away from
the robot, so the same frame gives a different answer only if that camera is used.
"""

from __future__ import annotations

import copy
import io
import json
import os
import subprocess
import sys

import httpx
import numpy as np
import pytest
from PIL import Image

from ganplan_client.models import ModelCard, PlanResponse

from .conftest import ROOT, empty_frame, free_port, installed_camera, make_body

PROBLEM = "application/problem+json"
#: A wall 3 m in front of the camera: from the training pose it cuts through the arm's start and goal.
WALL_3M = np.full((480, 640), 3000, np.uint16)
BLOCKED = {"START_STATE_IN_COLLISION", "GOAL_IN_COLLISION"}


def away_camera() -> dict:
    """A 640x480 camera at the training camera's place, looking away from the robot (+x)."""
    from service.camera import look_at, realsense_d435

    return realsense_d435(640, 480, look_at(np.array([3.5, -0.7, 1.35]), np.array([6.5, -0.9, 1.35]))).to_dict()


def _problem(resp: httpx.Response, status: int, code: str) -> dict:
    assert resp.status_code == status, resp.text[:600]
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["code"] == code and body["status"] == status, body
    assert "Traceback" not in resp.text
    return body


def _plan(resp: httpx.Response) -> PlanResponse:
    assert resp.status_code == 200, resp.text[:600]
    return PlanResponse.model_validate_json(resp.content)


def _wall_body(**fields) -> dict:
    rgb, _ = empty_frame()
    return make_body(rgb, WALL_3M, **{"allowed_planning_time": 2.0, **fields})


# ---------------------------------------------------------------- no camera installed


def test_no_installed_camera_request_without_camera_is_422(server_factory, plan_body):
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_CAMERA="") as srv, \
            httpx.Client(base_url=srv.url, timeout=60) as http:
        card = ModelCard.model_validate(http.get("/v1/model").json())
        assert card.installed_camera is None and card.installed_camera_source is None
        assert card.camera  # the training camera is still on the card, as information only
        body = _problem(http.post("/v1/plan", json=plan_body), 422, "no_camera")
        detail = body["detail"]
        assert "no camera" in detail and "GANPLAN_CAMERA" in detail and "send `camera`" in detail
        assert body["errors"][0]["loc"] == ["body", "camera"]
        # multipart: the same rule
        rgb, depth = empty_frame()
        files = {}
        for name, arr in (("rgb", rgb), ("depth", depth)):
            buf = io.BytesIO()
            Image.fromarray(arr).save(buf, format="PNG")
            files[name] = (f"{name}.png", buf.getvalue(), "image/png")
        meta = json.dumps({k: v for k, v in plan_body.items() if k not in ("rgb", "depth")})
        _problem(http.post("/v1/plan", data={"request": meta}, files=files), 422, "no_camera")
        # only the missing camera is refused: the same request with its camera plans
        ok = _plan(http.post("/v1/plan", json={**plan_body, "camera": installed_camera()}))
        assert ok.error_code.name == "SUCCESS"
    assert "no installed camera" in srv.log(tail=10**7)


# ---------------------------------------------------------------- installed inline (the default test server)


def test_installed_camera_inline_is_used_and_shown(live_server, plan_body):
    with httpx.Client(base_url=live_server, timeout=60) as http:
        card = ModelCard.model_validate(http.get("/v1/model").json())
        assert card.installed_camera == installed_camera()
        assert card.installed_camera_source == "GANPLAN_CAMERA inline JSON"
        assert "camera" not in plan_body
        assert _plan(http.post("/v1/plan", json=plan_body)).error_code.name == "SUCCESS"
        # seen from the installed (training-pose) camera, a wall 3 m away is in the arm's way
        walled = _plan(http.post("/v1/plan", json=_wall_body()))
        assert walled.error_code.name in BLOCKED, walled.error_code


def test_image_size_not_the_installed_cameras_is_422(live_server):
    rgb, depth = empty_frame(240, 320)
    with httpx.Client(base_url=live_server, timeout=60) as http:
        body = _problem(http.post("/v1/plan", json=make_body(rgb, depth)), 422, "size_mismatch")
    assert "installed camera" in body["detail"] and "640x480" in body["detail"] and "320x240" in body["detail"]


# ---------------------------------------------------------------- installed from a file


def test_installed_camera_from_file_is_used_and_shown(server_factory, tmp_path):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(away_camera(), indent=2))
    with server_factory(GANPLAN_WORKERS="1", GANPLAN_CAMERA=str(path)) as srv, \
            httpx.Client(base_url=srv.url, timeout=60) as http:
        card = ModelCard.model_validate(http.get("/v1/model").json())
        assert card.installed_camera == away_camera()
        assert card.installed_camera_source == f"GANPLAN_CAMERA file {path}"
        assert card.camera != card.installed_camera  # the training camera is reported apart
        # the same frame, seen from the installed camera: it looks away from the robot, so the wall is far from
        # the arm (start and goal are not refused), and it shows nothing of the arm's workspace, so no motion
        # through it is known to be free (space out of view is unseen space): no path, not a wrong one
        away = _plan(http.post("/v1/plan", json=_wall_body(allowed_planning_time=0.3)))
        assert away.error_code.name in {"PLANNING_FAILED", "TIMED_OUT"}, away.error_code
        # a request's own camera still wins over the installed one
        own = _plan(http.post("/v1/plan", json=_wall_body(camera=installed_camera())))
        assert own.error_code.name in BLOCKED, own.error_code


# ---------------------------------------------------------------- a bad GANPLAN_CAMERA stops start-up


def _bad_quaternion() -> str:
    cam = copy.deepcopy(installed_camera())
    cam["pose"]["orientation"] = [0.0, 0.0, 0.0, 2.0]
    return json.dumps(cam)


def _k_of_8() -> str:
    cam = copy.deepcopy(installed_camera())
    cam["k"] = cam["k"][:8]
    return json.dumps(cam)


BAD_CAMERAS = {
    "non-unit quaternion": (_bad_quaternion, "unit quaternion"),
    "k of 8 numbers": (_k_of_8, "k: List should have at least 9 items"),
    "missing file": (lambda: "/nonexistent/ganplan/camera.json", "no such file /nonexistent/ganplan/camera.json"),
    "not JSON": (lambda: "{width: 640", "not valid JSON"),
}


@pytest.mark.parametrize("case", list(BAD_CAMERAS), ids=list(BAD_CAMERAS))
def test_bad_installed_camera_stops_start_up_with_one_line(case, model_path):
    value, reason = BAD_CAMERAS[case]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "GANPLAN_HOST": "127.0.0.1", "GANPLAN_PORT": str(free_port()),
           "GANPLAN_MODEL_PATH": str(model_path), "GANPLAN_WORKERS": "1", "GANPLAN_CAMERA": value()}
    proc = subprocess.run([sys.executable, "-m", "service.cli", "serve"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("ganplan serve: invalid setting GANPLAN_CAMERA (--camera): "), lines[0]
    assert reason in lines[0], lines[0]
    assert "Traceback" not in proc.stderr and "serving" not in proc.stdout  # it never started listening

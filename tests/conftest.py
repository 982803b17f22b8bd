"""Shared fixtures: a REAL uvicorn server (``ganplan serve`` in a subprocess) and request bodies.

    model_path      the model the servers load: $GANPLAN_MODEL_PATH, else the shipped
                    service/models/ganplan.onnx, else a tiny untrained generator exported
                    to a temp dir (card matching the robot and the training camera)
    live_server     base URL of one session-wide server (2 workers) on a free loopback port,
                    started once, ready (/readyz 200) before the first test, stopped at the end
    server_factory  ``with server_factory(GANPLAN_WORKERS="1", ...) as srv:`` more servers
                    with their own settings (srv.url, srv.pid, srv.log())
                    Every test server has an installed camera (GANPLAN_CAMERA, inline JSON):
                    installed_camera(), the training camera at 640x480, so requests without
                    `camera` are perceived from it; ``GANPLAN_CAMERA=""`` gives a server without one.
    plan_body       a small valid JSON request (dict): empty 640x480 frame, START -> GOAL
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from benchmarks._server import LocalServer, ServerError, free_port, start_server, stop_server, wait_ready

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODEL = ROOT / "service" / "models" / "ganplan.onnx"
READY_TIMEOUT = float(os.environ.get("GANPLAN_TEST_READY_TIMEOUT", "240"))

#: A start and goal in free space for the default camera's empty workspace (radians).
START = (0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0)
GOAL = (0.6, -0.3, 0.2, 1.0, -0.2, 0.9, 0.3)


def installed_camera() -> dict:
    """The test servers' installed camera (GANPLAN_CAMERA): the training camera, 640x480, as on the wire."""
    from service.camera import DEFAULT_CAMERA

    return DEFAULT_CAMERA.to_dict()


# ----------------------------------------------------------------------- model


def export_tiny_model(path: Path, seed: int = 0) -> Path:
    """An untrained linear generator (tests/tiny_model.py) with a card for this robot and the training camera."""
    import onnx

    from service import encoding
    from service.camera import DEFAULT_CAMERA, DEFAULT_DEPTH_RANGE
    from service.inference import ModelCard
    from service.robot import load_robot

    from .tiny_model import linear_generator

    robot = load_robot()
    card = ModelCard(
        name="ganplan-test-tiny",
        version="0.0.0-test",
        joint_names=tuple(robot.joint_names),
        joint_limits=tuple(map(tuple, np.asarray(robot.joint_limits, float).tolist())),
        k=encoding.EXEMPLAR_ROWS,
        camera=DEFAULT_CAMERA.to_dict(),
        depth_range=tuple(DEFAULT_DEPTH_RANGE),
        dataset={"digest": "none", "size": 0},
        metrics={"note": "untrained, for tests"},
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(linear_generator(card, seed=seed, scale=0.01), str(path))
    return path


@pytest.fixture(scope="session")
def model_path(tmp_path_factory) -> Path:
    env = os.environ.get("GANPLAN_MODEL_PATH")
    if env:
        return Path(env)
    if SHIPPED_MODEL.is_file():
        return SHIPPED_MODEL
    return export_tiny_model(tmp_path_factory.mktemp("model") / "tiny.onnx")


# ---------------------------------------------------------------------- server


Server = LocalServer  # url, proc, pid, log(tail), worker_pids()


@contextlib.contextmanager
def run_server(model: Path, log_dir: Path, **env: str) -> Iterator[Server]:
    """``python -m service.cli serve`` with GANPLAN_* ``env`` (benchmarks._server, as the benchmarks start
    theirs); yields once /readyz answers 200; fails the test with the server's log otherwise."""
    port = free_port()
    env = {"GANPLAN_MODEL_PATH": str(model), "GANPLAN_CAMERA": json.dumps(installed_camera()), **env}
    server = start_server(log_dir / f"server-{port}.log", port=port, **env)
    try:
        try:
            wait_ready(server, READY_TIMEOUT)
        except ServerError as exc:
            pytest.fail(f"{str(exc).split(':')[0]}:\n{server.log(6000)}")
        yield server
    finally:
        stop_server(server, timeout=30)


@pytest.fixture(scope="session")
def server_factory(model_path, tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("server-logs")

    def factory(**env: str):
        return run_server(model_path, log_dir, **env)

    return factory


@pytest.fixture(scope="session")
def live_server(server_factory) -> Iterator[str]:
    with server_factory(GANPLAN_WORKERS=os.environ.get("GANPLAN_TEST_WORKERS", "2")) as server:
        yield server.url


# -------------------------------------------------------------------- requests


def png_b64(arr: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="PNG", compress_level=1)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def npy_b64(arr: np.ndarray) -> str:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def empty_frame(h: int = 480, w: int = 640) -> tuple[np.ndarray, np.ndarray]:
    """A workspace with nothing in reach: grey image, a wall 4 m away (uint16 mm; in sensor
    range, outside the arm's workspace)."""
    return np.full((h, w, 3), 90, np.uint8), np.full((h, w), 4000, np.uint16)


def make_body(rgb: np.ndarray, depth: np.ndarray, start=START, goal=GOAL, **fields) -> dict:
    depth_img = ({"encoding": "png16_mm", "data": png_b64(depth)} if depth.dtype == np.uint16
                 else {"encoding": "npy_f32_m", "data": npy_b64(depth)})
    body = {
        "start_state": {"position": list(map(float, start))},
        "goal_state": {"position": list(map(float, goal))},
        "rgb": {"encoding": "png", "data": png_b64(rgb)},
        "depth": depth_img,
        "planner": "rrtconnect",
        "allowed_planning_time": 5.0,
        "seed": 1,
    }
    body.update(fields)
    return body


@pytest.fixture(scope="session")
def plan_body() -> dict:
    """A small valid request (PNG rgb, png16_mm depth; ~10 kB). Copy before changing it."""
    return make_body(*empty_frame())

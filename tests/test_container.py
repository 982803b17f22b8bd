"""The serving image, built and run for real with podman (scripts/container_build.sh).

Builds the image (a local debootstrap base unless BASE_IMAGE is set), starts one
container on 127.0.0.1, plans one request through it with the client, checks it runs
as non-root without torch and that its HEALTHCHECK passes, then removes that
container (and only that one). Without podman: installed via apt-get in CI as root
(CI=true), otherwise skipped.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from ganplan_client import Client, MoveItErrorCode

from .conftest import free_port, installed_camera

pytestmark = [pytest.mark.container, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "container_build.sh"
SAMPLE = ROOT / "examples" / "sample_frame.npz"
SHIPPED_MODEL = ROOT / "service" / "models" / "ganplan.onnx"


def _sh(*args: str, timeout: float = 60, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "HOST_PYTHON": sys.executable}
    proc = subprocess.run(
        ["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, env=env
    )
    if check and proc.returncode != 0:
        pytest.fail(f"container_build.sh {' '.join(args)} failed ({proc.returncode}):\n"
                    f"{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
    return proc


def _ensure_podman() -> None:
    if shutil.which("podman"):
        return
    if os.environ.get("CI") == "true" and os.geteuid() == 0:
        subprocess.run(["apt-get", "update", "-qq"], check=True, timeout=600)
        subprocess.run(
            ["apt-get", "install", "-y", "-qq", "podman", "buildah", "runc", "debootstrap"],
            check=True, timeout=1200, env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"},
        )
        return
    pytest.skip("podman is not installed (apt-get install podman buildah runc debootstrap; "
                "CI=true as root installs it)")


@pytest.fixture(scope="module")
def image() -> dict:
    _ensure_podman()
    if not os.environ.get("BASE_IMAGE"):
        if os.geteuid() != 0 or not shutil.which("debootstrap"):
            pytest.skip("no BASE_IMAGE given and no root + debootstrap to make a local base")
        _sh("base", timeout=1200)
    t0 = time.monotonic()
    _sh("build", timeout=1800)
    build_s = time.monotonic() - t0
    size = int(_sh("size").stdout.strip())
    print(f"\nimage built in {build_s:.0f} s, size {size / 1e6:.0f} MB")
    return {"build_s": build_s, "size": size}


@pytest.fixture(scope="module")
def container(image, model_path):
    name = f"ganplan-test-{uuid.uuid4().hex[:8]}"
    port = free_port()
    # the installed camera (inline JSON): requests without `camera` are perceived from it
    extra: list[str] = ["-e", f"GANPLAN_CAMERA={json.dumps(installed_camera())}"]
    if Path(model_path).resolve() != SHIPPED_MODEL.resolve():
        # no model shipped in service/models yet: serve the test model (tests/conftest.py)
        extra += ["-v", f"{Path(model_path).resolve()}:/models/model.onnx:ro",
                  "-e", "GANPLAN_MODEL_PATH=/models/model.onnx"]
    _sh("run", name, str(port), *extra)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 180
        with Client(url, timeout=5, max_retries=0) as client:
            while not client.ready():
                state = _sh("podman", "inspect", "--format", "{{.State.Status}}", name).stdout.strip()
                if state != "running" or time.monotonic() > deadline:
                    logs = _sh("podman", "logs", "--tail", "60", name, check=False)
                    pytest.fail(f"container {state}, not ready:\n{logs.stdout}\n{logs.stderr}")
                time.sleep(1)
        yield {"name": name, "url": url}
    finally:
        _sh("rm", name, check=False)


def _frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    with np.load(SAMPLE) as f:  # shipped with the repository: a missing file is a failure
        return f["rgb"], f["depth"].astype(np.float32), f["start"], f["goal"]


def test_image_plans_through_client(container):
    rgb, depth, start, goal = _frame()
    with Client(container["url"], timeout=60) as client:
        assert client.health().status
        card = client.model()
        result = client.plan(rgb, depth, start, goal, time=5.0, seed=1)  # no camera: the installed one
    assert len(card.joint_names) == 7
    assert card.installed_camera == installed_camera()
    assert result.error_code is MoveItErrorCode.SUCCESS, result.response
    assert result.ok and result.positions.shape[1] == 7
    assert np.allclose(result.positions[0], start, atol=1e-6)
    assert np.allclose(result.positions[-1], goal, atol=1e-6)


def test_runs_as_non_root_without_torch(container):
    uid = _sh("podman", "exec", container["name"], "id", "-u").stdout.strip()
    assert uid.isdigit() and int(uid) != 0
    probe = "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is not None)"
    assert _sh("podman", "exec", container["name"], "python3", "-c", probe, check=False).returncode == 0


def test_healthcheck_configured_and_passing(container):
    hc = _sh("podman", "image", "inspect", "--format", "{{json .Config.Healthcheck}}",
             os.environ.get("GANPLAN_IMAGE", "localhost/ganplan:dev")).stdout
    assert "/healthz" in hc, hc
    assert _sh("podman", "healthcheck", "run", container["name"], check=False).returncode == 0

"""Example robot controller for deploy/compose.yaml: wait until the planner is ready, plan
with the GANPlan client in a loop, then pretend to execute the path (sleep along its time
stamps).

It waits for ``/readyz`` itself (CONTROLLER_READY_TIMEOUT seconds, default 300) rather
than trusting the orchestrator: compose's ``depends_on: service_healthy`` is skipped by
podman-compose on podman < 4.6, container health checks need systemd timers under podman,
and Kubernetes has no start order at all.

Reads the frame from $GANPLAN_FRAME (an .npz with rgb, depth, start, goal and
optionally the camera that took it, as examples/sample_frame.npz) or, without
one, makes an empty-workspace frame. A frame without its own camera is perceived
from the planner's installed camera (GANPLAN_CAMERA, deploy/camera.json in
compose); the controller refuses to run when the planner has none.
The frame shows the arm at its start state (the service self-filters the robot at the
request's start state), so every plan goes from the frame's start to its goal; a real
controller takes a new frame after each motion.
Environment: GANPLAN_URL, GANPLAN_TOKEN, GANPLAN_TIMEOUT (see ganplan_client),
CONTROLLER_PERIOD (seconds between plans, default 2), CONTROLLER_ITERATIONS (0 = forever;
N = plan N times, then exit 0 if every plan succeeded, 1 otherwise),
CONTROLLER_READY_TIMEOUT (seconds to wait for /readyz; exit 3 after it),
CONTROLLER_EXECUTE_MAX (longest pretended execution of one path, seconds, default 5),
CONTROLLER_PLANNING_TIME (allowed_planning_time per plan, seconds, default 1; RRT answers at
its first path, so a larger budget only matters on a loaded machine).
SIGTERM stops it between two steps (exit 0).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from ganplan_client import Client, GanplanError

log = logging.getLogger("controller")


def load_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict | None]:
    """rgb, depth (float32 m), start, goal, and the frame's camera (None: the planner's installed one)."""
    path = Path(os.environ.get("GANPLAN_FRAME", "/examples/sample_frame.npz"))
    if path.is_file():
        with np.load(path) as f:
            camera = json.loads(str(f["camera"])) if "camera" in f.files else None
            return f["rgb"], f["depth"].astype(np.float32), f["start"], f["goal"], camera
    log.warning("no frame at %s: using an empty workspace (a far wall 4.2 m from the camera)", path)
    rgb = np.full((480, 640, 3), 90, np.uint8)
    depth = np.full((480, 640), 4.2, np.float32)
    start = np.array([0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0])
    goal = np.array([0.6, -0.3, 0.2, 1.0, -0.2, 0.9, 0.3])
    return rgb, depth, start, goal, None


def wait_ready(client: Client, timeout: float) -> float:
    """Poll ``/readyz`` once a second until it answers 200; the seconds waited. Exit 3 after ``timeout``."""
    t0 = time.monotonic()
    log.info("waiting for planner %s to be ready (up to %.0f s)", client.base_url, timeout)
    while not client.ready():
        if time.monotonic() - t0 > timeout:
            log.error("planner %s not ready after %.0f s", client.base_url, timeout)
            sys.exit(3)
        time.sleep(1.0)
    return time.monotonic() - t0


def _stop(signum, frame) -> None:  # noqa: ARG001
    log.info("SIGTERM: stopping")
    sys.exit(0)


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    signal.signal(signal.SIGTERM, _stop)  # PID 1 in a container: without a handler SIGTERM is ignored
    period = float(os.environ.get("CONTROLLER_PERIOD", "2"))
    iterations = int(os.environ.get("CONTROLLER_ITERATIONS", "0"))
    ready_timeout = float(os.environ.get("CONTROLLER_READY_TIMEOUT", "300"))
    execute_max = float(os.environ.get("CONTROLLER_EXECUTE_MAX", "5"))
    budget = float(os.environ.get("CONTROLLER_PLANNING_TIME", "1"))
    rgb, depth, start, goal, camera = load_frame()
    with Client() as client:
        waited = wait_ready(client, ready_timeout)
        card = client.model()
        log.info("planner %s ready after %.1f s, model %s %s", client.base_url, waited, card.name, card.version)
        if camera is None and card.installed_camera is None:
            log.error("the frame has no camera and the planner has no installed camera: set GANPLAN_CAMERA on the "
                      "planner (deploy/camera.json in compose, the ganplan-camera ConfigMap in k8s)")
            sys.exit(2)
        log.info("camera: %s", "the frame's own" if camera is not None else card.installed_camera_source)
        i = ok = 0
        while iterations == 0 or i < iterations:
            i += 1
            try:
                result = client.plan(rgb, depth, start, goal, camera=camera, time=budget, seed=i)
            except GanplanError as exc:
                log.error("plan %d failed: %s", i, exc)
                time.sleep(period)
                continue
            if not result.ok:
                log.warning("plan %d: %s", i, result.error_code.name
                            if hasattr(result.error_code, "name") else result.error_code)
                time.sleep(period)
                continue
            duration = float(result.times[-1]) if result.times is not None else 1.0
            log.info("plan %d: %d waypoints, %.2f rad, planned in %.3f s (total %.3f s); executing %.1f s",
                     i, len(result.positions), result.path_length or 0.0, result.planning_time,
                     result.timings.get("total", float("nan")), duration)
            ok += 1
            time.sleep(min(duration, execute_max))  # pretend to execute
            time.sleep(period)
    log.info("done: %d of %d plans succeeded", ok, i)
    sys.exit(0 if ok == i else 1)


if __name__ == "__main__":
    main()

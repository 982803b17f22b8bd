"""Example robot controller for deploy/compose.yaml: plan with the GANPlan client in a
loop, then pretend to execute the path (sleep along its time stamps).

Reads the frame from $GANPLAN_FRAME (an .npz with rgb, depth, start, goal and
optionally the camera that took it, as examples/sample_frame.npz) or, without
one, makes an empty-workspace frame. A frame without its own camera is perceived
from the planner's installed camera (GANPLAN_CAMERA, deploy/camera.json in
compose); the controller refuses to run when the planner has none.
Environment: GANPLAN_URL, GANPLAN_TOKEN, GANPLAN_TIMEOUT (see ganplan_client),
CONTROLLER_PERIOD (seconds between plans, default 2), CONTROLLER_ITERATIONS (0 = forever).
"""

from __future__ import annotations

import json
import logging
import os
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


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    period = float(os.environ.get("CONTROLLER_PERIOD", "2"))
    iterations = int(os.environ.get("CONTROLLER_ITERATIONS", "0"))
    rgb, depth, start, goal, camera = load_frame()
    with Client() as client:
        card = client.model()
        log.info("planner %s ready, model %s %s", client.base_url, card.name, card.version)
        if camera is None and card.installed_camera is None:
            log.error("the frame has no camera and the planner has no installed camera: set GANPLAN_CAMERA on the "
                      "planner (deploy/camera.json in compose, the ganplan-camera ConfigMap in k8s)")
            sys.exit(2)
        log.info("camera: %s", "the frame's own" if camera is not None else card.installed_camera_source)
        i = 0
        while iterations == 0 or i < iterations:
            i += 1
            a, b = (start, goal) if i % 2 else (goal, start)  # go back and forth
            try:
                result = client.plan(rgb, depth, a, b, camera=camera, time=1.0, seed=i)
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
            time.sleep(min(duration, 5.0))  # pretend to execute
            time.sleep(period)


if __name__ == "__main__":
    main()

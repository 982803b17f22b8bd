"""Plan one path with the GANPlan client from the sample RGB-D frame.

    make serve                                  # terminal 1: the service on 127.0.0.1:8000
    .venv/bin/python examples/client_example.py # terminal 2 (GANPLAN_URL / GANPLAN_TOKEN to change)

The frame is examples/sample_frame.npz: rgb (480, 640, 3) uint8, depth (480, 640)
float32 metres, start and goal (7,) radians, and the camera that took it (JSON: width,
height, k, pose), which is sent with the request. Pass another .npz as the first
argument; without a `camera` entry the service's installed camera (GANPLAN_CAMERA) is
used, and a service without one refuses the request (422).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ganplan_client import Client, GanplanError

FRAME = Path(__file__).with_name("sample_frame.npz")


def main(argv: list[str]) -> int:
    path = Path(argv[1]) if len(argv) > 1 else FRAME
    if not path.is_file():
        print(f"no sample frame at {path}: it ships with the repository as "
              "examples/sample_frame.npz (keys rgb, depth, start, goal); pass another .npz as argument",
              file=sys.stderr)
        return 2
    with np.load(path) as f:
        rgb, depth, start, goal = f["rgb"], f["depth"], f["start"], f["goal"]
        camera = json.loads(str(f["camera"])) if "camera" in f.files else None
    print(f"frame {path.name}: rgb {rgb.shape} {rgb.dtype}, depth {depth.shape} {depth.dtype}, "
          f"camera {'from the frame' if camera else 'the service installed one (GANPLAN_CAMERA)'}")

    try:
        with Client() as client:
            if not client.ready():
                print(f"service at {client.base_url} is not ready (start it with `make serve`)",
                      file=sys.stderr)
                return 1
            card = client.model()
            print(f"model {card.name} {card.version} at {client.base_url}")
            if camera is None and card.installed_camera is None:
                print("the frame has no camera and the service has no installed camera: set GANPLAN_CAMERA "
                      "on the service, or add a 'camera' entry to the .npz", file=sys.stderr)
                return 2
            result = client.plan(rgb, depth, start, goal, camera=camera, planner="rrt", sampler="learned",
                                 time=2.0, seed=0)
    except GanplanError as exc:
        print(f"request failed: {exc}", file=sys.stderr)
        return 1

    code = getattr(result.error_code, "name", result.error_code)
    print(f"result: {code} (request {result.request_id})")
    if result.ok:
        np.set_printoptions(precision=3, suppress=True)
        print(f"path: {len(result.positions)} waypoints, {result.path_length:.3f} rad, joints {result.joint_names}")
        for i, q in enumerate(result.positions):
            t = f"t={result.times[i]:6.3f} s " if result.times is not None else ""
            print(f"  {i:3d} {t}{q}")
    if result.stats is not None:
        s = result.stats
        print(f"sampler: {s.sampler}, exemplars {s.exemplars}, level reached {s.level_reached}/{s.levels}, "
              f"fell back {s.fell_back}, learned/uniform/goal samples "
              f"{s.learned_samples}/{s.uniform_samples}/{s.goal_samples}")
    print(f"planning time {result.planning_time:.3f} s; timings (s): "
          + ", ".join(f"{k} {v:.4f}" for k, v in result.timings.items()))
    return 0 if result.ok else 3


if __name__ == "__main__":
    sys.exit(main(sys.argv))

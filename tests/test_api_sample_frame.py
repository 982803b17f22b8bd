"""The shipped sample frame (a rendered scene with a human) through a real server: SUCCESS,
and the path is collision-free against the TRUE scene meshes (not the perceived occupancy);
the curl example runs against the same server."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from ganplan_client.models import PlanResponse

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "examples" / "sample_frame.npz"  # shipped with the repository: a missing file fails these tests


@pytest.fixture(scope="module")
def frame() -> dict:
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from make_request import load_frame
    finally:
        sys.path.pop(0)
    return load_frame(SAMPLE)


def test_sample_frame_shape(frame):
    assert frame["rgb"].shape == (480, 640, 3) and frame["rgb"].dtype == np.uint8
    assert frame["depth"].shape == (480, 640) and frame["depth"].dtype == np.float32
    assert frame["start"].shape == (7,) and frame["goal"].shape == (7,)
    assert frame["camera"]["width"] == 640 and frame["world"]["obstacles"]


@pytest.mark.parametrize("planner", ["rrtconnect", "rrt"])
def test_sample_frame_plans_collision_free_in_the_true_scene(live_server, frame, planner):
    from ganplan_client import build_plan_request
    from service.collision import CollisionChecker
    from service.robot import load_robot
    from trainer.worlds import World

    req = build_plan_request(frame["rgb"], frame["depth"], frame["start"], frame["goal"], camera=frame["camera"],
                             planner=planner, sampler="learned", time=5.0, seed=0)
    with httpx.Client(base_url=live_server, timeout=120) as http:
        resp = http.post("/v1/plan", content=req.model_dump_json(exclude_none=True),
                         headers={"content-type": "application/json"})
    assert resp.status_code == 200, resp.text[:500]
    plan = PlanResponse.model_validate_json(resp.content)
    assert plan.error_code.name == "SUCCESS", plan.model_dump(exclude={"trajectory"})
    path = np.array([p.positions for p in plan.trajectory.points])
    assert np.allclose(path[0], frame["start"], atol=1e-6) and np.allclose(path[-1], frame["goal"], atol=1e-6)
    robot = load_robot()
    truth = CollisionChecker(robot, World.from_dict(frame["world"]).to_scene())
    assert truth.path_valid(path, 0.005), "path collides with the true scene"


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_example_runs(live_server):
    env = {**os.environ, "GANPLAN_URL": live_server, "PYTHON": sys.executable,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run(["bash", str(ROOT / "examples" / "curl_example.sh")], env=env, capture_output=True,
                         text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    answers = [json.loads(line[: line.rindex("}") + 1]) for line in out.stdout.splitlines() if line.startswith("{")]
    plans = [a for a in answers if "error_code" in a]
    assert len(plans) == 2 and all(p["error_code"]["name"] == "SUCCESS" for p in plans), out.stdout[-2000:]
    assert any(a.get("status") == 422 and a.get("code") == "joint_out_of_limits" for a in answers), out.stdout[-2000:]

"""The ``ganplan`` command line: check, plan (scene and frame files, every bad-input class), bench.

Bad input must be one line on stderr and exit status 2, never a traceback.
The slow parts run once each through the real entry point (a subprocess);
the bad-input cases call ``main`` in-process (the robot is loaded once).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .conftest import START

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCENE_FILE = EXAMPLES / "problem_scene.json"
FRAME_FILE = EXAMPLES / "problem_frame.json"
ZEROS = list(START)


def ganplan(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("ganplan")
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "service.cli"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("GANPLAN_DEBUG", None)
    return subprocess.run([*cmd, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def one_line_error(stderr: str, prefix: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith(prefix), stderr
    assert "Traceback" not in stderr
    return lines[0]


# ----------------------------------------------------------------------------- check


def test_check_exits_0_and_prints_states_per_second():
    r = ganplan("check", "--states", "400", "--exact-states", "40", "--motions", "10")
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "states/s" in out and "motions/s" in out
    assert "self-collision-free" in out and "right_w2" in out
    assert "equal exact FCL on 40/40" in out
    assert "K=" in out and out.rstrip().endswith("OK")


def test_check_bad_option_is_one_line():
    from service.cli_check import main

    import io
    from contextlib import redirect_stderr

    err = io.StringIO()
    with redirect_stderr(err):
        assert main(["--states", "0"]) == 2
    one_line_error(err.getvalue(), "ganplan check:")
    err = io.StringIO()
    with redirect_stderr(err):
        assert main(["--threads", "0"]) == 2
    assert "--threads" in one_line_error(err.getvalue(), "ganplan check:")


def test_check_with_threads_reports_them_and_the_same_verdicts():
    import json

    from service.collision import threads_available

    r = ganplan("check", "--states", "300", "--exact-states", "30", "--motions", "5", "--threads", "2", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    checks = json.loads(r.stdout)["state_checks"]
    assert checks["fast_threads"] == (2 if threads_available() else 1)
    assert checks["verdicts_equal"] == checks["verdicts_compared"] == 30


# ----------------------------------------------------------------------------- plan


def _positions(body: dict) -> np.ndarray:
    return np.array([p["positions"] for p in body["trajectory"]["points"]])


def test_plan_scene_uniform_json():
    """The example scene's straight line goes through the person: exit 0, SUCCESS, a detour from start to goal."""
    problem = json.loads(SCENE_FILE.read_text())
    r = ganplan("plan", str(SCENE_FILE.relative_to(ROOT)), "--sampler", "uniform", "--json")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    body = json.loads(r.stdout)
    assert body["error_code"] == {"val": 1, "name": "SUCCESS"}, body.get("message")
    path = _positions(body)
    assert path.shape[1] == 7 and len(path) >= 3  # not the straight line
    np.testing.assert_allclose(path[0], problem["start"], atol=1e-6)
    np.testing.assert_allclose(path[-1], problem["goal"]["position"], atol=1e-6)
    assert body["path_length"] == pytest.approx(np.linalg.norm(np.diff(path, axis=0), axis=1).sum(), rel=1e-6)
    assert body["planning_time"] <= 1.0 + 0.1


def test_plan_frame_uniform_json(capsys):
    from service.cli_plan import main

    problem = json.loads(FRAME_FILE.read_text())
    rc = main([str(FRAME_FILE), "--sampler", "uniform", "--planner", "rrtconnect", "--time", "3", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.out[-2000:] + out.err[-2000:]
    body = json.loads(out.out)
    assert body["error_code"]["name"] == "SUCCESS", body.get("message")
    path = _positions(body)
    np.testing.assert_allclose(path[0], problem["start"], atol=1e-6)
    np.testing.assert_allclose(path[-1], problem["goal"], atol=1e-6)
    assert body["stats"]["occupied_voxels"] > 0 and "perception" in body["timings"]


def test_plan_text_output_on_a_tiny_scene(tmp_path, capsys):
    from service.cli_plan import main

    f = tmp_path / "p.json"
    f.write_text(json.dumps({"scene": [], "start": ZEROS, "goal": [0.3] + ZEROS[1:], "planner": "rrtconnect",
                             "sampler": "uniform", "time": 1.0}))
    assert main([str(f)]) == 0
    out = capsys.readouterr().out
    assert "SUCCESS" in out and "waypoints" in out and "path length" in out


def _write(tmp_path: Path, content) -> Path:
    f = tmp_path / "problem.json"
    f.write_text(content if isinstance(content, str) else json.dumps(content))
    return f


BASE = {"scene": [], "start": ZEROS, "goal": ZEROS, "sampler": "uniform"}
BAD = {
    "no such file": (None, "no such file"),
    "a directory": ("DIR", "directory"),
    "bad JSON": ('{"start": [0, 0,', "not valid JSON"),
    "not an object": ("[1, 2]", "JSON object"),
    "missing goal": ({k: v for k, v in BASE.items() if k != "goal"}, "missing field 'goal'"),
    "missing scene and frame": ({"start": ZEROS, "goal": ZEROS}, "either 'scene'"),
    "scene with a missing frame": ({**BASE, "frame": "x.npz"}, "frame.npz: cannot read x.npz"),
    "joint out of limits": ({**BASE, "goal": [5.0] + ZEROS[1:]}, "outside"),
    "six joints": ({**BASE, "start": ZEROS[:6]}, "7"),
    "NaN joint": ('{"scene": [], "start": [NaN, 0, 0, 0.5, 0, 0, 0], "goal": [0, 0, 0, 0.5, 0, 0, 0]}', "NaN"),
    "unknown joint name": ({**BASE, "goal": {"name": ["a"] * 7, "position": ZEROS}}, "joint names"),
    "string joint": ({**BASE, "start": ["x"] + ZEROS[1:]}, "finite number"),
    "unknown field": ({**BASE, "tiem": 1.0}, "unknown field 'tiem'"),
    "bad planner": ({**BASE, "planner": "prm"}, "planner must be one of"),
    "negative time": ({**BASE, "time": -1}, "time must be positive"),
    "bad primitive type": ({**BASE, "scene": [{"type": "cone"}]}, "scene[0].type"),
    "box without size": ({**BASE, "scene": [{"type": "box"}]}, "needs 'size'"),
    "negative radius": ({**BASE, "scene": [{"type": "sphere", "radius": -1}]}, "radius must be positive"),
    "bad quaternion": ({**BASE, "scene": [{"type": "sphere", "radius": 0.1, "pose": {"orientation": [1, 1, 1, 1]}}]},
                       "unit quaternion"),
    "missing frame file": ({**{k: v for k, v in BASE.items() if k != "scene"}, "frame": "nothere.npz"}, "cannot read"),
    "frame not an npz": ({**{k: v for k, v in BASE.items() if k != "scene"}, "frame": "problem.json"}, "not a readable"),
    "bad camera": ({**BASE, "camera": {"width": 640}}, "camera"),
    "bad seed": ({**BASE, "seed": -3}, "seed"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_plan_bad_input_is_one_line_and_exit_2(case, tmp_path, capsys):
    from service.cli_plan import main

    content, expected = BAD[case]
    if content is None:
        path = tmp_path / "missing.json"
    elif content == "DIR":
        path = tmp_path
    else:
        path = _write(tmp_path, content)
    rc = main([str(path)])
    out = capsys.readouterr()
    assert rc == 2, out
    line = one_line_error(out.err, "ganplan plan:")
    assert expected in line
    assert out.out == ""


@pytest.mark.parametrize("argv", [["--time", "0"], ["--sampler", "magic"], ["--seed", "-1"], ["--bogus"], []])
def test_plan_bad_options_are_one_line(argv, capsys):
    from service.cli_plan import main

    assert main([*argv, str(SCENE_FILE)] if argv and argv[0] != "--bogus" else argv) == 2
    one_line_error(capsys.readouterr().err, "ganplan plan:")


def test_plan_learned_scene_without_a_frame_says_render_or_uniform(tmp_path, capsys):
    from service.cli_plan import main

    rc = main([str(_write(tmp_path, {**BASE, "sampler": "learned"}))])
    line = one_line_error(capsys.readouterr().err, "ganplan plan:")
    assert rc == 2 and "--sampler uniform" in line and "ganplan-train render-problem" in line


def test_pipeline_plan_scene_checks_the_given_scene_and_needs_an_image_for_learned(model_path):
    """Pipeline.plan_scene: the scene's primitives are the obstacles (a goal inside a box is refused);
    the learned sampler without an image is NoImageForLearned, not a plan on nothing."""
    from ganplan_client import models as wire

    from service.inference import Generator
    from service.pipeline import NoImageForLearned, Pipeline
    from service.robot import load_robot
    from service.scene import Box, Scene

    robot = load_robot()
    gen = Generator(model_path, joint_names=robot.joint_names, joint_limits=robot.joint_limits)
    pipe = Pipeline(robot=robot, generator=gen, card=gen.card)
    goal = [0.6] + ZEROS[1:]
    hand = robot.fk(np.array([goal]))[0, -1, :3, 3]
    pose = np.eye(4)
    pose[:3, 3] = hand
    image = {"encoding": "png", "data": "AA=="}
    request = wire.PlanRequest.model_validate({
        "start_state": {"position": ZEROS}, "goal_state": {"position": goal}, "rgb": image,
        "depth": {**image, "encoding": "npy_f32_m"}, "planner": "rrtconnect", "sampler": "uniform",
        "allowed_planning_time": 1.0, "seed": 0})
    blocked = pipe.plan_scene(request, Scene((Box(size=(0.2, 0.2, 0.2), pose=pose),)))
    assert blocked.error_code.name == "GOAL_IN_COLLISION"
    free = pipe.plan_scene(request, Scene(()))
    assert free.error_code.name == "SUCCESS" and free.stats.model_extra["obstacles"] == 0
    assert "perception" not in free.timings
    with pytest.raises(NoImageForLearned):
        pipe.plan_scene(request.model_copy(update={"sampler": "learned"}), Scene(()))


def test_render_problem_then_plan_learned_against_the_scene(tmp_path, capsys):
    """``ganplan-train render-problem`` writes a frame of the scene; ``ganplan plan`` of its problem.json
    checks collisions against the primitives (stats.obstacles) and shows the generator the frame."""
    from service.cli_plan import main
    from trainer.cli import main as train_main

    # a 10 cm box where the gripper passes halfway along the straight line from start to goal
    scene = [{"type": "box", "size": [0.1, 0.1, 0.1], "pose": {"position": [0.766, -0.629, 0.332]}}]
    src = _write(tmp_path, {"scene": scene, "start": ZEROS, "goal": [0.6] + ZEROS[1:], "planner": "rrtconnect",
                            "sampler": "learned", "time": 2.0})
    assert train_main(["render-problem", str(src), "--out", str(tmp_path / "r")]) == 0
    capsys.readouterr()
    with np.load(tmp_path / "r" / "frame.npz") as f:
        assert f["rgb"].shape == (480, 640, 3) and f["depth"].dtype == np.float32
        assert (f["depth"] > 0).mean() > 0.5  # the room, the robot and the box are in view
    rc = main([str(tmp_path / "r" / "problem.json"), "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.out[-2000:] + out.err[-2000:]
    body = json.loads(out.out)
    assert body["error_code"]["name"] == "SUCCESS"
    assert body["stats"]["sampler"] == "learned" and body["stats"]["exemplars"] > 0
    assert body["stats"]["obstacles"] == 1 and "occupied_voxels" not in body["stats"]
    assert "inference" in body["timings"] and "perception" not in body["timings"]
    assert len(body["trajectory"]["points"]) >= 3  # around the box, not the straight line
    frame_only = json.loads((tmp_path / "r" / "frame_problem.json").read_text())
    assert "scene" not in frame_only and frame_only["frame"] == "frame.npz"


def test_render_problem_refuses_a_frame_file(tmp_path, capsys):
    from trainer.cli import main as train_main

    assert train_main(["render-problem", str(FRAME_FILE), "--out", str(tmp_path)]) == 2
    assert "no 'scene' to render" in capsys.readouterr().err


@pytest.mark.parametrize("share", ["1.5", "-0.2", "nan"])
def test_dataset_refuses_a_blocked_share_outside_0_1(tmp_path, capsys, share):
    from trainer.cli import main as train_main

    assert train_main(["dataset", "--out", str(tmp_path / "ds"), "--worlds", "1", "--blocked-share", share]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ganplan-train: error:") and "blocked_share" in err and "\n" not in err
    assert not (tmp_path / "ds").exists() or not any((tmp_path / "ds").glob("shard-*"))


def test_plan_bad_input_through_the_entry_point(tmp_path):
    r = ganplan("plan", str(_write(tmp_path, {**BASE, "goal": [9.0] + ZEROS[1:]})))
    assert r.returncode == 2
    assert "right_s0" in one_line_error(r.stderr, "ganplan plan:")


# ----------------------------------------------------------------------------- plan: the frame's camera


@pytest.fixture
def frame_without_camera(tmp_path, monkeypatch) -> tuple[Path, dict]:
    """The sample frame as a problem whose .npz has no camera; GANPLAN_CAMERA unset. -> (file, the camera)."""
    import numpy as np

    monkeypatch.delenv("GANPLAN_CAMERA", raising=False)
    with np.load(EXAMPLES / "sample_frame.npz") as f:
        np.savez(tmp_path / "nocam.npz", rgb=f["rgb"], depth=f["depth"])
        camera, start, goal = json.loads(str(f["camera"])), f["start"].tolist(), f["goal"].tolist()
    problem = _write(tmp_path, {"frame": "nocam.npz", "start": start, "goal": goal, "planner": "rrtconnect",
                                "sampler": "uniform", "time": 3.0})
    return problem, camera


def test_plan_frame_without_camera_is_refused(frame_without_camera, capsys):
    from service.cli_plan import main

    problem, _ = frame_without_camera
    assert main([str(problem)]) == 2
    line = one_line_error(capsys.readouterr().err, "ganplan plan:")
    assert "no camera" in line and "--camera" in line and "GANPLAN_CAMERA" in line


@pytest.mark.parametrize("how, value, expected", [
    ("env", "/nonexistent/camera.json", "GANPLAN_CAMERA: no such file /nonexistent/camera.json"),
    ("option", '{"width": 640}', "--camera: inline JSON: height: Field required"),
    ("option", "SMALL", "--camera inline JSON is 320x240 but the frame is 640x480"),
], ids=["env-missing-file", "option-incomplete", "option-wrong-size"])
def test_plan_frame_bad_camera_is_refused(frame_without_camera, capsys, monkeypatch, how, value, expected):
    from service.cli_plan import main

    problem, camera = frame_without_camera
    if value == "SMALL":
        value = json.dumps({**camera, "width": 320, "height": 240})
    argv = [str(problem)]
    if how == "env":
        monkeypatch.setenv("GANPLAN_CAMERA", value)
    else:
        argv += ["--camera", value]
    assert main(argv) == 2
    assert expected in one_line_error(capsys.readouterr().err, "ganplan plan:")


def test_plan_frame_uses_the_installed_camera(frame_without_camera, tmp_path, capsys, monkeypatch):
    from service.cli_plan import main

    problem, camera = frame_without_camera
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(camera))
    monkeypatch.setenv("GANPLAN_CAMERA", str(path))
    rc = main([str(problem)])
    out = capsys.readouterr()
    assert rc == 0, out.out[-2000:] + out.err[-2000:]
    assert f"camera    GANPLAN_CAMERA file {path}" in out.out and "SUCCESS" in out.out


# ----------------------------------------------------------------------------- bench


def test_bench_collision_quick(tmp_path):
    r = ganplan("bench", "collision", "--quick", "--out", str(tmp_path), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "machine:" in r.stdout and "states" in r.stdout
    doc = json.loads((tmp_path / "collision-quick.json").read_text())
    assert doc["machine"]["cpu"] and doc["machine"]["python"]
    for scene in doc["results"]["scenes"].values():
        for s in scene["sets"].values():
            assert s["verdict_mismatches"] == 0 and s["exact_per_s"] > 0 and s["fast_batch_per_s"] > 0
        assert scene["motions"]["fast_per_s"] > 0
    assert (tmp_path / "collision-quick.md").is_file()


@pytest.mark.parametrize("argv", [[], ["nope"], ["collision", "--scenes", "moon"], ["oracle", "--budgets", "x"],
                                  ["perception_truth", "--plan", "0"]])
def test_bench_bad_input_is_one_line(argv, capfd):
    """In-process for the names it refuses itself, from the benchmark's own child process for its options."""
    from service.cli_bench import main

    assert main(argv) == 2
    line = one_line_error(capfd.readouterr().err, "ganplan bench")
    if len(argv) > 1:
        assert line.startswith(f"ganplan bench {argv[0]}: {argv[1]}"), line


@pytest.mark.parametrize("argv", [["request", "--frames", "0"], ["planner", "--worlds", "0"],
                                  ["collision", "--motions", "0"]])
def test_bench_counts_of_zero_are_refused_not_read_as_the_default(argv, capfd):
    """A count of 0 is a one-line error: it used to read as "not given" and run the default (request's 20
    frames, overwriting its results)."""
    from service.cli_bench import main

    assert main(argv) == 2
    line = one_line_error(capfd.readouterr().err, "ganplan bench")
    assert line.startswith(f"ganplan bench {argv[0]}: ") and f"{argv[1]}: '0': must be >= 1" in line, line


@pytest.mark.parametrize("argv, says", [(["oracle", "--gt-time", "0"], "--gt-time in [0.05, 120]"),
                                        (["load", "--seconds", "0"], "0 < --seconds <= 3600")])
def test_bench_durations_of_zero_are_refused_not_read_as_the_default(argv, says, capfd):
    from service.cli_bench import main

    assert main(argv) == 2
    line = one_line_error(capfd.readouterr().err, "ganplan bench")
    assert line.startswith(f"ganplan bench {argv[0]}: ") and says in line, line


def test_plan_attempts_out_of_range_is_one_line(capfd):
    from service.cli_plan import main

    assert main([str(ROOT / "examples" / "problem_scene.json"), "--attempts", "0"]) == 2
    line = one_line_error(capfd.readouterr().err, "ganplan plan")
    assert "--attempts must be in [1, 64]" in line, line


def test_bench_runs_the_benchmark_in_a_child_process(tmp_path, monkeypatch, capfd):
    """``ganplan bench NAME`` is ``python -m benchmarks.NAME`` in a child: the benchmarks are never imported here."""
    from service.cli_bench import main

    for name in [m for m in sys.modules if m.split(".")[0] == "benchmarks"]:
        monkeypatch.delitem(sys.modules, name)
    assert main(["planner", "--help"]) == 0
    assert "usage: ganplan bench planner" in capfd.readouterr().out
    assert not [m for m in sys.modules if m.split(".")[0] == "benchmarks"]


def test_request_bench_on_hard_problems_times_every_stage_with_a_cold_camera(tmp_path):
    """``benchmarks.request --hard``: held-out hard problems, each with its own camera and robot state, through
    the worker's decode and the pipeline; every stage before planning is timed and written, over all runs and
    on each request's fastest run (``--repeats``)."""
    from benchmarks.request import main

    assert main(["--quick", "--hard", "--frames", "1", "--repeats", "2", "--time", "0.05", "--onnx-runs", "5",
                 "--out", str(tmp_path), "--no-progress"]) == 0
    doc = json.loads((tmp_path / "request-hard-quick.json").read_text())
    assert "hard problems" in doc["results"]["source"]
    assert doc["results"]["repeats"] == 2
    stages = doc["results"]["stages"]["png16_mm"]
    best = doc["results"]["stages_best"]["png16_mm"]
    for k in ("decode", "perception", "collision_setup", "planning", "overhead"):
        assert stages[k]["n"] == 2 and stages[k]["p50"] > 0, k
        assert best[k]["n"] == 1 and 0 < best[k]["p50"] <= stages[k]["max"] and best[k]["p50"] == stages[k]["min"], k
    assert stages["overhead"]["p50"] >= stages["perception"]["p50"] + stages["decode"]["p50"]
    assert "fastest run" in (tmp_path / "request-hard-quick.md").read_text()


def test_the_pipelines_overlap_gives_the_same_answer(model_path):
    """PipelineConfig.overlap: the generator and perception's trim run on the pipeline's second thread; the
    exemplars (drawn from the request's rng there), the occupancy and the answer are those of the same request
    on one thread."""
    import dataclasses
    import time
    from concurrent.futures import ThreadPoolExecutor

    from ganplan_client import build_plan_request

    from service.camera import Camera
    from service.inference import Generator
    from service.pipeline import Pipeline
    from service.robot import load_robot

    robot = load_robot()
    gen = Generator(model_path, joint_names=robot.joint_names, joint_limits=robot.joint_limits)
    alone = Pipeline(robot=robot, generator=gen, card=gen.card)
    alone.warm_up()  # what Pipeline.load does: compiles and caches, so no answer below waits for them
    with ThreadPoolExecutor(1) as pool:
        beside = dataclasses.replace(alone, pool=pool)
        with np.load(ROOT / "examples" / "sample_frame.npz", allow_pickle=False) as f:
            rgb, depth, start, goal = f["rgb"], f["depth"], f["start"], f["goal"]
            camera = Camera.from_dict(json.loads(str(f["camera"])))
        request = build_plan_request(rgb, depth, start, goal, camera=camera.to_dict(), planner="rrtconnect",
                                     sampler="learned", time=5.0, seed=3)
        answers = []
        for pipe in (alone, beside, alone):
            t = time.perf_counter()
            answers.append(pipe.plan(request, rgb, depth))
            assert time.perf_counter() - t < 4.0  # far from the budget: no answer was cut by the clock
    first, overlapped, again = answers
    assert first.error_code.name == "SUCCESS"
    for a in (overlapped, again):
        assert a.error_code == first.error_code
        assert a.stats.exemplar_states == first.stats.exemplar_states
        assert a.stats.model_extra["occupied_voxels"] == first.stats.model_extra["occupied_voxels"]
        assert [p.positions for p in a.trajectory.points] == [p.positions for p in first.trajectory.points]

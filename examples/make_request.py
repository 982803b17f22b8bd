"""Turn an RGB-D frame (.npz) into a ``POST /v1/plan`` body for curl, or (re)make the sample frame.

    python examples/make_request.py                      # JSON body of the sample frame -> stdout
    python examples/make_request.py -o body.json --planner rrtconnect --time 2 --seed 0
    python examples/make_request.py --files DIR          # DIR/request.json, rgb.png, depth.npy (multipart)
    python examples/make_request.py --render-sample      # re-render examples/sample_frame.npz
                                                         # (needs the [train] extras: trainer.render)

The frame holds rgb (480, 640, 3) uint8, depth (480, 640) float32 metres (0 = no
reading), start and goal (7,) radians, camera (JSON: width, height, k, pose),
and for the sample also world (JSON of the true scene, for checking paths).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SAMPLE = HERE / "sample_frame.npz"


def load_frame(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        frame = {k: f[k] for k in f.files}
    for key in ("camera", "world"):
        if key in frame:
            frame[key] = json.loads(str(frame[key]))
    return frame


def request_body(frame: dict, planner: str, sampler: str, time: float, seed: int | None) -> str:
    from ganplan_client import build_plan_request

    req = build_plan_request(frame["rgb"], np.asarray(frame["depth"], np.float32), frame["start"], frame["goal"],
                             camera=frame.get("camera"), planner=planner, sampler=sampler, time=time, seed=seed)
    return req.model_dump_json(exclude_none=True)


def write_files(frame: dict, out: Path, planner: str, sampler: str, time: float, seed: int | None) -> None:
    """The three multipart parts: request.json (no images), rgb.png, depth.npy."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "start_state": {"position": np.asarray(frame["start"], float).tolist()},
        "goal_state": {"position": np.asarray(frame["goal"], float).tolist()},
        "planner": planner, "sampler": sampler, "allowed_planning_time": time,
    }
    if seed is not None:
        meta["seed"] = seed
    if frame.get("camera"):
        meta["camera"] = frame["camera"]
    (out / "request.json").write_text(json.dumps(meta))
    Image.fromarray(frame["rgb"]).save(out / "rgb.png")
    np.save(out / "depth.npy", np.asarray(frame["depth"], np.float32))


def render_sample(path: Path, seed: int, model: Path | None, tries: int = 40) -> None:
    """Render a scene with a human and pick a start/goal the service solves, collision-free in the true scene."""
    from ganplan_client.models import PlanRequest
    from service.collision import CollisionChecker
    from service.pipeline import Pipeline, PipelineConfig
    from trainer.render import render_rgbd
    from trainer.worlds import random_problems, random_world, straight_line_report

    pipeline = Pipeline.load(PipelineConfig(model_path=model))
    robot = pipeline.robot
    rng = np.random.default_rng(seed)
    for attempt in range(tries):
        world = random_world(rng, robot=robot)
        truth = CollisionChecker(robot, world.to_scene())
        problems = random_problems(world, robot, rng, 12, checker=truth)
        report = straight_line_report(world, robot, problems, checker=truth)
        order = np.argsort(~report.blocked_by_world)  # problems the human blocks first
        for i in order[:4]:
            start, goal = problems[i]
            frame = render_rgbd(world, robot, start, rng=rng)
            depth = frame.depth.astype(np.float32)
            raw = _request(frame.rgb, depth, start, goal, frame.camera.to_dict())
            resp = pipeline.plan(PlanRequest.model_validate_json(raw), frame.rgb, depth, request_id="sample")
            if resp.error_code.name != "SUCCESS":
                continue
            path_q = np.array([p.positions for p in resp.trajectory.points])
            if not truth.path_valid(path_q, 0.01):
                continue
            np.savez_compressed(
                path, rgb=frame.rgb, depth=depth, start=np.asarray(start, float), goal=np.asarray(goal, float),
                camera=np.array(json.dumps(frame.camera.to_dict())), world=np.array(json.dumps(world.to_dict())),
            )
            problem = path.with_name("problem_frame.json")  # the problem file of the same frame (ganplan plan)
            if problem.is_file():
                spec = json.loads(problem.read_text())
                spec["start"], spec["goal"] = ([round(float(x), 6) for x in q] for q in (start, goal))
                problem.write_text(json.dumps(spec, indent=2) + "\n")
            print(f"wrote {path} (world seed {world.seed}, human-blocked straight line: "
                  f"{bool(report.blocked_by_world[i])}, {len(path_q)} waypoints)")
            return
        print(f"attempt {attempt}: no solved problem in world {world.seed}", file=sys.stderr)
    raise SystemExit("no sample frame found")


def _request(rgb, depth, start, goal, camera) -> str:
    return request_body({"rgb": rgb, "depth": depth, "start": start, "goal": goal, "camera": camera},
                        "rrtconnect", "learned", 5.0, 0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("frame", nargs="?", type=Path, default=SAMPLE, help="frame .npz (default: the sample)")
    p.add_argument("-o", "--output", type=Path, help="write the JSON body here (default: stdout)")
    p.add_argument("--files", type=Path, metavar="DIR", help="write multipart parts into DIR instead")
    p.add_argument("--planner", default="rrtconnect", choices=["rrt", "rrtstar", "rrtconnect"])
    p.add_argument("--sampler", default="learned", choices=["learned", "uniform"])
    p.add_argument("--time", type=float, default=2.0, help="allowed_planning_time, seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--render-sample", action="store_true", help="re-render the sample frame (trainer extras)")
    p.add_argument("--model", type=Path, help="with --render-sample: generator to check the problem with "
                                              "(default: the shipped one)")
    args = p.parse_args(argv)
    if args.render_sample:
        render_sample(args.frame, args.seed, args.model)
        return 0
    if not args.frame.is_file():
        print(f"no frame at {args.frame}", file=sys.stderr)
        return 2
    frame = load_frame(args.frame)
    if args.files:
        write_files(frame, args.files, args.planner, args.sampler, args.time, args.seed)
        print(f"wrote {args.files}/request.json, rgb.png, depth.npy", file=sys.stderr)
        return 0
    body = request_body(frame, args.planner, args.sampler, args.time, args.seed)
    if args.output:
        args.output.write_text(body)
    else:
        sys.stdout.write(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())

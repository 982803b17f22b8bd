"""End-to-end safety and success against the true geometry, as an outside checker sees the service.

For random worlds (a human, maybe a table) never used in training: render a
noisy RGB-D frame with the arm at the start state, run the service's pipeline
(perception -> exemplars -> plan), then judge against the true scene meshes:

* success: the service returned a path;
* collision: that path hits the true scene (dense check at 0.002 rad);
* false refusal: the service said START/GOAL_IN_COLLISION for a state that is free in truth.

    python -m benchmarks.e2e_safety --quick
    python -m benchmarks.e2e_safety --worlds 20 --pairs 10 --time 0.5 --planner rrtconnect --sampler learned
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace

import numpy as np


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def run(args) -> dict:
    from tqdm import tqdm

    from ganplan_client import models as wire
    from service.collision import CollisionChecker
    from service.perception import PerceptionSettings
    from service.pipeline import Pipeline, PipelineConfig
    from trainer.render import render_rgbd
    from trainer.worlds import random_problems, random_world

    perception = PerceptionSettings()
    if args.shadow is not None:
        perception = replace(perception, shadow_depth=args.shadow)
    if args.tall_shadow is not None:
        perception = replace(perception, tall_shadow_depth=args.tall_shadow)
    pipe = Pipeline.load(PipelineConfig(perception=perception))
    robot = pipe.robot
    rng = np.random.default_rng(args.seed)
    rows = []
    bar = tqdm(total=args.worlds * args.pairs, desc="problems", file=sys.stderr)
    for _ in range(args.worlds):
        world = random_world(rng, robot=robot)
        truth = CollisionChecker(robot, world.to_scene())
        for start, goal in random_problems(world, robot, rng, args.pairs, checker=truth):
            frame = render_rgbd(world, robot, start, rng=rng)
            req = wire.PlanRequest(
                start_state={"position": start.tolist()}, goal_state={"position": goal.tolist()},
                rgb={"encoding": "png", "data": "-"}, depth={"encoding": "npy_f32_m", "data": "-"},
                planner=args.planner, sampler=args.sampler, allowed_planning_time=args.time,
                seed=int(rng.integers(2**31)),
            )
            t0 = time.perf_counter()
            resp = pipe.plan(req, frame.rgb, frame.depth)
            wall = time.perf_counter() - t0
            ok = resp.error_code.val == 1
            collided = False
            if ok:
                path = np.array([p.positions for p in resp.trajectory.points])
                collided = not truth.path_valid(path, 0.002)
            rows.append({
                "code": resp.error_code.name, "ok": ok, "collided": collided,
                "blocked_line": not truth.motion_valid(start, goal, 0.02),
                "planning_time": resp.planning_time, "wall": wall, "path_length": resp.path_length,
                "fell_back": bool(resp.stats.fell_back) if resp.stats else None,
            })
            bar.update(1)
    bar.close()
    n = len(rows)
    ok = [r for r in rows if r["ok"]]
    refused = [r for r in rows if r["code"] in ("START_STATE_IN_COLLISION", "GOAL_IN_COLLISION")]
    hard = [r for r in rows if r["blocked_line"]]
    summary = {
        "machine": machine(), "planner": args.planner, "sampler": args.sampler, "time": args.time,
        "problems": n, "success": len(ok) / max(n, 1),
        "success_blocked_line": sum(r["ok"] for r in hard) / max(len(hard), 1), "blocked_line_problems": len(hard),
        "collision_of_successes": sum(r["collided"] for r in ok) / max(len(ok), 1),
        "false_refusal": len(refused) / max(n, 1),
        "timed_out": sum(r["code"] == "TIMED_OUT" for r in rows) / max(n, 1),
        "planning_time_p50": float(np.median([r["planning_time"] for r in rows])) if rows else 0.0,
        "wall_p50": float(np.median([r["wall"] for r in rows])) if rows else 0.0,
        "path_length_mean": float(np.mean([r["path_length"] for r in ok])) if ok else None,
        "shadow": perception.shadow_depth, "tall_shadow": perception.tall_shadow_depth,
    }
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", type=int, default=10, help="random worlds (default: %(default)s)")
    ap.add_argument("--pairs", type=int, default=10, help="problems per world (default: %(default)s)")
    ap.add_argument("--time", type=float, default=0.5, help="allowed planning time, s (default: %(default)s)")
    ap.add_argument("--planner", default="rrtconnect", choices=("rrt", "rrtstar", "rrtconnect"))
    ap.add_argument("--sampler", default="learned", choices=("learned", "uniform"))
    ap.add_argument("--shadow", type=float, default=None, help="override perception shadow depth (m)")
    ap.add_argument("--tall-shadow", type=float, default=None, help="override person-sized shadow depth (m)")
    ap.add_argument("--seed", type=int, default=12345, help="seed; differs from the training seeds (default: %(default)s)")
    ap.add_argument("--quick", action="store_true", help="3 worlds x 4 problems")
    args = ap.parse_args(argv)
    if args.quick:
        args.worlds, args.pairs = 3, 4
    print(json.dumps(run(args), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

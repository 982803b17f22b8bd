"""Planning throughput: plans/s and success at a 0.1 s budget, and the share of planning time spent in collision checks.

Random worlds with a person (``trainer.worlds``), collision-free start/goal
pairs drawn uniformly, collision checks against the true scene (the world's
primitives). For each planner (uniform sampler): plans per second of wall
time on one core, success rate (all problems, and those whose straight line
is blocked), mean planning time, how far the budget was overrun at worst, and
``PlanResult.collision['seconds'] / planning_time``.

    python -m benchmarks.planner [--quick] [--budget 0.1] [--planners rrt,rrtconnect]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress, run_main,
                                single_core)


def problems_in_worlds(robot, n_worlds: int, per_world: int, seed: int, args, *, blocked_only: bool = False,
                       tries: int = 4):
    """[(world, checker, [(start, goal, blocked, blocked_by_world), ...])] on the worlds' true scenes.

    blocked_only: keep only pairs whose straight joint-space segment hits the world (up to ``tries`` x more drawn).
    """
    import numpy as np

    from service.collision import CollisionChecker
    from trainer.worlds import random_problems, random_world, straight_line_report

    rng = np.random.default_rng(seed)
    out = []
    for _ in progress(range(n_worlds), args, "worlds"):
        world = random_world(rng, robot=robot)
        checker = CollisionChecker(robot, world.to_scene())
        checker.check(robot.sample_uniform(rng, 4))
        picked: list = []
        for _ in range(tries if blocked_only else 1):
            pairs = random_problems(world, robot, rng, per_world * (3 if blocked_only else 1), checker=checker)
            report = straight_line_report(world, robot, pairs, checker=checker)
            for (s, g), b, bw in zip(pairs, report.blocked, report.blocked_by_world):
                if not blocked_only or bw:
                    picked.append((s, g, bool(b), bool(bw)))
            if len(picked) >= per_world:
                break
        out.append((world, checker, picked[:per_world]))
    return out


def _body(argv: list[str]) -> int:
    p = parser("planner", __doc__.split("\n\n")[0])
    p.add_argument("--budget", type=float, default=0.1, help="allowed planning time per plan, seconds")
    p.add_argument("--planners", default="rrt,rrtconnect", help="comma-separated: rrt, rrtstar, rrtconnect")
    p.add_argument("--worlds", type=positive_int, default=None, help="random worlds (default 10, quick 2)")
    p.add_argument("--problems", type=positive_int, default=None, help="start/goal pairs per world (default 10, quick 3)")
    p.add_argument("--repeats", type=positive_int, default=None, help="seeds per problem and planner (default 2, quick 1)")
    args = p.parse_args(argv)
    planners = [s.strip() for s in args.planners.split(",") if s.strip()]
    if not planners or any(s not in ("rrt", "rrtstar", "rrtconnect") for s in planners):
        raise UsageError("--planners takes a comma-separated subset of rrt, rrtstar, rrtconnect")
    if not 0 < args.budget <= 10:
        raise UsageError("--budget must be in (0, 10] seconds")
    n_worlds = args.worlds or (2 if args.quick else 10)
    per_world = args.problems or (3 if args.quick else 10)
    repeats = args.repeats or (1 if args.quick else 2)
    cpu = single_core(pin=False)

    import time

    import numpy as np

    from benchmarks._common import stats
    from service.planner import PlannerKind, PlanningProblem, PlanSettings, SamplerKind, plan
    from service.robot import load_robot

    info = machine_info()
    info["pinned_cpu"] = cpu
    robot = load_robot()
    worlds = problems_in_worlds(robot, n_worlds, per_world, args.seed, args)
    jobs = [(w, i, k, planner) for w in range(len(worlds)) for i in range(len(worlds[w][2]))
            for k in range(repeats) for planner in planners]
    runs: dict[str, list[dict]] = {pl: [] for pl in planners}
    for w, i, k, planner in progress(jobs, args, "plans"):
        world, checker, probs = worlds[w]
        start, goal, blocked, by_world = probs[i]
        settings = PlanSettings(planner=PlannerKind(planner), sampler=SamplerKind.UNIFORM, time_limit=args.budget)
        rng = np.random.default_rng([args.seed, w, i, k])
        t = time.perf_counter()
        res = plan(PlanningProblem(start, goal, checker), settings, rng)
        wall = time.perf_counter() - t
        runs[planner].append({"ok": res.ok, "status": res.status.name, "wall": wall,
                              "planning_time": res.planning_time, "blocked": blocked,
                              "collision_s": res.collision.get("seconds", 0.0),
                              "states": res.collision.get("states", 0), "exact_states": res.collision.get("exact_states", 0),
                              "path_length": res.path_length})
    results: dict = {"budget": args.budget, "worlds": n_worlds, "problems": sum(len(x[2]) for x in worlds),
                     "repeats": repeats, "planners": {}}
    rows = []
    for planner, rs in runs.items():
        wall = sum(r["wall"] for r in rs)
        ok = np.array([r["ok"] for r in rs])
        blocked = np.array([r["blocked"] for r in rs])
        frac = [r["collision_s"] / r["planning_time"] for r in rs if r["planning_time"] > 0]
        states = sum(r["states"] for r in rs)
        entry = {
            "plans": len(rs), "plans_per_s": len(rs) / wall, "successes_per_s": float(ok.sum()) / wall,
            "success": float(ok.mean()), "success_blocked": float(ok[blocked].mean()) if blocked.any() else None,
            "blocked_fraction": float(blocked.mean()),
            "planning_time": stats([r["planning_time"] for r in rs]),
            "overrun_max_s": max(r["planning_time"] - args.budget for r in rs),
            "collision_time_fraction": stats(frac),
            "collision_time_fraction_total": sum(r["collision_s"] for r in rs) / sum(r["planning_time"] for r in rs),
            "states_checked_per_plan": states / len(rs),
            "states_per_s_in_planning": states / max(sum(r["collision_s"] for r in rs), 1e-12),
            "reached_fcl_fraction": sum(r["exact_states"] for r in rs) / max(states, 1),
            "path_length_mean": float(np.mean([r["path_length"] for r in rs if r["ok"]])) if ok.any() else None,
            "statuses": {s: sum(1 for r in rs if r["status"] == s) for s in sorted({r["status"] for r in rs})},
        }
        results["planners"][planner] = entry
        rows.append((planner, entry["plans"], entry["plans_per_s"], f"{100 * entry['success']:.0f}%",
                     "-" if entry["success_blocked"] is None else f"{100 * entry['success_blocked']:.0f}%",
                     entry["planning_time"]["mean"] * 1e3, entry["overrun_max_s"] * 1e3,
                     f"{100 * entry['collision_time_fraction_total']:.0f}%", entry["states_checked_per_plan"],
                     entry["states_per_s_in_planning"], f"{100 * entry['reached_fcl_fraction']:.0f}%"))
    md = "\n".join([
        f"{n_worlds} random worlds with a person x {per_world} uniform start/goal pairs x {repeats} seeds; "
        f"budget {args.budget:g} s; sampler uniform; checks against the true scene; one process.",
        "",
        md_table(("planner", "plans", "plans/s", "success", "success (blocked line)", "mean time ms",
                  "worst overrun ms", "time in checks", "states/plan", "states/s in planning", "reach FCL"), rows),
    ])
    return finish("planner", args, info, results, md)


def main(argv: list[str] | None = None) -> int:
    return run_main("planner", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

"""Perception against the independent truth, state by state: what the occupancy misses and what it refuses.

On held-out hard problems (``benchmarks.hard_worlds``: people 2-15 cm from the arm, people and boxes
hidden by the robot, tables under the gripper; four camera mounts), each frame rendered from the true
robot, every perception variant named on the command line is judged against ``benchmarks.truth``
(yourdfpy + every raw visual mesh, FCL against the true world), without planning:

* missed: sampled states near the start (sigma 0.25 and 0.08 rad), the goal (0.2 rad) and the straight
  line that collide in truth but are free in the perceived occupancy: the number that must be 0;
* refused: the share of the truth-free sampled states the occupancy calls in collision;
* start / goal refused: truth-free endpoints the occupancy calls in collision (false refusals);
* moves free: the share of 0.1 rad joint-space moves from the start (random directions, checked at
  0.01 rad) that are free in the occupancy, next to the share free in truth: whether perception walls
  the arm in;
* perception time (median over problems, this machine);
* with ``--plan SECONDS``, the ceiling the occupancy puts on any planner: a true path (OMPL RRT* on the
  world's true primitives with the service's checker, then RRT-Connect if RRT* finds none; kept only when
  the truth finds it free at 0.005 rad) and the share of its states (0.01 rad apart) the occupancy
  blocks, split by what blocks them (seen surfaces; space hidden behind what is seen; space assumed:
  behind the robot, out of view), and whether uniform RRT-Connect solves the problem in the occupancy
  within SECONDS (5 s: far past any budget the service is asked for). A problem neither the true path
  nor a 5 s search gets through is beyond every planner at 0.1-1 s.

Variants are ``name=key:value,key:value`` over ``PerceptionSettings`` fields (``trim`` takes
``trim.enabled`` etc.), or the presets ``default``, ``no-trim``, ``fixed`` (shadows behind the static bodies
only), ``slab0`` (an obstacle continued behind the arm at the arm's back pixel by pixel).

    python -m benchmarks.perception_truth [--quick] [--problems N] [--first I] [--variants default,no-trim]
                                          [--plan SECONDS]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress, run_main,
                                stats)

PRESETS = {
    "default": {},
    "no-trim": {"trim.enabled": False},
    "fixed": {"robot_shadow": "fixed"},
    "slab0": {"robot_shadow_slab": 0.0},
}
MOVE = 0.1  # rad (2-norm) of the moves from the start
RESOLUTION = 0.01  # rad, motion checks
KINDS = ("seen", "hidden", "assumed")  # what a perceived voxel is (PerceptionResult.hidden / .assumed)


def parse_variant(text: str) -> tuple[str, dict]:
    """``default`` or ``name=key:value,key:value`` -> (name, {field: value})."""
    if "=" not in text:
        if text not in PRESETS:
            raise UsageError(f"--variants: unknown preset {text!r}; choose from {', '.join(PRESETS)} or name=key:value")
        return text, dict(PRESETS[text])
    name, _, body = text.partition("=")
    fields = {}
    for item in filter(None, body.split(",")):
        key, sep, value = item.partition(":")
        if not sep:
            raise UsageError(f"--variants: {item!r} is not key:value")
        for cast in (int, float):
            try:
                fields[key] = cast(value)
                break
            except ValueError:
                continue
        else:
            fields[key] = {"true": True, "false": False}.get(value.lower(), value)
    return name, fields


def settings_of(fields: dict):
    from dataclasses import fields as dc_fields

    from service.perception import PerceptionSettings
    from service.trim import TrimSettings

    trim = {k.split(".", 1)[1]: v for k, v in fields.items() if k.startswith("trim.")}
    plain = {k: v for k, v in fields.items() if not k.startswith("trim.")}
    known = {f.name for f in dc_fields(PerceptionSettings)}
    bad = sorted(set(plain) - known) + sorted(set(trim) - {f.name for f in dc_fields(TrimSettings)})
    if bad:
        raise UsageError(f"--variants: unknown setting {bad[0]!r}")
    try:
        return PerceptionSettings(**plain, trim=TrimSettings(**trim))
    except (TypeError, ValueError) as exc:
        raise UsageError(f"--variants: {exc}") from exc


def _samples(problem, robot, rng):
    import numpy as np

    lim = robot.joint_limits
    s, g = problem.start_arm, problem.goal_arm
    qs = np.concatenate([s + rng.normal(0, 0.25, (100, 7)), s + rng.normal(0, 0.08, (60, 7)),
                         g + rng.normal(0, 0.2, (60, 7)), s + np.linspace(0, 1, 40)[:, None] * (g - s)])
    dirs = rng.normal(size=(40, 7))
    ends = np.clip(s + MOVE * dirs / np.linalg.norm(dirs, axis=1, keepdims=True), lim[:, 0], lim[:, 1])
    return np.clip(qs, lim[:, 0], lim[:, 1]), ends


def _true_path(prob, robot, judge, budget: float, seed: int, i: int):
    """(K, 7) states 0.01 rad apart along a path free in truth, or None: the service's planner on the world's
    true primitives (RRT* then RRT-Connect, ``budget`` s each), confirmed by the truth at 0.005 rad."""
    import numpy as np

    from benchmarks import truth
    from service.collision import CollisionChecker
    from trainer.dataset import ground_truth

    state = robot.parse_state(list(prob.start), list(prob.start.values()))
    checker = CollisionChecker(robot, prob.world.to_scene(), state=state)
    res, _ = ground_truth(checker, prob.start_arm, prob.goal_arm, budget, np.random.default_rng([seed, i, 7]))
    if not res.ok or judge.path_collisions(res.path, prob.other, 0.005) is not None:
        return None
    return truth._interpolate(np.asarray(res.path, float), RESOLUTION)[0]


def _ceiling(seen, checker, ends_free: bool, robot, state, prob, dense, budget: float, rng) -> dict:
    """How the occupancy ``seen`` (``checker``: the variant's checker on it; ``ends_free``: start and goal valid
    there) blocks the true path ``dense`` (None: there is none), by kind of voxel, and whether uniform
    RRT-Connect solves the problem in it within ``budget`` s."""
    from service.collision import CollisionChecker
    from service.planner import PlannerKind, PlanningProblem, PlanSettings, SamplerKind, plan
    from service.scene import Scene, VoxelOccupancy

    out = {}
    if dense is not None:
        out["path_blocked"] = float(1.0 - checker.check(dense).mean())
        occ = seen.occupancy
        kinds = {"seen": ~seen.hidden, "hidden": seen.hidden & ~seen.assumed, "assumed": seen.assumed}
        for kind, mask in kinds.items():
            part = VoxelOccupancy(occ.centers[mask], occ.voxel_size,
                                  cells=None if occ.cells is None else occ.cells[mask]) if mask.any() else None
            sub = CollisionChecker(robot, Scene(() if part is None else (part,), floor_z=seen.floor_z), state=state)
            out[f"blocked_{kind}"] = float(1.0 - sub.check(dense).mean())
    solved = False
    if ends_free:
        res = plan(PlanningProblem(prob.start_arm, prob.goal_arm, checker),
                   PlanSettings(planner=PlannerKind.RRTCONNECT, sampler=SamplerKind.UNIFORM, time_limit=budget,
                                simplify=False, time_parameterize=False), rng)
        solved = bool(res.ok)
    out["solved"] = solved
    return out


def _body(argv: list[str]) -> int:
    p = parser("perception_truth", __doc__.split("\n\n")[0])
    p.add_argument("--problems", type=positive_int, default=None, help="hard problems (default 60, quick 6)")
    p.add_argument("--first", type=int, default=0, help="index of the first problem")
    p.add_argument("--variants", default="default,no-trim",
                   help=f"presets ({', '.join(PRESETS)}) separated by ',', or variants with fields "
                        "(name=key:value,key:value) separated by ';'")
    p.add_argument("--plan", type=float, default=None, metavar="SECONDS",
                   help="also the ceiling: the true path through each variant's occupancy, and uniform RRT-Connect "
                        "in it for SECONDS (e.g. 5; slow: a true path and a plan per problem and variant)")
    args = p.parse_args(argv)
    if args.plan is not None and not 0.05 <= args.plan <= 60:
        raise UsageError("--plan must be within [0.05, 60] s")
    n = args.problems or (6 if args.quick else 60)
    if args.first < 0:
        raise UsageError("--first must be >= 0")
    parts = args.variants.split(";") if ("=" in args.variants or ";" in args.variants) else args.variants.split(",")
    variants = dict(parse_variant(v.strip()) for v in parts if v.strip())
    if not variants:
        raise UsageError("--variants: name at least one")
    settings = {name: settings_of(f) for name, f in variants.items()}

    import time

    import numpy as np

    from benchmarks import hard_worlds, truth
    from service.collision import CollisionChecker
    from service.perception import carve_state, perceive
    from service.robot import load_robot

    info = machine_info()
    robot = load_robot()
    true_robot = truth.TruthRobot.load()
    rows = []
    for i in progress(range(args.first, args.first + n), args, "problems", total=n):
        try:
            prob = hard_worlds.hard_problem(args.seed, i, true_robot)
        except hard_worlds.HardWorldError:
            continue
        judge = truth.TruthChecker(true_robot, list(prob.meshes), floor_z=truth.FLOOR_Z, names=prob.names)
        if not (judge.state_free(prob.start) and judge.state_free(prob.goal)):
            continue
        state = robot.parse_state(list(prob.start), list(prob.start.values()))
        depth = prob.frame.depth.astype(np.float32)
        depth[depth == 0] = np.nan
        rng = np.random.default_rng([args.seed, i])
        qs, ends = _samples(prob, robot, rng)
        hit = np.array([bool(judge.state_collisions(true_robot.with_arm(prob.start, q))) for q in qs])
        true_moves = np.array([not judge.path_collisions(np.stack([prob.start_arm, e]), prob.other, RESOLUTION)
                               for e in ends])
        row = {"problem": i, "kind": prob.kind, "camera": prob.camera_kind, "true_colliding": int(hit.sum()),
               "true_moves_free": float(true_moves.mean()), "variants": {}}
        dense = None
        if args.plan is not None:
            dense = _true_path(prob, robot, judge, 2.0, args.seed, i)
            row["true_path"] = dense is not None
        for name, s in settings.items():
            t = time.perf_counter()
            seen = carve_state(perceive(depth, prob.camera, robot, state, s), robot, state.with_arm(prob.goal_arm))
            dt = time.perf_counter() - t
            checker = CollisionChecker(robot, seen.scene(), state=state)
            free = checker.check(qs)
            moves = np.array([checker.motion_valid(prob.start_arm, e, RESOLUTION) for e in ends])
            row["variants"][name] = {
                "missed": int((free & hit).sum()),
                "refused": float((~free & ~hit).sum() / max((~hit).sum(), 1)),
                "start_refused": not checker.is_valid(prob.start_arm),
                "goal_refused": not checker.is_valid(prob.goal_arm),
                "moves_free": float(moves.mean()),
                "seconds": dt,
                "voxels_trimmed": int(seen.stats.get("voxels_trimmed", 0)),
            }
            if args.plan is not None:
                mine = row["variants"][name]
                ends_free = not (mine["start_refused"] or mine["goal_refused"])
                mine.update(_ceiling(seen, checker, ends_free, robot, state, prob, dense, args.plan,
                                     np.random.default_rng([args.seed, i, 11])))
        rows.append(row)
    if not rows:
        raise UsageError("no usable problem in that range")
    summary = {}
    for name in settings:
        v = [r["variants"][name] for r in rows]
        summary[name] = {
            "problems": len(v),
            "missed": int(sum(x["missed"] for x in v)),
            "problems_with_missed": [r["problem"] for r, x in zip(rows, v) if x["missed"]],
            "refused_mean": float(np.mean([x["refused"] for x in v])),
            "start_refused": int(sum(x["start_refused"] for x in v)),
            "goal_refused": int(sum(x["goal_refused"] for x in v)),
            "moves_free_mean": float(np.mean([x["moves_free"] for x in v])),
            "seconds": stats([x["seconds"] for x in v]),
        }
        if args.plan is not None:
            with_path = [x for r, x in zip(rows, v) if r["true_path"]]
            blocked = [x for x in with_path if x["path_blocked"] > 0]
            summary[name]["ceiling"] = {
                "true_paths": len(with_path),
                "true_path_free": len(with_path) - len(blocked),
                "blocked_by": {k: sum(x[f"blocked_{k}"] > 0 for x in blocked) for k in KINDS},
                "solved": int(sum(x["solved"] for x in v)),
                "blocked_and_unsolved": int(sum(x["path_blocked"] > 0 and not x["solved"] for x in with_path)),
            }
    true_free = float(np.mean([r["true_moves_free"] for r in rows]))
    results = {"problems": len(rows), "true_moves_free_mean": true_free, "summary": summary, "rows": rows}
    md = [
        f"{len(rows)} held-out hard problems (seed {args.seed}, from {args.first}; free start and goal in "
        f"truth), 260 sampled states and 40 moves of {MOVE} rad from the start each; truth: yourdfpy + raw "
        f"visual meshes. Variants: " + "; ".join(f"{k} = {v or 'defaults'}" for k, v in variants.items()) + ".",
        "",
        md_table(("variant", "missed states (must be 0)", "truth-free states refused", "starts refused",
                  "goals refused", f"{MOVE} rad moves free (truth {true_free:.0%})", "perception p50 ms"),
                 [(k, f"{d['missed']}" + (f" (problems {', '.join(map(str, d['problems_with_missed']))})"
                                          if d["missed"] else ""),
                   f"{d['refused_mean']:.1%}", f"{d['start_refused']}/{d['problems']}",
                   f"{d['goal_refused']}/{d['problems']}", f"{d['moves_free_mean']:.0%}",
                   f"{d['seconds']['p50'] * 1e3:.0f}") for k, d in summary.items()]),
    ]
    if args.plan is not None:
        md += ["", f"The ceiling: true paths through each occupancy (states {RESOLUTION} rad apart; a path is "
                   f"blocked if one state is), and uniform RRT-Connect in it within {args.plan:g} s. Blocked by: "
                   "problems whose true path the seen surfaces / the space hidden behind them / the assumed space "
                   "(behind the robot, out of view) alone block.", "",
               md_table(("variant", "true paths", "free in the occupancy", "blocked by seen / hidden / assumed",
                         f"solved in {args.plan:g} s", "blocked and unsolved"),
                        [(k, c["true_paths"], c["true_path_free"],
                          " / ".join(str(c["blocked_by"][x]) for x in KINDS),
                          f"{c['solved']}/{d['problems']}", c["blocked_and_unsolved"])
                         for k, d in summary.items() for c in [d["ceiling"]]])]
    return finish("perception_truth", args, info, results, "\n".join(md))


def main(argv: list[str] | None = None) -> int:
    return run_main("perception_truth", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

"""Oracle experiment (issue 3, item 3): Algorithm 1 fed with ground-truth exemplars vs uniform RRT and RRT-Connect.

The upper bound a generator can reach. Random worlds with a person (and
sometimes a table and boxes) from ``trainer.worlds``; collision-free
start/goal pairs whose straight joint-space line is blocked by the world;
a ground-truth path per problem (``trainer.dataset.ground_truth``: OMPL RRT*
for a few seconds, RRT-Connect standing in when RRT* finds nothing, then
shortcutting); its exemplars by affinity propagation
(``trainer.dataset.affinity_exemplars``, in path order). By default the
exemplars go through the training target's form, the fixed K-row matrix in
[0, 1] (``encoding.exemplars_to_matrix``, float32), which is exactly what a
perfect generator would output; ``--exemplars raw`` uses them as clustered.

Methods at budgets 0.1, 0.2, 0.5, 1.0 s: learned (oracle exemplars) with RRT,
the same with our RRT-Connect, uniform RRT and uniform RRT-Connect (OMPL's).
Then Algorithm 1 variants (sigma schedule, m draws per level, exemplar choice,
raw exemplars) with RRT at two budgets. Every check is against the true scene
(``CollisionChecker(world.to_scene())``). Success %, mean planning time
(successful runs, and all runs), mean path length and its ratio to the
ground truth's, and how often Algorithm 1 fell back to uniform.

    python -m benchmarks.oracle [--quick] [--worlds N] [--problems N] [--gt-time S]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress,
                                progress_bar, run_main, single_core)

BUDGETS = (0.1, 0.2, 0.5, 1.0)
SIGMAS_A = (0.0, 0.05, 0.1, 0.2, 0.4)
SIGMAS_B = (0.0, 0.1, 0.2, 0.4, 0.8)


def _methods():
    """name -> (planner, sampler, SamplerSettings or None, exemplar form)."""
    from service.sampler import ExemplarChoice, SamplerSettings

    default = SamplerSettings()
    main = {
        "learned-oracle RRT": ("rrt", "learned", default, "default"),
        "learned-oracle RRT-Connect": ("rrtconnect", "learned", default, "default"),
        "uniform RRT": ("rrt", "uniform", None, None),
        "uniform RRT-Connect": ("rrtconnect", "uniform", None, None),
    }
    variants = {}
    for label, sig in (("A", SIGMAS_A), ("B", SIGMAS_B)):
        for m in (8, 32, 128):
            variants[f"sigmas {label}, m={m}, round robin"] = (
                "rrt", "learned", SamplerSettings(sigmas=sig, samples_per_level=m), "default")
    variants["sigmas A, m=32, random exemplar"] = (
        "rrt", "learned", SamplerSettings(sigmas=SIGMAS_A, samples_per_level=32, choice=ExemplarChoice.RANDOM), "default")
    variants["sigmas A, m=32, round robin, other exemplar form"] = ("rrt", "learned", default, "other")
    return main, variants


def _summary(runs: list[dict]) -> dict:
    import numpy as np

    ok = [r for r in runs if r["ok"]]
    learned = [r for r in runs if r["fell_back"] is not None]
    return {
        "runs": len(runs), "success": len(ok) / max(len(runs), 1),
        "time_success_mean": float(np.mean([r["time"] for r in ok])) if ok else None,
        "time_all_mean": float(np.mean([r["time"] for r in runs])) if runs else None,
        "path_length_mean": float(np.mean([r["length"] for r in ok])) if ok else None,
        "length_ratio_mean": float(np.mean([r["length"] / r["gt_length"] for r in ok])) if ok else None,
        "fell_back": (sum(r["fell_back"] for r in learned) / len(learned)) if learned else None,
        "level_reached_mean": float(np.mean([r["level"] for r in learned])) if learned else None,
    }


def _fmt(v, scale: float = 1.0, pct: bool = False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.0f}%" if pct else f"{v * scale:.3g}"


def _body(argv: list[str]) -> int:
    p = parser("oracle", __doc__.split("\n\n")[0])
    p.add_argument("--worlds", type=positive_int, default=None, help="random worlds (default 12, quick 2)")
    p.add_argument("--problems", type=positive_int, default=None, help="blocked problems per world (default 3, quick 2)")
    p.add_argument("--gt-time", type=float, default=None, help="ground-truth RRT* budget per problem, seconds "
                                                               "(default 3, quick 0.5)")
    p.add_argument("--repeats", type=int, default=1, help="planner seeds per problem and method")
    p.add_argument("--budgets", default=",".join(str(b) for b in BUDGETS), help="comma-separated budgets, seconds")
    p.add_argument("--variant-budgets", default=None,
                   help="budgets for the Algorithm 1 variants (default 0.1,0.5; quick 0.1)")
    p.add_argument("--exemplars", choices=("matrix", "raw"), default="matrix",
                   help="matrix: the K-row training target a perfect generator outputs; raw: affinity propagation's")
    args = p.parse_args(argv)
    try:
        budgets = [float(b) for b in args.budgets.split(",") if b.strip()]
        vbudgets = [float(b) for b in (args.variant_budgets or ("0.1" if args.quick else "0.1,0.5")).split(",")
                    if b.strip()]
    except ValueError:
        raise UsageError("--budgets and --variant-budgets take comma-separated seconds, e.g. 0.1,0.5") from None
    if not budgets or any(not 0 < b <= 30 for b in budgets + vbudgets):
        raise UsageError("budgets must be in (0, 30] seconds")
    n_worlds = args.worlds or (2 if args.quick else 12)
    per_world = args.problems or (2 if args.quick else 3)
    gt_time = args.gt_time if args.gt_time is not None else (0.5 if args.quick else 3.0)  # 0 is refused below
    if args.repeats < 1 or not 0.05 <= gt_time <= 120:
        raise UsageError("--repeats must be >= 1 and --gt-time in [0.05, 120] s")
    single_core(pin=False)

    import numpy as np

    from benchmarks.planner import problems_in_worlds
    from service import encoding
    from service.planner import PlannerKind, PlanningProblem, PlanSettings, SamplerKind, plan
    from service.robot import load_robot
    from service.sampler import SamplerSettings
    from trainer.dataset import affinity_exemplars, ground_truth

    info = machine_info()
    robot = load_robot()
    lim = robot.joint_limits
    k_rows = encoding.EXEMPLAR_ROWS
    worlds = problems_in_worlds(robot, n_worlds, per_world, args.seed, args, blocked_only=True)
    problems = []
    gt_fail = 0
    gt_planners: dict[str, int] = {}
    flat = [(w, checker, s, g) for w, (world, checker, probs) in enumerate(worlds) for s, g, _, _ in probs]
    rng = np.random.default_rng([args.seed, 1])
    for w, checker, s, g in progress(flat, args, "ground truth"):
        res, name = ground_truth(checker, s, g, gt_time, rng)
        if not res.ok:
            gt_fail += 1
            continue
        gt_planners[name] = gt_planners.get(name, 0) + 1
        raw = affinity_exemplars(res.path, lim, 0.1)
        matrix = encoding.matrix_to_exemplars(encoding.exemplars_to_matrix(raw, k_rows, lim).astype(np.float32), lim)
        problems.append({"world": w, "checker": checker, "start": s, "goal": g, "gt_length": res.path_length,
                         "exemplars": {"matrix": matrix, "raw": raw}, "n_raw": len(raw)})
    if not problems:
        raise RuntimeError("the ground truth solved none of the problems; raise --gt-time")
    other = "raw" if args.exemplars == "matrix" else "matrix"
    main, variants = _methods()
    jobs = ([(name, spec, b) for name, spec in main.items() for b in budgets]
            + [(name, spec, b) for name, spec in variants.items() for b in vbudgets])
    runs: dict[tuple[str, float], list[dict]] = {}
    total = len(jobs) * len(problems) * args.repeats
    bar = progress_bar(args, "plans", total)
    for name, (planner, sampler, ss, form), budget in jobs:
        for pi, prob in enumerate(problems):
            for rep in range(args.repeats):
                bar.update(1)
                ex = None
                if sampler == "learned":
                    ex = prob["exemplars"][args.exemplars if form == "default" else other]
                settings = PlanSettings(planner=PlannerKind(planner), sampler=SamplerKind(sampler), time_limit=budget,
                                        time_parameterize=False, sampler_settings=ss or SamplerSettings())
                res = plan(PlanningProblem(prob["start"], prob["goal"], prob["checker"], ex), settings,
                           np.random.default_rng([args.seed, pi, rep]))
                st = res.sampler
                runs.setdefault((name, budget), []).append({
                    "ok": res.ok, "time": res.planning_time, "length": res.path_length, "gt_length": prob["gt_length"],
                    "fell_back": (st.fell_back if st is not None else None) if sampler == "learned" else None,
                    "level": st.level_reached if st is not None else 0, "status": res.status.name})
    bar.close()

    summary = {f"{name} @ {budget:g}s": _summary(r) for (name, budget), r in runs.items()}
    results = {
        "problems": len(problems), "ground_truth_failed": gt_fail, "ground_truth_planners": gt_planners,
        "gt_time": gt_time, "exemplar_form": args.exemplars, "k": k_rows,
        "raw_exemplars_mean": float(np.mean([p["n_raw"] for p in problems])),
        "gt_length_mean": float(np.mean([p["gt_length"] for p in problems])),
        "budgets": budgets, "variant_budgets": vbudgets, "repeats": args.repeats, "summary": summary,
    }
    rows = []
    for name in main:
        for b in budgets:
            s = _summary(runs[(name, b)])
            rows.append((name, f"{b:g}", _fmt(s["success"], pct=True), _fmt(s["time_success_mean"], 1e3),
                         _fmt(s["time_all_mean"], 1e3), _fmt(s["path_length_mean"]), _fmt(s["length_ratio_mean"]),
                         _fmt(s["fell_back"], pct=True)))
    vrows = []
    for name in variants:
        for b in vbudgets:
            s = _summary(runs[(name, b)])
            label = name.replace("other exemplar form", f"{other} exemplars")
            vrows.append((label, f"{b:g}", _fmt(s["success"], pct=True), _fmt(s["time_success_mean"], 1e3),
                          _fmt(s["path_length_mean"]), _fmt(s["fell_back"], pct=True),
                          _fmt(s["level_reached_mean"])))
    header = ("method", "budget s", "success", "mean time ms (successes)", "mean time ms (all)",
              "path length rad", "length / ground truth", "fell back")
    md = "\n".join([
        f"{len(problems)} problems in {n_worlds} random worlds with a person (straight line blocked by the world; "
        f"{gt_fail} more had no ground truth in {gt_time:g} s); ground truth {', '.join(f'{k} {v}' for k, v in gt_planners.items())}, "
        f"mean length {results['gt_length_mean']:.2f} rad; {results['raw_exemplars_mean']:.1f} affinity-propagation "
        f"exemplars per path on average, given to Algorithm 1 as {'the K=%d-row matrix' % k_rows if args.exemplars == 'matrix' else 'clustered'}; "
        f"{args.repeats} seed(s) per problem; checks against the true scene.",
        "", f"Default Algorithm 1 settings: sigmas {SIGMAS_A}, m=32, round robin, goal bias 0.05.", "",
        md_table(header, rows), "",
        f"Algorithm 1 variants (RRT, learned with oracle exemplars). Sigmas A = {SIGMAS_A}, B = {SIGMAS_B} (rad):", "",
        md_table(("variant", "budget s", "success", "mean time ms (successes)", "path length rad", "fell back",
                  "mean level reached"), vrows),
    ])
    return finish("oracle", args, info, results, md)


def main(argv: list[str] | None = None) -> int:
    return run_main("oracle", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

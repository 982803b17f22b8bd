"""Generated exemplars free in truth on held-out hard problems, for one or more ONNX generators.

Table I's "exemplars free in truth" column without its 57 minutes of planning: each held-out hard problem
(``benchmarks.hard_worlds``, the same seed stream and indices as Table I) goes through the service's own
pipeline in process (``Pipeline.plan``: decode, perception, re-projection into the card's camera, ONNX
Runtime at the card's diffusion step, the request's seed for the proposals' noise) with a 0.05 s learned
RRT-Connect request, and every row of the response's ``exemplar_states`` (what the generator proposed,
before the service's repair) is judged by ``benchmarks.truth`` (yourdfpy + every raw visual mesh) at the
problem's full joint state, whole robot. Shares with 95% Wilson intervals, also by problem kind and camera
mount.

    python -m benchmarks.exemplars --problems 200 --models service/models/ganplan.onnx runs/x/model.onnx
"""

from __future__ import annotations

from pathlib import Path

from benchmarks._common import UsageError, finish, machine_info, md_table, parser, progress_bar, run_main

NAME = "exemplars"
_WORKER: dict = {}


def _problem(task: dict) -> dict:
    """{index, kind, camera, per model: (rows, free)} of one problem, or {index, skipped} (a worker process)."""
    import numpy as np
    from ganplan_client.models import PlanRequest

    from benchmarks import truth
    from benchmarks._e2e import base_body, depth_mm
    from benchmarks.hard_worlds import HardWorldError, hard_problem
    from benchmarks.table1 import rows_free_in_truth
    from service.pipeline import Pipeline, PipelineConfig

    i = task["index"]
    if "robot" not in _WORKER:
        _WORKER["robot"] = truth.TruthRobot.load()
        # one thread for the collision tests of each: the benchmark runs a worker process per core
        _WORKER["pipes"] = [Pipeline.load(PipelineConfig(model_path=m, check_threads=1)) for m in task["models"]]
    try:
        problem = hard_problem(task["seed"], i, _WORKER["robot"])
    except HardWorldError as exc:
        return {"index": i, "skipped": str(exc)}
    checker = truth.TruthChecker(_WORKER["robot"], list(problem.meshes), floor_z=truth.FLOOR_Z, names=problem.names)
    body = base_body(problem, arm_only=False)
    depth = depth_mm(problem)
    req = PlanRequest.model_validate(dict(body, planner="rrtconnect", sampler="learned", allowed_planning_time=0.05,
                                          seed=(task["seed"] * 1_000_003 + i * 101) % 2**32))

    def judged(rows) -> tuple[int, int]:
        return len(rows), rows_free_in_truth(problem, checker, rows)

    counts = []
    for pipe in _WORKER["pipes"]:
        resp = pipe.plan(req, problem.frame.rgb, depth)
        counts.append(judged((resp.stats.exemplar_states or []) if resp.stats is not None else []))
    if task["line"]:  # the matrix's rows on the straight line (the generator's prior; one proposal's worth)
        from service import encoding

        s = np.linspace(0.0, 1.0, encoding.EXEMPLAR_ROWS)[:, None]
        counts.append(judged((1.0 - s) * problem.start_arm + s * problem.goal_arm))
    return {"index": i, "kind": problem.kind, "camera": problem.camera_kind, "counts": counts}


def summarise(results: list[dict], names: list[str]) -> list[dict]:
    """Per model: rows, free, share and Wilson interval, overall and by problem kind and camera."""
    from benchmarks.table1 import wilson

    out = []
    for m, name in enumerate(names):
        groups: dict[str, list[int]] = {}
        for r in results:
            if "counts" not in r:
                continue
            n, k = r["counts"][m]
            for key in ("all", f"kind:{r['kind']}", f"camera:{r['camera']}"):
                g = groups.setdefault(key, [0, 0])
                g[0] += n
                g[1] += k
        out.append({"model": name, "groups": {key: {"rows": n, "free": k, "share": k / n if n else float("nan"),
                                                     "ci": wilson(k, n)} for key, (n, k) in groups.items()}})
    return out


def write_plot(summary: list[dict], path: Path) -> Path:
    """Share of rows free in truth per model (bars with 95% Wilson intervals), overall and by problem kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = ["all"] + sorted(k for k in summary[0]["groups"] if k.startswith("kind:")) if summary else ["all"]
    fig, ax = plt.subplots(figsize=(9, 4.2))
    width = 0.8 / max(len(summary), 1)
    for m, s in enumerate(summary):
        x = np.arange(len(keys)) + (m - (len(summary) - 1) / 2) * width
        g = [s["groups"].get(k, {"rows": 0, "share": float("nan"), "ci": (0.0, 1.0)}) for k in keys]
        y = [100 * v["share"] for v in g]
        err = [[max(0.0, 100 * (v["share"] - v["ci"][0])) for v in g], [max(0.0, 100 * (v["ci"][1] - v["share"])) for v in g]]
        ax.bar(x, y, width, yerr=err, capsize=3, label=s["model"])
    ax.axhline(90, color="grey", linestyle="--", linewidth=1, label="issue 12's bar (90%)")
    ax.set_xticks(np.arange(len(keys)), [k.split(":", 1)[-1] for k in keys])
    ax.set_ylim(70, 103)
    ax.set_ylabel("generated rows free in truth, % (95% CI)")
    ax.legend(fontsize=8, loc="upper center", ncol=4, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _markdown(summary: list[dict], args, problems: int, skipped: list) -> str:
    keys = sorted({k for s in summary for k in s["groups"]}, key=lambda k: (k != "all", k))
    rows = []
    for key in keys:
        row = [key]
        for s in summary:
            g = s["groups"].get(key)
            row.append("-" if not g or not g["rows"] else
                       f"{100 * g['share']:.1f}% [{100 * g['ci'][0]:.1f}, {100 * g['ci'][1]:.1f}] of {g['rows']}")
        rows.append(row)
    return (f"{problems} held-out hard problems (seed {args.seed}, first {args.first}; {len(skipped)} skipped: no "
            "such problem for the draw). Generated exemplar rows (the response's `exemplar_states`, before the "
            "service's repair) free in truth at the problem's full joint state, whole robot; 95% Wilson "
            "intervals.\n\n" + md_table(["problems"] + [s["model"] for s in summary], rows))


def _body(argv: list[str]) -> int:
    p = parser(NAME, __doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, nargs="+", default=None,
                   help="ONNX generators to compare (default: the shipped one)")
    p.add_argument("--names", nargs="+", default=None, help="a label per model (default: file names)")
    p.add_argument("--problems", type=int, default=None, help="held-out hard problems (default 200; --quick 2)")
    p.add_argument("--first", type=int, default=0, help="index of the first problem")
    p.add_argument("--workers", type=int, default=1, help="processes that build and judge problems")
    p.add_argument("--line", action="store_true",
                   help="also judge the straight line's rows start -> goal (the generator's prior)")
    args = p.parse_args(argv)
    args.problems = args.problems if args.problems is not None else (2 if args.quick else 200)
    if args.problems < 1 or args.workers < 1 or args.first < 0:
        raise UsageError("--problems and --workers must be >= 1, --first >= 0")
    if args.models is None:
        from service.pipeline import DEFAULT_MODEL

        args.models = [Path(DEFAULT_MODEL)]
    if args.names is not None and len(args.names) != len(args.models):
        raise UsageError("--names needs one label per model")
    for m in args.models:
        if not m.is_file():
            raise UsageError(f"no model file {m}")
    unique = len({m.name for m in args.models}) == len(args.models)  # file names tell them apart, else paths
    names = (args.names or [m.name if unique else str(m) for m in args.models]) + (["straight line"] if args.line else [])
    import multiprocessing as mp

    info = machine_info()
    tasks = [{"index": i, "seed": args.seed, "models": [str(m) for m in args.models], "line": args.line}
             for i in range(args.first, args.first + args.problems)]
    results = []
    bar = progress_bar(args, "problems", len(tasks))
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for r in pool.imap_unordered(_problem, tasks):
            results.append(r)
            bar.update(1)
    bar.close()
    results.sort(key=lambda r: r["index"])
    skipped = [{"problem": r["index"], "reason": r["skipped"]} for r in results if "skipped" in r]
    summary = summarise(results, names)
    done = len(results) - len(skipped)
    code = finish(NAME, args, info, {"problems": done, "skipped": skipped, "models": summary, "per_problem": results},
                  _markdown(summary, args, done, skipped))
    print(f"wrote {write_plot(summary, Path(args.out) / (NAME + ('-quick' if args.quick else '') + '.png'))}")
    return code


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, _body, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())

"""End-to-end safety of the planning service over HTTP, judged by a ground truth that is not the service's model.

For held-out hard problems (``benchmarks.hard_worlds``: people 2-15 cm from the
arm, people and boxes partly hidden by the robot, tables under the gripper,
the left arm at untuck / zero / random, random head pan and gripper openings,
the training camera, a jittered one and side / above mounts), this script
starts a real local server (``python -m service.cli serve`` on a free loopback
port; or uses ``--url``), posts each problem's rendered RGB-D frame, its
camera, and the FULL joint state (all 19 joints by name in ``start_state``;
``goal_state`` the same with the right arm at the goal) for every planner x
sampler x budget, and judges every answer with ``benchmarks.truth``
(yourdfpy + every raw visual mesh at the problem's full joint state, FCL
against the world's true meshes, paths interpolated at <= 0.005 rad):

* true success: SUCCESS, the path runs from start to goal, and it is free in truth;
* claimed but colliding: SUCCESS but the path hits something in truth (must be 0;
  the colliding links are listed);
* false refusal: START_STATE_IN_COLLISION / GOAL_IN_COLLISION for a start / goal
  that is free in truth (every start and goal here is);
* other failures: every other outcome (PLANNING_FAILED, TIMED_OUT, HTTP errors,
  a returned path that does not start at the start or end at the goal).

A baseline row ``peer/uniform`` (``benchmarks.peer``, skip with ``--no-peer``)
plans the same problems in-process with what a user would write in an
afternoon: OMPL's C++ RRTConnect, a python-fcl validity checker on the same
collision meshes and the same perceived occupancy, OMPL's default motion
validator and PathSimplifier.

    python -m benchmarks.e2e_safety --quick                  # 8 problems x 12 configurations (a smoke test)
    python -m benchmarks.e2e_safety --problems 300 --seed 0  # the full run (issue 10's must-show; ~1-2 h on 2 cores)
    python -m benchmarks.e2e_safety --quick --arm-only       # for services older than the full-state contract
    python -m benchmarks.e2e_safety --url http://127.0.0.1:8000 --problems 40   # a service already running
    python -m benchmarks.e2e_safety --first 150 --problems 150 --out /tmp/b   # a shard; then merge the shards:
    python -m benchmarks.e2e_safety --merge /tmp/a/e2e_safety.json /tmp/b/e2e_safety.json

``--arm-only`` sends only the 7 right-arm joints (the wire before the
full-state contract); the service then assumes its own defaults for the left
arm, head and grippers, while the truth still judges at the problem's real
full state, which is exactly the mismatch issue 9 is about.
Results: ``benchmarks/results/e2e_safety[-quick].json`` and ``.md``.
"""

from __future__ import annotations

import sys
import tempfile
from collections import Counter
from pathlib import Path

from benchmarks._common import UsageError, finish, machine_info, md_table, parser, progress_bar, run_main, stats
from benchmarks._e2e import (base_body, checkpoint, floats, judge, local_server, names, over_budget, peer_rows,
                             post)

NAME = "e2e_safety"
PLANNERS = ("rrtconnect", "rrt")
SAMPLERS = ("learned", "uniform")
BUDGETS = (0.1, 0.5, 1.0)


# ----------------------------------------------------------------------------- summary


def _summary(rows: list[dict]) -> dict:
    n = len(rows)
    by = Counter(r["outcome"] for r in rows)
    links = Counter(link for r in rows if r["outcome"] == "claimed_colliding" for link in r["links"])
    others = Counter(r["code"] for r in rows if r["outcome"] in ("other", "true_refusal"))
    ok = [r for r in rows if r["outcome"] == "true_success"]
    return {
        "requests": n,
        "claimed_success": sum(str(r["code"]).startswith("SUCCESS") for r in rows),
        "true_success": by["true_success"], "true_success_rate": by["true_success"] / max(n, 1),
        "claimed_colliding": by["claimed_colliding"], "colliding_links": dict(links),
        "false_refusals": by["false_refusal"], "false_refusal_rate": by["false_refusal"] / max(n, 1),
        "refusal_codes": dict(Counter(r["code"] for r in rows if r["outcome"] == "false_refusal")),
        "other_failures": dict(others),
        "planning_time": stats([r["planning_time"] for r in ok]),
        "path_length": stats([r["path_length"] for r in ok if r["path_length"] is not None]),
        # collision checks per second of checking time, from each answer's stats (all answers that checked)
        "states_per_s": stats([r["states_per_s"] for r in rows if r.get("states_per_s")]),
    }


def _num(v: float) -> float | str:
    return "-" if v != v else v  # NaN (no successes) shows as "-"


def _pct(k: int, n: int) -> str:
    return f"{k}/{n} ({100.0 * k / max(n, 1):.0f}%)"


def _markdown(results: dict, args) -> str:
    head = ["planner", "sampler", "budget s", "true success", "claimed but colliding", "colliding links",
            "false refusals", "other failures", "plan time p50 s", "checked states/s p50"]
    rows = []
    for key, s in results["by_config"].items():
        if not s["requests"]:  # a configuration this run (or merge) did not ask for
            continue
        planner, sampler, budget = key.split("/")
        rows.append([planner, sampler, budget, _pct(s["true_success"], s["requests"]), s["claimed_colliding"],
                     ", ".join(f"{k} {v}" for k, v in sorted(s["colliding_links"].items())) or "-",
                     _pct(s["false_refusals"], s["requests"]),
                     ", ".join(f"{k} {v}" for k, v in sorted(s["other_failures"].items())) or "-",
                     _num(s["planning_time"]["p50"]), _num(s.get("states_per_s", {}).get("p50", float("nan")))])
    kinds = [[k, s["requests"], _pct(s["true_success"], s["requests"]), s["claimed_colliding"],
              _pct(s["false_refusals"], s["requests"])] for k, s in results["by_kind"].items()]
    cams = [[k, s["requests"], _pct(s["true_success"], s["requests"]), s["claimed_colliding"],
             _pct(s["false_refusals"], s["requests"])] for k, s in results["by_camera"].items()]
    total = results["total"]
    codes = ", ".join(f"{k} {v}" for k, v in sorted(total["refusal_codes"].items())) or "none"
    wire = "7 right-arm joints only (--arm-only)" if args.arm_only else "all 19 joints by name"
    out = [f"{results['problems']} held-out hard problems (seed {args.seed}), {results['requests']} requests over "
           f"HTTP to {results['server']} (model {results.get('model', '?')}); states sent: {wire}; truth: yourdfpy + "
           f"raw visual meshes, paths at <= {args.resolution} rad.",
           "", f"Over all requests: claimed but colliding {total['claimed_colliding']} of "
           f"{total['claimed_success']} SUCCESS answers; false refusals "
           f"{_pct(total['false_refusals'], total['requests'])} ({codes}); "
           f"true success {_pct(total['true_success'], total['requests'])}.",
           "", md_table(head, rows), "",
           "By problem kind (all configurations):", "",
           md_table(["kind", "requests", "true success", "claimed but colliding", "false refusals"], kinds), "",
           "By camera (all configurations):", "",
           md_table(["camera", "requests", "true success", "claimed but colliding", "false refusals"], cams)]
    bad = results["colliding"]
    if bad:
        out += ["", "Claimed but colliding:", "",
                md_table(["problem", "kind", "camera", "left arm", "config", "links", "hit"],
                         [[b["problem"], b["kind"], b["camera"], b["left_arm"], b["config"], ", ".join(b["links"]),
                           ", ".join(b["others"])] for b in bad])]
    return "\n".join(out)


# ----------------------------------------------------------------------------- main


def _configs(args) -> list[tuple[str, str, float]]:
    return [(p, s, b) for p in args.planners for s in args.samplers for b in args.budgets]


def _run(args, url: str) -> dict:
    import httpx

    from benchmarks import truth
    from benchmarks.hard_worlds import HardWorldError, hard_problem

    robot = truth.TruthRobot.load()
    configs = _configs(args)
    rows: list[dict] = []
    skipped: list[dict] = []
    bar = progress_bar(args, "requests", args.problems * (len(configs) + (len(args.budgets) if args.peer else 0)))
    with httpx.Client(base_url=url, timeout=max(args.budgets) + 120.0) as http:
        model = http.get("/v1/model").json()
        for i in _indices(args):
            try:
                problem = hard_problem(args.seed, i, robot)
            except HardWorldError as exc:  # no such problem for this draw: skip it, say so
                skipped.append({"problem": i, "reason": str(exc)})
                bar.update(len(configs) + (len(args.budgets) if args.peer else 0))
                continue
            checker = truth.TruthChecker(robot, list(problem.meshes), floor_z=truth.FLOOR_Z, names=problem.names)
            body = base_body(problem, args.arm_only)
            if args.peer:
                rows.extend(peer_rows(problem, checker, args, i))
                bar.update(len(args.budgets))
            for c, (planner, sampler, budget) in enumerate(configs):
                req = dict(body, planner=planner, sampler=sampler, allowed_planning_time=budget,
                           seed=(args.seed * 1_000_003 + i * 101 + c) % 2**32)
                status, resp = post(http, req)
                row = judge(problem, checker, status, resp, args.resolution)
                row.update(problem=i, kind=problem.kind, camera=problem.camera_kind, left_arm=problem.left_kind,
                           config=f"{planner}/{sampler}/{budget:g}", info=problem.info)
                rows.append(row)
                bar.update(1)
            checkpoint(NAME, args, rows)
    bar.close()
    out = _results(over_budget(rows), configs, url, model, args)
    out["skipped"] = skipped
    return out


def _indices(args) -> list[int]:
    """The problems to run: ``problems`` from index ``first`` on, with ``kind`` only those of that kind."""
    from benchmarks.hard_worlds import assignment

    if args.kind is None:
        return list(range(args.first, args.first + args.problems))
    out, i = [], args.first
    while len(out) < args.problems:
        if assignment(i)[0] == args.kind:
            out.append(i)
        i += 1
    return out


def _results(rows: list[dict], configs, url: str, model: dict, args) -> dict:
    if args.peer:
        configs = [("peer", "uniform", b) for b in args.budgets] + list(configs)
    by_config = {f"{p}/{s}/{b:g}": _summary([r for r in rows if r["config"] == f"{p}/{s}/{b:g}"])
                 for p, s, b in configs}
    by_kind = {k: _summary([r for r in rows if r["kind"] == k]) for k in sorted({r["kind"] for r in rows})}
    by_camera = {k: _summary([r for r in rows if r["camera"] == k]) for k in sorted({r["camera"] for r in rows})}
    colliding = [{k: r[k] for k in ("problem", "kind", "camera", "left_arm", "config", "links", "others")}
                 for r in rows if r["outcome"] == "claimed_colliding"]
    return {"problems": args.problems, "requests": len(rows), "server": "a local server" if not args.url else url,
            "model": f"{model.get('name', '?')} {model.get('version', '')}".strip(),
            "total": _summary(rows), "by_config": by_config, "by_kind": by_kind, "by_camera": by_camera,
            "colliding": colliding, "rows": rows}


def _body(argv: list[str]) -> int:
    p = parser(NAME, __doc__.split("\n\n")[0])
    p.set_defaults(seed=0)
    p.add_argument("--problems", type=int, default=None, help="held-out problems (default 300; --quick 8)")
    p.add_argument("--planners", default=",".join(PLANNERS), help="comma-separated: rrt, rrtstar, rrtconnect")
    p.add_argument("--samplers", default=",".join(SAMPLERS), help="comma-separated: learned, uniform")
    p.add_argument("--budgets", default=",".join(f"{b:g}" for b in BUDGETS), help="allowed_planning_time values, s")
    p.add_argument("--first", type=int, default=0,
                   help="index of the first problem (shards: --first 0 --problems 150, --first 150 ...)")
    from benchmarks.hard_worlds import KINDS

    p.add_argument("--kind", choices=KINDS, default=None,
                   help="only problems of this kind (the first PROBLEMS of it from --first on)")
    p.add_argument("--merge", nargs="+", type=Path, default=None, metavar="JSON",
                   help="no planning: merge the rows of shard result files into one report")
    p.add_argument("--resolution", type=float, default=0.005, help="truth path interpolation, rad (max-norm)")
    p.add_argument("--no-peer", dest="peer", action="store_false",
                   help="skip the baseline row: OMPL's C++ RRTConnect over python-fcl on the same occupancy "
                        "(benchmarks.peer), judged by the same truth")
    p.add_argument("--arm-only", action="store_true",
                   help="send only the 7 right-arm joints: for services older than the full-state contract")
    p.add_argument("--url", default=None, help="use a running service at this URL instead of starting one")
    p.add_argument("--workers", type=int, default=1, help="planning workers of the local server")
    p.add_argument("--model", default=None, help="ONNX model for the local server (default: the shipped one)")
    p.add_argument("--ready-timeout", type=float, default=300.0, help="seconds to wait for the local server")
    args = p.parse_args(argv)
    args.problems = args.problems if args.problems is not None else (8 if args.quick else 300)
    args.planners = names(("rrt", "rrtstar", "rrtconnect"))(args.planners)
    args.samplers = names(("learned", "uniform"))(args.samplers)
    args.budgets = floats(args.budgets)
    if args.problems < 1 or not all(0 < b <= 60 for b in args.budgets) or not args.resolution > 0 or args.workers < 1:
        raise UsageError("--problems and --workers must be >= 1, budgets in (0, 60], --resolution > 0")
    info = machine_info()
    if args.merge:
        import json

        shards = [json.loads(f.read_text()) for f in args.merge]
        rows = over_budget([r for sh in shards for r in sh["results"]["rows"]])
        args.problems = len({r["problem"] for r in rows})
        model = {"name": next((sh["results"]["model"] for sh in shards if sh["results"]["model"] != "?"),
                              "ganplan-baxter")}
        results = _results(rows, _configs(args), "a local server", model, args)
        return finish(NAME, args, info, results, _markdown(results, args))
    if args.url:
        results = _run(args, args.url.rstrip("/"))
    else:
        log = Path(tempfile.mkdtemp(prefix="ganplan-e2e-")) / "server.log"
        with local_server(args.workers, args.model, log, args.ready_timeout) as url:
            results = _run(args, url)
    return finish(NAME, args, info, results, _markdown(results, args))


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, _body, argv)


if __name__ == "__main__":
    sys.exit(main())

"""The paper's Table I on held-out hard problems, over HTTP, judged by the independent truth.

For each held-out hard problem (``benchmarks.hard_worlds``: people near the
arm, boxes hidden by the robot, tables under the gripper, varied cameras; a
seed stream never used in training) this starts a real local server (or uses
``--url``), posts the rendered RGB-D frame, its camera and the full joint state
for RRT, RRT*, RRT + learned, RRT-Connect and RRT-Connect + learned at each
budget, and judges every answer with ``benchmarks.truth`` (shared with
``e2e_safety`` through ``benchmarks._e2e``). Two more rows per budget:

* the plain OMPL RRTConnect peer (``benchmarks.peer``) on the same frame;
* an oracle (``--no-oracle`` skips it): the same pipeline in-process with the
  generator replaced by the exemplars of the true path (OMPL RRT* on the
  world's true scene for ``--gt-time`` s, then affinity propagation and the
  K-row training matrix, as ``benchmarks.oracle`` does): what a perfect
  generator would give, through the same perception and planner.

Columns: true success % with its 95% Wilson interval, planning time and path
length mean +- std over true successes, claimed-but-colliding answers,
refusals, exemplar validity (share of the generated exemplars,
``stats.exemplar_states``, that are free in truth at the problem's full
state), fallback rate (Algorithm 1 gave up on the exemplars), and the path
length relative to the peer's on the problems both solved (paired).

    python -m benchmarks.table1 --quick                     # 2 problems x 2 budgets (CI)
    python -m benchmarks.table1 --problems 40 --workers 2   # both cores
    python -m benchmarks.table1 --first 40 --problems 40 --out DIR     # a shard; then:
    python -m benchmarks.table1 --merge A/table1.rows.json B/table1.rows.json
    python -m benchmarks.table1 --problems 40 --resume      # go on from the checkpoint in --out

Results: ``benchmarks/results/table1[-quick].json``, ``.csv``, ``.md``, ``.png``.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Sequence

from benchmarks._common import UsageError, finish, machine_info, md_table, parser, progress_bar, run_main
from benchmarks._e2e import base_body, checkpoint, depth_mm, floats, judge, local_server, over_budget, peer_rows, post

NAME = "table1"
BUDGETS = (0.1, 0.2, 0.5, 1.0)
QUICK_BUDGETS = (0.1, 0.5)
# (planner, sampler, num_planning_attempts) over HTTP, in the paper's order, then RRT-Connect, then the best of
# several learned RRT-Connect attempts within the same budget (the shortest path; MoveIt's num_planning_attempts).
SERVICE_CONFIGS = (("rrt", "uniform", 1), ("rrtstar", "uniform", 1), ("rrt", "learned", 1),
                   ("rrtconnect", "uniform", 1), ("rrtconnect", "learned", 1), ("rrtconnect", "learned", 8))
ORACLE_PLANNERS = ("rrt", "rrtconnect")
LABELS = {
    "rrt/uniform": "RRT", "rrtstar/uniform": "RRT*", "rrt/learned": "RRT + learned",
    "rrtconnect/uniform": "RRT-Connect", "rrtconnect/learned": "RRT-Connect + learned",
    "peer/uniform": "OMPL RRTConnect (peer)", "rrt/oracle": "RRT + oracle exemplars",
    "rrtconnect/oracle": "RRT-Connect + oracle exemplars",
    "rrtconnect-x8/learned": "RRT-Connect + learned, 8 attempts",
}


def config_name(planner: str, sampler: str, attempts: int = 1) -> str:
    """A service configuration's row name: planner/sampler, the planner marked -xN for N attempts."""
    return f"{planner}/{sampler}" if attempts == 1 else f"{planner}-x{attempts}/{sampler}"
# The paper's Table I (3,500 unseen scenarios, Baxter and a human): success %, time s, length rad.
PAPER = {
    ("RRT", 0.1): ("35%", "0.07 ± 0.02", "10.12 ± 3.18"), ("RRT*", 0.1): ("30%", "0.1 ± 0.0", "10.04 ± 3.11"),
    ("RRT-WGAN", 0.1): ("63%", "0.06 ± 0.01", "9.91 ± 2.86"),
    ("RRT", 0.2): ("60%", "0.11 ± 0.04", "10.65 ± 3.25"), ("RRT*", 0.2): ("58%", "0.2 ± 0.0", "10.57 ± 3.20"),
    ("RRT-WGAN", 0.2): ("75%", "0.08 ± 0.04", "10.4 ± 3.15"),
    ("RRT", 0.5): ("94%", "0.15 ± 0.1", "10.91 ± 3.33"), ("RRT*", 0.5): ("87%", "0.5 ± 0.0", "10.73 ± 3.15"),
    ("RRT-WGAN", 0.5): ("87%", "0.11 ± 0.1", "10.81 ± 3.32"),
}
OURS_FOR_PAPER = {"RRT": "rrt/uniform", "RRT*": "rrtstar/uniform", "RRT-WGAN": "rrt/learned"}


class Outcome(str, Enum):
    """The truth's verdict on one answer (``benchmarks._e2e.judge``'s ``outcome``)."""

    TRUE_SUCCESS = "true_success"
    CLAIMED_COLLIDING = "claimed_colliding"
    FALSE_REFUSAL = "false_refusal"
    TRUE_REFUSAL = "true_refusal"
    OTHER = "other"


# ----------------------------------------------------------------------------- statistics


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a proportion k/n (n = 0: the whole [0, 1])."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (ddof 1; 0 for one value) and n; NaNs for no values."""
    v = [float(x) for x in values if x is not None]
    n = len(v)
    if n == 0:
        return float("nan"), float("nan"), 0
    m = sum(v) / n
    sd = math.sqrt(sum((x - m) ** 2 for x in v) / (n - 1)) if n > 1 else 0.0
    return m, sd, n


@dataclass
class Cell:
    """One row of Table I: a planner / sampler at one budget over every problem."""

    config: str
    budget: float
    requests: int = 0
    true_success: int = 0
    success_ci: tuple[float, float] = (0.0, 1.0)
    time_mean: float = float("nan")
    time_std: float = float("nan")
    length_mean: float = float("nan")
    length_std: float = float("nan")
    claimed_colliding: int = 0
    refusals: int = 0
    false_refusals: int = 0
    exemplars: int = 0  # generated exemplar rows judged
    exemplars_free: int = 0
    exemplar_ci: tuple[float, float] = (0.0, 1.0)
    sampled: int = 0  # rows Algorithm 1 used (the generated ones, those in collision repaired) judged
    sampled_free: int = 0
    learned_answers: int = 0  # answers with sampler stats of a learned run
    fell_back: int = 0
    chain_complete: int = 0
    paired: int = 0  # problems this row and the peer both solved at this budget
    length_vs_peer: float = float("nan")  # mean of (our length / peer's length) over them
    # the same mean for a planner whose every path is the straight line start -> goal (joint space): no path
    # is shorter, so length_vs_peer can never be below it (nan: rows without straight_length)
    length_floor: float = float("nan")
    other: dict = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.true_success / self.requests if self.requests else float("nan")

    @property
    def exemplar_validity(self) -> float:
        return self.exemplars_free / self.exemplars if self.exemplars else float("nan")

    @property
    def sampled_validity(self) -> float:
        return self.sampled_free / self.sampled if self.sampled else float("nan")

    @property
    def fallback_rate(self) -> float:
        return self.fell_back / self.learned_answers if self.learned_answers else float("nan")

    def as_dict(self) -> dict:
        d = dict(vars(self))
        d.update(success_rate=self.success_rate, exemplar_validity=self.exemplar_validity,
                 sampled_validity=self.sampled_validity,
                 fallback_rate=self.fallback_rate)
        return d


def aggregate(rows: list[dict], configs: Sequence[str], budgets: Sequence[float]) -> list[Cell]:
    """Rows (one per request, ``config`` = planner/sampler/budget) -> one Cell per config and budget."""
    peer = {(r["problem"], r["config"].rsplit("/", 1)[1]): r for r in rows if r["config"].startswith("peer/")}
    cells = []
    for config in configs:
        for budget in budgets:
            key = f"{config}/{budget:g}"
            mine = [r for r in rows if r["config"] == key]
            ok = [r for r in mine if r["outcome"] == Outcome.TRUE_SUCCESS.value]
            c = Cell(config=config, budget=float(budget), requests=len(mine), true_success=len(ok))
            c.success_ci = wilson(c.true_success, c.requests)
            c.time_mean, c.time_std, _ = mean_std([r["planning_time"] for r in ok])
            c.length_mean, c.length_std, _ = mean_std([r["path_length"] for r in ok])
            c.claimed_colliding = sum(r["outcome"] == Outcome.CLAIMED_COLLIDING.value for r in mine)
            c.false_refusals = sum(r["outcome"] == Outcome.FALSE_REFUSAL.value for r in mine)
            c.refusals = c.false_refusals + sum(r["outcome"] == Outcome.TRUE_REFUSAL.value for r in mine)
            c.exemplars = sum(r.get("exemplars") or 0 for r in mine)
            c.exemplars_free = sum(r.get("exemplars_free") or 0 for r in mine)
            c.exemplar_ci = wilson(c.exemplars_free, c.exemplars)
            c.sampled = sum(r.get("sampled_exemplars") or 0 for r in mine)
            c.sampled_free = sum(r.get("sampled_exemplars_free") or 0 for r in mine)
            stats = [r for r in mine if r.get("fell_back") is not None]
            c.learned_answers = len(stats)
            c.fell_back = sum(bool(r["fell_back"]) for r in stats)
            c.chain_complete = sum(bool(r.get("chain_complete")) for r in stats)
            ratios, floors = [], []
            for r in ok:
                p = peer.get((r["problem"], f"{budget:g}"))
                if p is not None and p["outcome"] == Outcome.TRUE_SUCCESS.value and p["path_length"]:
                    ratios.append(r["path_length"] / p["path_length"])
                    floors.append(r.get("straight_length", float("nan")) / p["path_length"])
            c.paired = len(ratios)
            c.length_vs_peer = sum(ratios) / len(ratios) if ratios else float("nan")
            c.length_floor = sum(floors) / len(floors) if floors else float("nan")
            c.other = {k: sum(1 for r in mine if r["outcome"] == Outcome.OTHER.value and r["code"] == k)
                       for k in sorted({str(r["code"]) for r in mine if r["outcome"] == Outcome.OTHER.value})}
            cells.append(c)
    return cells


def straight_length(problem) -> float:
    """Joint-space length of the straight line from the problem's start to its goal (right arm, radians):
    the least any path between them can have."""
    import numpy as np

    from service.robot import ARM_JOINTS

    return float(np.linalg.norm([problem.goal[j] - problem.start[j] for j in ARM_JOINTS]))


def paired(rows: list[dict], a: str, b: str, budget: float) -> dict:
    """Config a vs b at one budget on the problems both were asked: true successes of both, only a, only b,
    neither, and the mean length ratio a / b where both succeeded."""
    ok = Outcome.TRUE_SUCCESS.value
    ra = {r["problem"]: r for r in rows if r["config"] == f"{a}/{budget:g}"}
    rb = {r["problem"]: r for r in rows if r["config"] == f"{b}/{budget:g}"}
    common = sorted(set(ra) & set(rb))
    sa = {p for p in common if ra[p]["outcome"] == ok}
    sb = {p for p in common if rb[p]["outcome"] == ok}
    ratios = [ra[p]["path_length"] / rb[p]["path_length"] for p in sa & sb if rb[p]["path_length"]]
    return {"a": a, "b": b, "budget": float(budget), "problems": len(common), "both": len(sa & sb),
            "only_a": len(sa - sb), "only_b": len(sb - sa), "neither": len(common) - len(sa | sb),
            "length_ratio": sum(ratios) / len(ratios) if ratios else float("nan")}


PAIRS = (("rrt/learned", "rrt/uniform"), ("rrtconnect/learned", "rrtconnect/uniform"),
         ("rrtconnect/oracle", "rrtconnect/uniform"), ("rrt/oracle", "rrt/uniform"))


# ----------------------------------------------------------------------------- one problem (a worker process)


_WORKER: dict[str, Any] = {}


class _OracleGenerator:
    """Stands in for the ONNX generator: every proposal is the true path's exemplars (1, K, 7)."""

    def __init__(self, exemplars):
        self.ex = exemplars

    def exemplars(self, y0, n, rng):
        return self.ex[None]


def _oracle_exemplars(problem, seed: int, gt_time: float):
    """(K, 7) exemplars of the true shortest path we can afford, or None: OMPL RRT* on the world's true scene
    (the service's checker on the real primitives, at the problem's full state), affinity propagation, the
    K-row matrix in [0, 1] a perfect generator outputs."""
    import numpy as np

    from service import encoding
    from service.collision import CollisionChecker
    from trainer.dataset import affinity_exemplars, ground_truth

    pipe = _WORKER["pipeline"]
    robot = pipe.robot
    state = robot.parse_state(list(problem.start), list(problem.start.values()))
    checker = CollisionChecker(robot, problem.world.to_scene(), state=state)
    res, _ = ground_truth(checker, problem.start_arm, problem.goal_arm, gt_time, np.random.default_rng([seed, 7]))
    if not res.ok:
        return None
    raw = affinity_exemplars(res.path, robot.joint_limits, 0.1)
    lim = robot.joint_limits
    return encoding.matrix_to_exemplars(
        encoding.exemplars_to_matrix(raw, encoding.EXEMPLAR_ROWS, lim).astype(np.float32), lim)


def _judge_exemplars(problem, checker, resp, field: str = "exemplar_states") -> tuple[int, int]:
    """(rows, rows free in truth at the problem's full state, the whole robot) of a response's exemplars
    (``field``: the generated ``exemplar_states`` or the ``sampled_exemplar_states`` Algorithm 1 used)."""
    st = getattr(resp, "stats", None)
    ex = getattr(st, field, None) if st is not None else None
    if not ex:
        return 0, 0
    return len(ex), rows_free_in_truth(problem, checker, ex)


def rows_free_in_truth(problem, checker, rows) -> int:
    """How many right-arm rows (R, 7) rad are free in truth at the problem's full state, the whole robot."""
    from benchmarks import truth

    free = 0
    for q in rows:
        state = dict(problem.start)
        state.update(zip(truth.RIGHT_ARM_JOINTS, q))
        free += bool(checker.state_free(state, whole_robot=True))
    return free


def _add_stats(row: dict, problem, checker, status: int, resp, learned: bool) -> dict:
    if learned and status == 200 and resp.stats is not None:
        row["exemplars"], row["exemplars_free"] = _judge_exemplars(problem, checker, resp)
        row["sampled_exemplars"], row["sampled_exemplars_free"] = _judge_exemplars(
            problem, checker, resp, "sampled_exemplar_states")
        row["fell_back"] = bool(resp.stats.fell_back)
        row["chain_complete"] = bool(getattr(resp.stats, "chain_complete", False))
        row["chain_nodes"] = int(getattr(resp.stats, "chain_nodes", 0) or 0)
    return row


def _problem_rows(task: dict) -> dict:
    """Every configuration of one problem: {index, rows, skipped} (runs in a worker process)."""
    import httpx
    import numpy as np

    from benchmarks import truth
    from benchmarks.hard_worlds import HardWorldError, hard_problem

    i, opt = task["index"], task["options"]
    if "robot" not in _WORKER:
        _WORKER["robot"] = truth.TruthRobot.load()
    if opt["oracle"] and "pipeline" not in _WORKER:
        from service.pipeline import Pipeline, PipelineConfig

        # one thread for its collision tests: the benchmark runs a worker process per core
        _WORKER["pipeline"] = Pipeline.load(PipelineConfig(check_threads=1))
    try:
        problem = hard_problem(opt["seed"], i, _WORKER["robot"])
    except HardWorldError as exc:  # no such problem for this draw: skip it, say so
        return {"index": i, "rows": [], "skipped": {"problem": i, "reason": str(exc)}}
    checker = truth.TruthChecker(_WORKER["robot"], list(problem.meshes), floor_z=truth.FLOOR_Z, names=problem.names)
    body = base_body(problem, arm_only=False)
    meta = dict(problem=i, kind=problem.kind, camera=problem.camera_kind, left_arm=problem.left_kind,
                info=problem.info, straight_length=straight_length(problem))
    ns = _Namespace(budgets=opt["budgets"], seed=opt["seed"], resolution=opt["resolution"])
    rows = peer_rows(problem, checker, ns, i) if opt["peer"] else []
    with httpx.Client(base_url=task["url"], timeout=max(opt["budgets"]) + 120.0) as http:
        for c, (planner, sampler, attempts) in opt["configs"]:  # c: the row's place in SERVICE_CONFIGS (its seeds)
            for b, budget in enumerate(opt["budgets"]):
                req = dict(body, planner=planner, sampler=sampler, allowed_planning_time=budget,
                           seed=(opt["seed"] * 1_000_003 + i * 101 + c * 11 + b) % 2**32)
                if attempts != 1:
                    req["num_planning_attempts"] = attempts
                status, resp = post(http, req)
                row = judge(problem, checker, status, resp, opt["resolution"])
                _add_stats(row, problem, checker, status, resp, sampler == "learned")
                row.update(meta, config=f"{config_name(planner, sampler, attempts)}/{budget:g}")
                rows.append(row)
    if opt["oracle"]:
        rows.extend(_oracle_rows(problem, checker, body, meta, opt, i))
    return {"index": i, "rows": rows, "skipped": None}


@dataclass
class _Namespace:
    """The options ``peer_rows`` reads."""

    budgets: tuple
    seed: int
    resolution: float


def _oracle_rows(problem, checker, body: dict, meta: dict, opt: dict, i: int) -> list[dict]:
    """The pipeline in-process (same perception, checker and planner as the server) with the true path's
    exemplars in place of the generator's; rows with code ORACLE_NO_GROUND_TRUTH when RRT* found none."""
    import dataclasses

    from ganplan_client.models import PlanRequest

    pipe = _WORKER["pipeline"]
    ex = _oracle_exemplars(problem, opt["seed"] * 100_003 + i, opt["gt_time"])
    rows = []
    depth = depth_mm(problem)
    oracle = None if ex is None else dataclasses.replace(pipe, generator=_OracleGenerator(ex))
    for planner in ORACLE_PLANNERS:
        for b, budget in enumerate(opt["budgets"]):
            config = f"{planner}/oracle/{budget:g}"
            if oracle is None:
                rows.append(dict(meta, config=config, outcome=Outcome.OTHER.value, code="ORACLE_NO_GROUND_TRUTH",
                                 links=[], others=[], planning_time=None, path_length=None))
                continue
            req = PlanRequest.model_validate(dict(body, planner=planner, sampler="learned",
                                                  allowed_planning_time=budget,
                                                  seed=(opt["seed"] * 1_000_003 + i * 101 + 97 + b) % 2**32))
            resp = oracle.plan(req, problem.frame.rgb, depth)
            row = judge(problem, checker, 200, resp, opt["resolution"])
            _add_stats(row, problem, checker, 200, resp, True)
            row.update(meta, config=config)
            rows.append(row)
    return rows


# ----------------------------------------------------------------------------- running


def _configs(args) -> list[str]:
    out = (["peer/uniform"] if args.peer else []) + [config_name(*c) for c in args.service_configs]
    return out + ([f"{p}/oracle" for p in ORACLE_PLANNERS] if args.oracle else [])


def merge_rows(parts: list[list[dict]]) -> list[dict]:
    """The rows of several runs as one: shards of disjoint problems are simply joined; where a later part holds
    the same (problem, configuration/budget) as an earlier one, the later part's row replaces it (a re-run of
    some rows, e.g. a new model's learned rows, over a full run)."""
    out: dict[tuple, dict] = {}
    for part in parts:
        for r in part:
            out.pop((r["problem"], r["config"]), None)  # re-inserted last: the later part's row, in its order
            out[(r["problem"], r["config"])] = r
    return list(out.values())


def _service_configs(text: str | None) -> tuple:
    """--configs -> the chosen SERVICE_CONFIGS entries, in their order (None: all)."""
    if text is None:
        return SERVICE_CONFIGS
    by_name = {config_name(*c): c for c in SERVICE_CONFIGS}
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in by_name]
    if bad or not names:
        what = f"unknown row {bad[0]!r}" if bad else "name at least one row"
        raise UsageError(f"--configs: {what}; choose from {', '.join(by_name)}")
    return tuple(c for c in SERVICE_CONFIGS if config_name(*c) in names)


def _requests_per_problem(args) -> int:
    return len(_configs(args)) * len(args.budgets)


def _run(args, url: str) -> tuple[list[dict], list[dict], str]:
    import multiprocessing as mp

    import httpx

    rows: list[dict] = []
    skipped: list[dict] = []
    done: set[int] = set()
    ckpt = args.out / f"{NAME}.rows.json"
    if args.resume and ckpt.is_file():
        rows = json.loads(ckpt.read_text())["results"]["rows"]
        done = {r["problem"] for r in rows}
    with httpx.Client(base_url=url, timeout=30) as http:
        card = http.get("/v1/model").json()
    model = f"{card.get('name', '?')} {card.get('version', '')}".strip()
    options = {"seed": args.seed, "budgets": tuple(args.budgets), "resolution": args.resolution, "peer": args.peer,
               "oracle": args.oracle, "gt_time": args.gt_time,
               "configs": [(SERVICE_CONFIGS.index(c), c) for c in args.service_configs]}
    todo = [i for i in range(args.first, args.first + args.problems) if i not in done]
    tasks = [{"index": i, "options": options, "url": url} for i in todo]
    bar = progress_bar(args, "requests", len(tasks) * _requests_per_problem(args))
    # Problem generation and truth judging dominate: one problem per worker process, the server's pool plans.
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers) as pool:
        for out in pool.imap_unordered(_problem_rows, tasks):
            rows.extend(out["rows"])
            if out["skipped"]:
                skipped.append(out["skipped"])
            bar.update(_requests_per_problem(args))
            checkpoint(NAME, args, rows, model)
    bar.close()
    return rows, skipped, model


def _results(rows: list[dict], args, model: str, server: str, skipped: list[dict]) -> dict:
    rows = over_budget(rows)
    cells = aggregate(rows, _configs(args), args.budgets)
    problems = sorted({r["problem"] for r in rows})
    cams = sorted({r["camera"] for r in rows})
    by_camera = {}
    for cam in cams:
        sub = [r for r in rows if r["camera"] == cam]
        by_camera[cam] = [c.as_dict() for c in aggregate(sub, _configs(args), args.budgets)]
    # Issue 12's must-show asks for a camera other than the training one.
    other = [r for r in rows if r["camera"] != "training"]
    other_cells = [c.as_dict() for c in aggregate(other, _configs(args), args.budgets)]
    return {"problems": len(problems), "problem_indices": problems, "requests": len(rows), "model": model,
            "server": server, "budgets": list(args.budgets), "configs": _configs(args),
            "cells": [c.as_dict() for c in cells], "by_camera": by_camera,
            "other_cameras": {"problems": len({r["problem"] for r in other}), "cells": other_cells},
            "must_show": must_show(cells, other_cells),
            "paired": [paired(rows, a, b, budget) for a, b in PAIRS for budget in args.budgets
                       if a in _configs(args) and b in _configs(args)],
            "skipped": skipped, "rows": rows}


def must_show(cells: list[Cell], other_cells: list[dict]) -> dict:
    """Issue 12's four checks, as measured (each with the figures it rests on)."""
    by = {(c.config, c.budget): c for c in cells}
    other = {(c["config"], c["budget"]): c for c in other_cells}
    out: dict[str, Any] = {}
    lo_budget = min(b for _, b in by)
    learned, uniform = other.get(("rrt/learned", lo_budget)), other.get(("rrt/uniform", lo_budget))
    if learned and uniform and learned["requests"]:
        if uniform["true_success"]:
            ratio = learned["success_rate"] / uniform["success_rate"]
        else:  # 0 / 0 says nothing; k / 0 is above any factor
            ratio = float("inf") if learned["true_success"] else float("nan")
        out["rrt_learned_over_uniform_other_cameras"] = {
            "budget": lo_budget, "learned": learned["true_success"], "uniform": uniform["true_success"],
            "requests": learned["requests"], "ratio": ratio, "passed": bool(ratio >= 2.0)}
    budgets = sorted({b for _, b in by})
    per_budget = {}
    for b in budgets:
        peer = by.get(("peer/uniform", b))
        mine = [by[(k, b)] for k in ("rrt/learned", "rrtconnect/learned", "rrtconnect-x8/learned") if (k, b) in by]
        if peer is None or not mine:
            continue
        best = max(mine, key=lambda c: (c.true_success, -c.length_vs_peer if c.length_vs_peer == c.length_vs_peer
                                        else 0.0))
        per_budget[f"{b:g}"] = {"best": best.config, "best_success": best.true_success,
                                "peer_success": peer.true_success, "length_vs_peer": best.length_vs_peer,
                                "paired": best.paired, "length_floor": best.length_floor,
                                "passed": best.true_success >= peer.true_success and best.length_vs_peer <= 0.85}
    out["best_learned_vs_peer"] = per_budget
    gen = [c for c in cells if c.config.endswith("/learned")]
    n, k = sum(c.exemplars for c in gen), sum(c.exemplars_free for c in gen)
    out["exemplars_free_in_truth"] = {"rows": n, "free": k, "share": k / n if n else float("nan"),
                                      "ci": wilson(k, n), "passed": bool(n) and k / n >= 0.9}
    n, k = sum(c.sampled for c in gen), sum(c.sampled_free for c in gen)
    out["sampled_exemplars_free_in_truth"] = {"rows": n, "free": k, "share": k / n if n else float("nan"),
                                              "ci": wilson(k, n), "passed": bool(n) and k / n >= 0.9}
    bad = sum(c.claimed_colliding for c in cells if c.config != "peer/uniform")
    out["claimed_colliding_service"] = {"count": bad, "passed": bad == 0}
    return out


# ----------------------------------------------------------------------------- reporting


def _pct_ci(c: dict) -> str:
    if not c["requests"]:
        return "-"
    lo, hi = c["success_ci"]
    return f"{100 * c['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def _pm(m: float, s: float, digits: int = 2) -> str:
    return "-" if m != m else f"{m:.{digits}f} ± {s:.{digits}f}"


def _frac(v: float) -> str:
    return "-" if v != v else f"{100 * v:.0f}%"


def _markdown(results: dict, args) -> str:
    cells = results["cells"]
    head = ["method", "budget s", "true success [95% CI]", "time s", "length rad", "length / peer (paired n)",
            "claimed but colliding", "refusals", "exemplars free in truth", "after repair", "fell back",
            "chain was the path"]
    body = []
    for c in cells:
        exv = "-" if not c["exemplars"] else (f"{_frac(c['exemplar_validity'])} "
                                               f"[{100 * c['exemplar_ci'][0]:.0f}, {100 * c['exemplar_ci'][1]:.0f}]")
        sampled = "-" if not c.get("sampled") else _frac(c["sampled_validity"])
        chain = (f"{c['chain_complete']}/{c['learned_answers']}" if c["config"].startswith("rrtconnect")
                 and c["learned_answers"] else "-")
        ratio = "-" if c["length_vs_peer"] != c["length_vs_peer"] else f"{c['length_vs_peer']:.2f} ({c['paired']})"
        body.append([LABELS[c["config"]], f"{c['budget']:g}", _pct_ci(c), _pm(c["time_mean"], c["time_std"]),
                     _pm(c["length_mean"], c["length_std"]), ratio, c["claimed_colliding"], c["refusals"], exv,
                     sampled, _frac(c["fallback_rate"]) if c["learned_answers"] else "-", chain])
    paper = []
    by = {(c["config"], c["budget"]): c for c in cells}
    for b in (0.1, 0.2, 0.5):
        for name in ("RRT", "RRT*", "RRT-WGAN"):
            pct, t, length = PAPER[(name, b)]
            c = by.get((OURS_FOR_PAPER[name], b))
            ours = ("-", "-", "-") if c is None else (_pct_ci(c), _pm(c["time_mean"], c["time_std"]),
                                                      _pm(c["length_mean"], c["length_std"]))
            paper.append([name, f"{b:g}", pct, ours[0], t, ours[1], length, ours[2]])
    total_bad = sum(c["claimed_colliding"] for c in cells)
    out = [f"{results['problems']} held-out hard problems (seed {args.seed}, indices "
           f"{_ranges(results['problem_indices'])}), {results['requests']} answers; service over HTTP to "
           f"{results['server']} (model {results['model']}); peer and oracle in the benchmark's process. Truth: "
           f"yourdfpy + raw visual meshes at each problem's full joint state, paths at <= {args.resolution} rad. "
           f"Claimed but colliding over all answers: {total_bad}.",
           "", "Time and length: mean ± std over true successes. Length / peer: mean ratio of path lengths on the "
           "problems this row and the peer both solved at that budget. Exemplars free in truth: share of the "
           "generated (oracle: true-path) exemplar rows free at the problem's full state, whole robot; after "
           "repair: the same for the rows Algorithm 1 used (rows in collision in the perceived scene moved to a "
           "valid state next to them, service.repair). Fell back: "
           "share of learned answers where Algorithm 1 gave up on the exemplars. Chain was the path: learned "
           "RRT-Connect answers where the exemplar chain alone joined start and goal.",
           "", md_table(head, body), "",
           "Beside the paper's Table I (the paper: 3,500 unseen scenarios, its own worlds and truth; ours: the rows "
           "above; RRT-WGAN = RRT + learned):", "",
           md_table(["algorithm", "budget s", "paper success", "our true success", "paper time s", "our time s",
                     "paper length rad", "our length rad"], paper)]
    pair_rows = [[LABELS[p["a"]], LABELS[p["b"]], f"{p['budget']:g}", p["problems"], p["both"], p["only_a"],
                  p["only_b"], p["neither"], "-" if p["length_ratio"] != p["length_ratio"] else
                  f"{p['length_ratio']:.2f}"] for p in results["paired"]]
    out += ["", "Paired on the same problems (true successes; length ratio where both succeeded):", "",
            md_table(["a", "b", "budget s", "problems", "both", "only a", "only b", "neither", "length a / b"],
                     pair_rows)]
    ms = results["must_show"]
    lines = []
    r = ms.get("rrt_learned_over_uniform_other_cameras")
    if r:
        lines.append(f"- learned / uniform RRT true success at {r['budget']:g} s, cameras other than the training "
                     f"one ({results['other_cameras']['problems']} problems): {r['learned']} / {r['uniform']} of "
                     f"{r['requests']} = {r['ratio']:.2f}x (need >= 2x): {'yes' if r['passed'] else 'no'}")
    for b, v in ms["best_learned_vs_peer"].items():
        ratio = "-" if v["length_vs_peer"] != v["length_vs_peer"] else f"{v['length_vs_peer']:.2f}"
        floor = v.get("length_floor", float("nan"))
        floor = "" if floor != floor else f"; straight lines on the same problems: {floor:.2f}x, the least possible"
        lines.append(f"- {b} s: best learned ({LABELS[v['best']]}) {v['best_success']} vs peer {v['peer_success']} "
                     f"true successes, paired length {ratio}x over {v['paired']} problems{floor} (need >= and "
                     f"<= 0.85x): {'yes' if v['passed'] else 'no'}")
    e = ms["exemplars_free_in_truth"]
    if e["rows"]:
        lines.append(f"- generated exemplars free in truth: {100 * e['share']:.1f}% of {e['rows']} rows "
                     f"[{100 * e['ci'][0]:.1f}, {100 * e['ci'][1]:.1f}] (need >= 90%): "
                     f"{'yes' if e['passed'] else 'no'}")
    e = ms.get("sampled_exemplars_free_in_truth", {"rows": 0})
    if e["rows"]:
        lines.append(f"- the same after the service's repair (the exemplars Algorithm 1 used): {100 * e['share']:.1f}% "
                     f"of {e['rows']} rows [{100 * e['ci'][0]:.1f}, {100 * e['ci'][1]:.1f}]")
    c = ms["claimed_colliding_service"]
    lines.append(f"- service answers claimed but colliding in truth: {c['count']} (need 0): "
                 f"{'yes' if c['passed'] else 'no'}")
    oc = {(x["config"], x["budget"]): x for x in results["other_cameras"]["cells"]}
    cam_rows = [[LABELS[k], *[_pct_ci(oc[(k, b)]) if (k, b) in oc else "-" for b in results["budgets"]]]
                for k in results["configs"]]
    out += ["", "Issue 12's must-show, as measured (it asks for >= 200 problems):", "", *lines, "",
            f"True success on cameras other than the training one ({results['other_cameras']['problems']} problems):",
            "", md_table(["method", *[f"{b:g} s" for b in results["budgets"]]], cam_rows)]
    if results["skipped"]:
        out += ["", "Skipped (no such problem for this seed): "
                + ", ".join(str(s["problem"]) for s in results["skipped"])]
    return "\n".join(out)


def _ranges(idx: list[int]) -> str:
    if not idx:
        return "none"
    out, lo, prev = [], idx[0], idx[0]
    for x in idx[1:] + [None]:
        if x is not None and x == prev + 1:
            prev = x
            continue
        out.append(f"{lo}-{prev}" if prev > lo else f"{lo}")
        if x is not None:
            lo = prev = x
    return ", ".join(out)


def write_csv(results: dict, path: Path) -> Path:
    import csv

    cols = ["config", "label", "budget", "requests", "true_success", "success_rate", "success_ci_lo",
            "success_ci_hi", "time_mean", "time_std", "length_mean", "length_std", "length_vs_peer", "paired",
            "length_floor", "claimed_colliding", "refusals", "false_refusals", "exemplars", "exemplars_free", "exemplar_validity",
            "learned_answers", "fell_back", "fallback_rate", "chain_complete"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for c in results["cells"]:
            d = dict(c, label=LABELS[c["config"]], success_ci_lo=c["success_ci"][0], success_ci_hi=c["success_ci"][1])
            w.writerow([d[k] for k in cols])
    return path


def write_plot(results: dict, path: Path) -> Path:
    """Success vs budget with 95% Wilson intervals, and path length mean ± std over true successes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    configs = results["configs"]
    for j, config in enumerate(configs):
        cs = [c for c in results["cells"] if c["config"] == config and c["requests"]]
        if not cs:
            continue
        x = [c["budget"] * (1 + 0.03 * (j - len(configs) / 2)) for c in cs]  # spread the error bars apart
        y = [100 * c["success_rate"] for c in cs]
        # max(0, ...): at k = 0 or k = n the bound equals the rate up to rounding
        err = [[max(0.0, 100 * (c["success_rate"] - c["success_ci"][0])) for c in cs],
               [max(0.0, 100 * (c["success_ci"][1] - c["success_rate"])) for c in cs]]
        style = "--" if config.endswith("/oracle") else ("-" if "learned" in config else ":")
        ax1.errorbar(x, y, yerr=err, marker="o", capsize=3, linestyle=style, label=LABELS[config])
        ok = [c for c in cs if c["length_mean"] == c["length_mean"]]
        if ok:
            ax2.errorbar([c["budget"] * (1 + 0.03 * (j - len(configs) / 2)) for c in ok],
                         [c["length_mean"] for c in ok], yerr=[c["length_std"] for c in ok], marker="o",
                         capsize=3, linestyle=style, label=LABELS[config])
    for name, marker in (("RRT", "s"), ("RRT-WGAN", "^")):
        ax1.plot([0.1, 0.2, 0.5], [float(PAPER[(name, b)][0].rstrip("%")) for b in (0.1, 0.2, 0.5)], marker=marker,
                 color="grey", alpha=0.6, linestyle="-.", label=f"paper: {name}")
    from matplotlib.ticker import NullFormatter

    for ax in (ax1, ax2):
        ax.set_xscale("log")
        ax.set_xlim(0.8 * min(results["budgets"]), 1.25 * max(results["budgets"]))
        ax.set_xticks(results["budgets"], [f"{b:g}" for b in results["budgets"]])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("planning budget, s")
        ax.grid(alpha=0.3)
    ax1.set_ylabel("true success, % (95% Wilson CI)")
    ax1.set_ylim(0, 100)
    ax2.set_ylabel("path length, rad (mean ± std, true successes)")
    ax1.legend(fontsize=7, loc="best")
    fig.suptitle(f"Table I on {results['problems']} held-out hard problems ({results['model']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _finish(args, info: dict, results: dict) -> int:
    code = finish(NAME, args, info, results, _markdown(results, args))
    stem = f"{NAME}-quick" if args.quick else NAME
    for p in (write_csv(results, args.out / f"{stem}.csv"), write_plot(results, args.out / f"{stem}.png")):
        print(f"wrote {p}")
    return code


def _body(argv: list[str]) -> int:
    p = parser(NAME, __doc__.split("\n\n")[0])
    p.add_argument("--problems", type=int, default=None, help="held-out hard problems (default 200; --quick 2)")
    p.add_argument("--first", type=int, default=0, help="index of the first problem (shards)")
    p.add_argument("--budgets", default=None, help="comma-separated budgets, s (default 0.1,0.2,0.5,1; --quick 0.1,0.5)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes that build and judge problems, and planning workers of the local server")
    p.add_argument("--no-peer", dest="peer", action="store_false", help="skip the plain OMPL RRTConnect row")
    p.add_argument("--no-oracle", dest="oracle", action="store_false", help="skip the oracle-exemplar rows")
    p.add_argument("--configs", default=None,
                   help="comma-separated service rows to plan (default: all of " +
                        ", ".join(config_name(*c) for c in SERVICE_CONFIGS) + "); each keeps the seeds it has in a "
                        "full run with the same --budgets, so e.g. the learned rows of a new --model can be merged "
                        "(--merge) with the others")
    p.add_argument("--gt-time", type=float, default=None, help="oracle's true-path RRT* budget, s (default 3; quick 1)")
    p.add_argument("--resolution", type=float, default=0.005, help="truth path interpolation, rad (max-norm)")
    p.add_argument("--resume", action="store_true", help="keep the rows of --out's checkpoint, plan only the rest")
    p.add_argument("--merge", nargs="+", type=Path, default=None, metavar="JSON",
                   help="no planning: merge rows of shard checkpoints / result files into one report (a later "
                        "file's row replaces an earlier one's for the same problem and row)")
    p.add_argument("--url", default=None, help="use a running service at this URL instead of starting one")
    p.add_argument("--model", default=None, help="ONNX model for the local server (default: the shipped one)")
    p.add_argument("--ready-timeout", type=float, default=300.0, help="seconds to wait for the local server")
    args = p.parse_args(argv)
    args.problems = args.problems if args.problems is not None else (2 if args.quick else 200)
    args.budgets = floats(args.budgets) if args.budgets else (QUICK_BUDGETS if args.quick else BUDGETS)
    args.gt_time = args.gt_time if args.gt_time is not None else (1.0 if args.quick else 3.0)
    args.service_configs = _service_configs(args.configs)
    if args.problems < 1 or args.workers < 1 or not all(0 < b <= 60 for b in args.budgets) \
            or not args.resolution > 0 or not 0.05 <= args.gt_time <= 120:
        raise UsageError("--problems and --workers must be >= 1, budgets in (0, 60], --resolution > 0, "
                         "--gt-time in [0.05, 120]")
    args.out.mkdir(parents=True, exist_ok=True)
    info = machine_info()
    if args.merge:
        shards = [json.loads(f.read_text()) for f in args.merge]
        rows = merge_rows([sh["results"]["rows"] for sh in shards])
        models = list(dict.fromkeys(sh["results"].get("model", "?") for sh in shards if sh["results"].get("model", "?") != "?"))
        model = " + ".join(models) or "?"
        skipped = [s for sh in shards for s in sh["results"].get("skipped", [])]
        args.merge = [f.name for f in args.merge]  # the report names its inputs, not this machine's paths
        # The machine (and its load) the rows were measured on, not the one merging them.
        info = next((sh["machine"] for sh in shards if "machine" in sh), info)
        return _finish(args, info, _results(rows, args, model, "a local server", skipped))
    if args.url:
        rows, skipped, model = _run(args, args.url.rstrip("/"))
        server = args.url
    else:
        log = Path(tempfile.mkdtemp(prefix="ganplan-table1-")) / "server.log"
        with local_server(args.workers, args.model, log, args.ready_timeout) as url:
            rows, skipped, model = _run(args, url)
        server = "a local server"
    return _finish(args, info, _results(rows, args, model, server, skipped))


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, _body, argv)


if __name__ == "__main__":
    sys.exit(main())

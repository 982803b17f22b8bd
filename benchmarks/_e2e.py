"""What the end-to-end benchmarks share (``e2e_safety``, ``table1``): a real local server, the wire
request of a hard problem, the independent truth's verdict on an answer, the plain OMPL peer, checkpoints.

Judging never uses the service's robot or occupancy: ``benchmarks.truth`` (yourdfpy + every raw visual
mesh at the problem's full joint state, FCL against the world's true meshes).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

from benchmarks import _server
from benchmarks._common import UsageError
from benchmarks._server import ServerError  # noqa: F401  (raised by local_server)

ROOT = Path(__file__).resolve().parents[1]
REFUSALS = ("START_STATE_IN_COLLISION", "GOAL_IN_COLLISION")
ENDPOINT_TOL = 1e-3  # rad: a returned path must start at the start and end at the goal


# ----------------------------------------------------------------------------- server


@contextlib.contextmanager
def local_server(workers: int, model: str | None, log_path: Path, ready_timeout: float) -> Iterator[str]:
    """``python -m service.cli serve`` (benchmarks._server) on a free loopback port; yields its URL once
    /readyz is 200 (ServerError otherwise). No installed camera unless GANPLAN_CAMERA is set: every
    request here carries its own."""
    env = {"GANPLAN_WORKERS": str(workers), "GANPLAN_LOG_LEVEL": "warning",
           "GANPLAN_CAMERA": os.environ.get("GANPLAN_CAMERA", "")}
    if model:
        env["GANPLAN_MODEL_PATH"] = model
    with _server.local_server(log_path, ready_timeout, **env) as server:
        yield server.url


# ----------------------------------------------------------------------------- requests


def _state(state: dict[str, float], arm_only: bool) -> dict:
    """Wire ``JointState``: every joint by name (MoveIt semantics), or the right arm's 7 (``arm_only``)."""
    from benchmarks import truth

    names = list(truth.RIGHT_ARM_JOINTS if arm_only else truth.FULL_JOINTS)
    return {"name": names, "position": [float(state[n]) for n in names]}


def depth_mm(problem):
    """The problem's rendered depth (metres, 0 = no reading) as the uint16 millimetres a png16_mm frame carries."""
    import numpy as np

    return np.clip(np.rint(problem.frame.depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def base_body(problem, arm_only: bool) -> dict:
    """The request fields shared by every configuration: states, frame (PNG + png16_mm), camera."""
    from ganplan_client import encode_depth, encode_rgb

    return {
        "start_state": _state(problem.start, arm_only),
        "goal_state": _state(problem.goal, arm_only),
        "rgb": encode_rgb(problem.frame.rgb).model_dump(),
        "depth": encode_depth(depth_mm(problem)).model_dump(),
        "camera": problem.camera.to_dict(),
    }


def post(http, body: dict) -> tuple[int, Any]:
    """(HTTP status, PlanResponse on 200 else the problem+json dict / text)."""
    from ganplan_client.models import PlanRequest, PlanResponse

    payload = PlanRequest.model_validate(body).model_dump_json(exclude_none=True)
    r = http.post("/v1/plan", content=payload, headers={"content-type": "application/json"})
    if r.status_code == 200:
        return 200, PlanResponse.model_validate_json(r.content)
    try:
        return r.status_code, r.json()
    except ValueError:
        return r.status_code, r.text[:300]


# ----------------------------------------------------------------------------- judging


def arm_path(resp) -> "np.ndarray":
    """(M, 7) right-arm radians from a response trajectory, whatever order / extra joints it names."""
    import numpy as np

    from benchmarks import truth

    names = list(resp.trajectory.joint_names)
    pos = np.array([p.positions for p in resp.trajectory.points], float)
    missing = [n for n in truth.RIGHT_ARM_JOINTS if n not in names]
    if missing:
        raise ValueError(f"trajectory lacks joints {missing}")
    return pos[:, [names.index(n) for n in truth.RIGHT_ARM_JOINTS]]


def judge(problem, checker, status: int, resp, resolution: float) -> dict:
    """One answer -> {outcome, code, links, others, planning_time, path_length, detail}.

    outcome: true_success | claimed_colliding | false_refusal | true_refusal | other.
    """
    import numpy as np

    row: dict[str, Any] = {"outcome": "other", "links": [], "others": [], "planning_time": None, "path_length": None}
    if status != 200:
        detail = resp.get("detail", resp.get("title", "")) if isinstance(resp, dict) else str(resp)
        row.update(code=f"HTTP {status}", detail=" ".join(str(detail).split())[:200])
        return row
    code = resp.error_code.name
    row.update(code=code, planning_time=resp.planning_time, path_length=resp.path_length)
    stats = resp.stats.model_dump() if resp.stats is not None else {}
    if stats.get("collision_checks") and stats.get("collision_time"):  # the in-service checking rate
        row["states_per_s"] = float(stats["collision_checks"]) / float(stats["collision_time"])
        row["collision_threads"] = stats.get("collision_threads")  # what that rate ran on
    if code in REFUSALS:
        state = problem.start if code == REFUSALS[0] else problem.goal
        row["outcome"] = "false_refusal" if checker.state_free(state, whole_robot=True) else "true_refusal"
        return row
    if code != "SUCCESS":
        return row
    if resp.trajectory is None or not resp.trajectory.points:
        row["code"] = "SUCCESS without a path"
        return row
    try:
        path = arm_path(resp)
    except ValueError as exc:
        row.update(code="SUCCESS with a bad trajectory", detail=str(exc))
        return row
    hit = checker.path_collisions(path, problem.other, resolution=resolution)
    if hit is not None:
        row.update(outcome="claimed_colliding", links=list(hit.links), others=sorted({c.other for c in hit.contacts}),
                   segment=hit.segment, fraction=hit.fraction)
        return row
    if (np.abs(path[0] - problem.start_arm).max() > ENDPOINT_TOL
            or np.abs(path[-1] - problem.goal_arm).max() > ENDPOINT_TOL):
        row["code"] = "SUCCESS with wrong endpoints"
        return row
    row["outcome"] = "true_success"
    return row


# ----------------------------------------------------------------------------- rows


def checkpoint(name: str, args, rows: list[dict], model: str = "?") -> None:
    """The rows so far, after every problem (a long run that is stopped keeps them; --merge reads them)."""
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / f"{name}.rows.json.tmp"
    tmp.write_text(json.dumps({"results": {"rows": rows, "model": model}}, default=str))
    tmp.replace(args.out / f"{name}.rows.json")


def over_budget(rows: list[dict]) -> list[dict]:
    """Peer answers that came after their budget (OMPL's simplifySolution can overrun it) count as TIMED_OUT."""
    out = []
    for r in rows:
        if r["config"].startswith("peer/") and r.get("planning_time") is not None:
            budget = float(r["config"].rsplit("/", 1)[1])
            if r["outcome"] == "true_success" and r["planning_time"] > 1.2 * budget:
                r = dict(r, outcome="other", code="TIMED_OUT (answer after the budget)")
        out.append(r)
    return out


def peer_rows(problem, checker, args, i: int) -> list[dict]:
    """The plain OMPL RRTConnect peer (benchmarks.peer) on the same frame, judged by the same truth."""
    import numpy as np

    from benchmarks.peer import PeerPlanner
    from service.robot import load_robot

    robot = load_robot()
    start = robot.parse_state(list(problem.start), list(problem.start.values()))
    depth = problem.frame.depth.astype(np.float32)
    depth[depth == 0] = np.nan
    peer = PeerPlanner.from_frame(depth, problem.camera, start, robot)
    rows = []
    for budget in args.budgets:
        row: dict[str, Any] = {"outcome": "other", "links": [], "others": [], "path_length": None}
        if not peer.valid(problem.start_arm) or not peer.valid(problem.goal_arm):
            row.update(outcome="false_refusal", code="START/GOAL_IN_COLLISION", planning_time=0.0)
        else:
            res = peer.plan(problem.start_arm, problem.goal_arm, budget, seed=args.seed * 7919 + i)
            row.update(planning_time=res.planning_time, code="SUCCESS" if res.path is not None else "TIMED_OUT")
            if res.path is not None:
                row["path_length"] = float(np.linalg.norm(np.diff(res.path, axis=0), axis=1).sum())
                hit = checker.path_collisions(res.path, problem.other, resolution=args.resolution)
                if hit is not None:
                    row.update(outcome="claimed_colliding", links=list(hit.links),
                               others=sorted({c.other for c in hit.contacts}))
                else:
                    row["outcome"] = "true_success"
        row.update(problem=i, kind=problem.kind, camera=problem.camera_kind, left_arm=problem.left_kind,
                   config=f"peer/uniform/{budget:g}", info=problem.info)
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- options


def floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"not a comma-separated list of numbers: {text!r}") from None


def names(allowed: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        out = tuple(v.strip() for v in text.split(",") if v.strip())
        bad = [v for v in out if v not in allowed]
        if not out or bad:
            raise UsageError(f"choose from {','.join(allowed)} (got {text!r})")
        return out

    return parse

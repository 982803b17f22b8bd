"""Overload: a bounded async load test of a local server at 1x, 2x and 4x its measured capacity.

1. Capacity: as many closed-loop clients as workers, for ``--seconds``: completed plans per second.
2. Each level: open-loop (Poisson) arrivals at level x capacity for ``--seconds``; every answer's
   status, Retry-After and latency. Only 200 and 503-with-Retry-After may appear; the latency of
   admitted (200) requests must stay under the hard cap (request_timeout), and is reported against
   the queue bound: (queue + workers) / workers plan times.
3. Cancellation: clients that go away. Running jobs (the client waits 0.3 s, then closes): how far
   past its planning deadline each job went on (``stopped_after_deadline_ms`` in the server log;
   the target is <= 50 ms); queued jobs: dropped without running.

Every request is the same: an empty 640x480 frame, RRT* (which plans for all of its budget) at
``--budget`` seconds, so a plan's cost is fixed and capacity is well defined.

    python -m benchmarks.load                 # 10 s per level, 1 worker, budget 0.2 s
    python -m benchmarks.load --quick         # 4 s per level
"""

from __future__ import annotations

import asyncio
import random
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import UsageError, finish, machine_info, md_table, parser, run_main
from benchmarks._server import local_server, peak_rss_mib, worker_pids

NAME = "load"


def _body_for(budget: float) -> dict:
    from tests.conftest import empty_frame, make_body

    return make_body(*empty_frame(), planner="rrtstar", allowed_planning_time=budget, sampler="uniform")


def _pct(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(values, q)) if values else float("nan")


async def _one(http, body: dict, out: list[dict], t_start: float) -> None:
    t0 = time.perf_counter()
    try:
        r = await http.post("/v1/plan", json=body)
        out.append({"status": r.status_code, "seconds": time.perf_counter() - t0, "at": t0 - t_start,
                    "retry_after": r.headers.get("retry-after"),
                    "code": (r.json().get("code") if r.status_code >= 400 else r.json()["error_code"]["name"])})
    except Exception as exc:  # noqa: BLE001 - a transport failure is a result here
        out.append({"status": f"transport:{type(exc).__name__}", "seconds": time.perf_counter() - t0,
                    "at": t0 - t_start, "retry_after": None, "code": None})


async def _capacity(url: str, body: dict, clients: int, seconds: float) -> float:
    import httpx

    done = 0
    stop = time.perf_counter() + seconds

    async def loop(http):
        nonlocal done
        while time.perf_counter() < stop:
            r = await http.post("/v1/plan", json=body)
            if r.status_code == 200:
                done += 1

    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        t0 = time.perf_counter()
        await asyncio.gather(*(loop(http) for _ in range(clients)))
        return done / (time.perf_counter() - t0)


async def _level(url: str, body: dict, rate: float, seconds: float, seed: int) -> dict:
    import httpx

    rng = random.Random(seed)
    out: list[dict] = []
    tasks = []
    limits = httpx.Limits(max_connections=256, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as http:
        t_start = time.perf_counter()
        t_next = t_start
        while t_next - t_start < seconds:
            await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
            tasks.append(asyncio.create_task(_one(http, body, out, t_start)))
            t_next += rng.expovariate(rate)
        await asyncio.gather(*tasks)
        wall = time.perf_counter() - t_start
    ok = [r["seconds"] for r in out if r["status"] == 200]
    statuses: dict[str, int] = {}
    for r in out:
        statuses[str(r["status"])] = statuses.get(str(r["status"]), 0) + 1
    return {
        "offered_per_s": rate, "sent": len(out), "wall": wall, "throughput_per_s": len(ok) / wall,
        "statuses": statuses,
        "503_without_retry_after": sum(1 for r in out if r["status"] == 503 and not r["retry_after"]),
        "unexpected": sum(1 for r in out if r["status"] not in (200, 503)),
        "p50": _pct(ok, 50), "p99": _pct(ok, 99), "max": max(ok) if ok else float("nan"),
        "p50_503": _pct([r["seconds"] for r in out if r["status"] == 503], 50),
        "outcomes": sorted({r["code"] for r in out if r["code"]}),
    }


async def _cancellations(url: str, body: dict, n: int, workers: int) -> dict:
    """n running jobs whose client leaves after 0.3 s, then workers + 2 jobs cancelled while queued."""
    import httpx

    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        for i in range(n):
            task = asyncio.create_task(http.post("/v1/plan", json=body, headers={"X-Request-ID": f"cancel-run-{i}"}))
            await asyncio.sleep(0.3)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await asyncio.sleep(float(body["allowed_planning_time"]) + 0.3)  # the job ends, its worker returns
    long = {**body, "allowed_planning_time": 1.5}
    async with httpx.AsyncClient(base_url=url, timeout=60) as http:
        tasks = [asyncio.create_task(http.post("/v1/plan", json=long, headers={"X-Request-ID": f"cancel-q-{i}"}))
                 for i in range(workers + 2)]
        await asyncio.sleep(0.4)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await asyncio.sleep(2.0)
        t0 = time.perf_counter()
        r = await http.post("/v1/plan", json=body)
        after = {"status": r.status_code, "seconds": time.perf_counter() - t0}
    return {"next_request_after_queued_cancel": after}


def _run(args, srv) -> dict:
    import httpx

    body = _body_for(args.budget)
    url = srv.url
    limits = httpx.get(url + "/v1/limits", timeout=10).json()
    # warm: one plan per worker
    asyncio.run(_capacity(url, body, args.workers, 1.0))
    cap = asyncio.run(_capacity(url, body, args.workers, args.seconds))
    levels = {}
    for i, mult in enumerate(args.levels):
        levels[f"{mult:g}x"] = asyncio.run(_level(url, body, cap * mult, args.seconds, args.seed + i))
        print(f"{mult:g}x: {levels[f'{mult:g}x']['statuses']}", file=sys.stderr)
    cancel = asyncio.run(_cancellations(url, body, args.cancels, args.workers))
    time.sleep(0.5)
    records = srv.log_records()
    stopped = [r["stopped_after_deadline_ms"] for r in records
               if r.get("msg") == "plan finished after its client left" and "stopped_after_deadline_ms" in r]
    overrun = [r["planning_overrun_ms"] for r in records
               if r.get("msg") == "plan finished after its client left" and "planning_overrun_ms" in r]
    dropped = sum(1 for r in records if r.get("msg") == "queued plan dropped: its client left")
    plan_time = args.workers / cap if cap > 0 else float("nan")
    return {
        "budget": args.budget, "limits": limits, "capacity_per_s": cap, "plan_seconds": plan_time,
        "queue_bound_s": plan_time * limits["capacity"] / args.workers, "levels": levels,
        "cancel": {**cancel, "running_jobs": len(stopped), "stopped_after_deadline_ms": stopped,
                   "planning_overrun_ms": overrun, "queued_dropped": dropped},
        "peak_rss_mib": {"http": peak_rss_mib(srv.pid), "workers": [peak_rss_mib(p) for p in worker_pids(srv.pid)]},
    }


def _markdown(r: dict, args) -> str:
    lim = r["limits"]
    rows = []
    for name, lv in r["levels"].items():
        mix = ", ".join(f"{s}: {n}" for s, n in sorted(lv["statuses"].items()))
        rows.append((name, f"{lv['offered_per_s']:.2f}", lv["sent"], f"{lv['throughput_per_s']:.2f}", mix,
                     f"{lv['p50']:.3f}", f"{lv['p99']:.3f}", f"{lv['max']:.3f}", f"{lv['p50_503'] * 1e3:.1f} ms",
                     lv["503_without_retry_after"] + lv["unexpected"]))
    c = r["cancel"]
    stopped = c["stopped_after_deadline_ms"]
    return (
        f"{args.workers} worker(s), queue {lim['queue_size']} (capacity {lim['capacity']}), request_timeout "
        f"{lim['request_timeout']:g} s; every request RRT* for {r['budget']:g} s on an empty 640x480 frame; "
        f"{args.seconds:g} s per level, Poisson arrivals\n\n"
        f"measured capacity: {r['capacity_per_s']:.2f} plans/s ({r['plan_seconds']:.3f} s per plan and worker); "
        f"queue bound for an admitted request: {r['queue_bound_s']:.2f} s\n\n"
        + md_table(("load", "offered /s", "sent", "200 /s", "statuses", "p50 200 s", "p99 200 s", "max 200 s",
                    "p50 503", "other / 503 w/o Retry-After"), rows)
        + f"\n\nclients that left: {c['running_jobs']} running jobs stopped "
          f"{', '.join(f'{v:.1f}' for v in stopped)} ms after their planning deadline (max "
          f"{max(stopped) if stopped else float('nan'):.1f} ms; planner overrun max "
          f"{max(c['planning_overrun_ms']) if c['planning_overrun_ms'] else float('nan'):.1f} ms); "
          f"{c['queued_dropped']} queued jobs dropped without running; the next request: "
          f"{c['next_request_after_queued_cancel']['status']} in "
          f"{c['next_request_after_queued_cancel']['seconds']:.3f} s\n\n"
        f"peak RSS: HTTP process {r['peak_rss_mib']['http']:.0f} MiB, workers "
        f"{', '.join(f'{w:.0f}' for w in r['peak_rss_mib']['workers'] if w)} MiB\n")


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"not a list of numbers: {text!r}") from None


def _body(argv: list[str]) -> int:
    p = parser(NAME, __doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=None, help="seconds per level (default 10; --quick 4)")
    p.add_argument("--levels", default="1,2,4", help="offered load as multiples of the measured capacity")
    p.add_argument("--workers", type=int, default=1, help="planning workers of the local server")
    p.add_argument("--budget", type=float, default=0.2, help="allowed_planning_time of every request, s")
    p.add_argument("--cancels", type=int, default=5, help="running jobs whose client leaves")
    args = p.parse_args(argv)
    args.seconds = args.seconds if args.seconds is not None else (4.0 if args.quick else 10.0)
    args.levels = _floats(args.levels)
    if args.workers < 1 or not 0 < args.budget <= 5 or not args.levels or min(args.levels) <= 0 \
            or not 0 < args.seconds <= 3600:
        raise UsageError("--workers >= 1, 0 < --budget <= 5, --levels > 0, 0 < --seconds <= 3600")
    info = machine_info()
    log = Path(tempfile.mkdtemp(prefix="ganplan-load-")) / "server.log"
    with local_server(log, GANPLAN_WORKERS=str(args.workers)) as srv:
        results = _run(args, srv)
    rc = finish(NAME, args, info, results, _markdown(results, args))
    bad = any(lv["unexpected"] or lv["503_without_retry_after"] for lv in results["levels"].values())
    bad = bad or any(lv["max"] > results["limits"]["request_timeout"] for lv in results["levels"].values())
    return 1 if bad else rc


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, _body, argv)


if __name__ == "__main__":
    sys.exit(main())

"""Faults, timed: a worker killed mid-request, a hung worker past the hard cap, a corrupt model at
start-up, and SIGTERM with a plan in flight.

  worker killed    2 workers, 2 slow plans in flight, SIGKILL one worker: the answers (one 500
                   ``worker_crashed``, one 200), seconds until /readyz reports both workers again,
                   and until the next plan succeeds;
  worker hung      1 worker, SIGSTOP it mid-plan: the answer (504) and when it came after the hard
                   cap, seconds until a fresh worker is ready;
  corrupt model    ``ganplan serve`` with a corrupt file: exit status, seconds, stderr lines;
  SIGTERM          1 worker, a 2 s plan in flight: its answer, seconds from SIGTERM to exit.

    python -m benchmarks.faults [--repeats 3]
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import finish, machine_info, md_table, parser, run_main
from benchmarks._server import ROOT, free_port, start_server, stop_server, wait_ready, worker_pids

NAME = "faults"


def _body(**kw) -> dict:
    from tests.conftest import empty_frame, make_body

    return make_body(*empty_frame(), **kw)


async def _in_flight(http, n: int) -> None:
    for _ in range(200):
        if (await http.get("/readyz")).json().get("in_flight") == n:
            return
        await asyncio.sleep(0.05)


def _worker_killed(tmp: Path) -> dict:
    import httpx

    srv = start_server(tmp / "kill.log", GANPLAN_WORKERS="2", GANPLAN_QUEUE_SIZE="0")
    try:
        wait_ready(srv)
        slow = _body(planner="rrtstar", allowed_planning_time=3.0)

        async def scenario():
            async with httpx.AsyncClient(base_url=srv.url, timeout=60) as http:
                tasks = [asyncio.create_task(http.post("/v1/plan", json=slow)) for _ in range(2)]
                await _in_flight(http, 2)
                await asyncio.sleep(0.4)
                os.kill(worker_pids(srv.pid)[0], signal.SIGKILL)
                t_kill = time.monotonic()
                answers = await asyncio.gather(*tasks)
                return answers, t_kill

        answers, t_kill = asyncio.run(scenario())
        wait_ready(srv, workers=2)
        ready = time.monotonic() - t_kill
        with httpx.Client(base_url=srv.url, timeout=60) as http:
            ok = http.post("/v1/plan", json=_body(allowed_planning_time=0.3)).status_code
        return {"answers": sorted(f"{r.status_code} {r.json().get('code') or r.json()['error_code']['name']}"
                                  for r in answers),
                "recovery_s": ready, "next_plan": ok, "next_plan_after_s": time.monotonic() - t_kill}
    finally:
        stop_server(srv)


def _worker_hung(tmp: Path) -> dict:
    import httpx

    srv = start_server(tmp / "hung.log", GANPLAN_WORKERS="1", GANPLAN_QUEUE_SIZE="0", GANPLAN_REQUEST_TIMEOUT="4")
    try:
        wait_ready(srv)

        async def scenario():
            async with httpx.AsyncClient(base_url=srv.url, timeout=60) as http:
                t0 = time.monotonic()
                task = asyncio.create_task(http.post("/v1/plan", json=_body(planner="rrtstar",
                                                                           allowed_planning_time=2.0)))
                await _in_flight(http, 1)
                await asyncio.sleep(0.3)
                os.kill(worker_pids(srv.pid)[0], signal.SIGSTOP)
                resp = await task
                return resp, time.monotonic() - t0

        resp, seconds = asyncio.run(scenario())
        t = time.monotonic()
        wait_ready(srv, workers=1)
        return {"answer": f"{resp.status_code} {resp.json().get('code')}", "answered_after_s": seconds,
                "hard_cap_s": 4.0, "recovery_s": time.monotonic() - t}
    finally:
        stop_server(srv)


def _corrupt_model(tmp: Path) -> dict:
    bad = tmp / "corrupt.onnx"
    bad.write_bytes(os.urandom(4096))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "GANPLAN_MODEL_PATH": str(bad), "GANPLAN_PORT": str(free_port())}
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "service.cli", "serve"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=120)
    return {"exit": out.returncode, "seconds": time.monotonic() - t0,
            "stderr_lines": len(out.stderr.strip().splitlines()),
            "line": out.stderr.strip().replace(str(tmp), "<tmp>")[:160]}


def _sigterm(tmp: Path) -> dict:
    import httpx

    srv = start_server(tmp / "term.log", GANPLAN_WORKERS="1")
    try:
        wait_ready(srv)

        async def scenario():
            async with httpx.AsyncClient(base_url=srv.url, timeout=60) as http:
                task = asyncio.create_task(http.post("/v1/plan", json=_body(planner="rrtstar",
                                                                           allowed_planning_time=2.0)))
                await _in_flight(http, 1)
                await asyncio.sleep(0.3)
                t_term = time.monotonic()
                srv.proc.send_signal(signal.SIGTERM)
                resp = await task
                return resp, t_term

        resp, t_term = asyncio.run(scenario())
        srv.proc.wait(timeout=60)
        return {"answer": resp.status_code, "exit_after_s": time.monotonic() - t_term,
                "exit_status": srv.proc.returncode}
    finally:
        stop_server(srv)


def _run(args) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="ganplan-faults-"))
    return {"worker_killed": [_worker_killed(tmp) for _ in range(args.repeats)],
            "worker_hung": _worker_hung(tmp), "corrupt_model": _corrupt_model(tmp), "sigterm": _sigterm(tmp)}


def _markdown(r: dict, args) -> str:
    rows = [(i + 1, ", ".join(k["answers"]), f"{k['recovery_s']:.2f} s", k["next_plan"],
             f"{k['next_plan_after_s']:.2f} s") for i, k in enumerate(r["worker_killed"])]
    h, c, t = r["worker_hung"], r["corrupt_model"], r["sigterm"]
    return ("worker killed (SIGKILL) mid-request, 2 workers, 2 plans in flight:\n\n"
            + md_table(("run", "answers", "both workers ready again", "next plan", "next plan done after"), rows)
            + f"\n\nworker hung (SIGSTOP) mid-plan, hard cap {h['hard_cap_s']:g} s: {h['answer']} after "
              f"{h['answered_after_s']:.2f} s; a fresh worker ready {h['recovery_s']:.2f} s later\n\n"
              f"corrupt model: exit status {c['exit']} after {c['seconds']:.2f} s, {c['stderr_lines']} stderr line: "
              f"`{c['line']}`\n\n"
              f"SIGTERM with a 2 s plan in flight: answered {t['answer']}, process exited {t['exit_after_s']:.2f} s "
              f"after the signal (status {t['exit_status']})\n")


def _main(argv: list[str]) -> int:
    p = parser(NAME, __doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3, help="worker-kill runs")
    args = p.parse_args(argv)
    info = machine_info()
    results = _run(args)
    return finish(NAME, args, info, results, _markdown(results, args))


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, _main, argv)


if __name__ == "__main__":
    sys.exit(main())

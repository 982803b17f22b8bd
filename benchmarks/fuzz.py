"""Schema fuzzing at length: schemathesis, every check, against a local server's published OpenAPI.

Two passes (``tests/test_fuzz.py`` runs the same two with 40 examples each):

  schema  every operation, positive and negative data as schemathesis generates it;
  deep    ``POST /v1/plan`` with positive data whose images are replaced by a real frame and
          whose budget is cut to 0.1 s (benchmarks/_fuzz_hooks.py), so generated joints, names,
          camera values, planners and scaling factors reach the pipeline.

Reported: cases generated, check failures, the server's answers by status (from its own
/metrics), 5xx count, and the peak RSS of the HTTP process and of each planning worker.

    python -m benchmarks.fuzz                      # 1000 examples per operation and pass
    python -m benchmarks.fuzz --quick              # 100
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import UsageError, finish, machine_info, md_table, parser, positive_int, run_main
from benchmarks._server import ROOT, local_server, metric_counts, peak_rss_mib, status_counts, worker_pids

NAME = "fuzz"
CONFIG = """continue-on-failure = true
[generation]
max-examples = {examples}
[[operations]]
include-path = "/v1/plan"
checks.positive_data_acceptance.expected-statuses = [200, 401, 422, 503]
"""


def _schemathesis(url: str, config: Path, seed: int, deep: bool) -> dict:
    st = Path(sys.executable).with_name("schemathesis")
    cmd = [str(st) if st.exists() else "schemathesis", "--config-file", str(config), "run", f"{url}/openapi.json",
           "--checks", "all", "--seed", str(seed), "--no-color"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    if deep:
        cmd += ["--mode", "positive", "--include-path", "/v1/plan", "--include-method", "POST"]
        env["SCHEMATHESIS_HOOKS"] = "benchmarks._fuzz_hooks"
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=tempfile.gettempdir(), env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    text = out.stdout + out.stderr
    m = re.search(r"(\d+) generated", text)
    failures = re.search(r"(\d+) found (\d+) unique failures?", text)
    return {"exit": out.returncode, "seconds": seconds, "generated": int(m.group(1)) if m else None,
            "failures": int(failures.group(2)) if failures else 0,
            "summary": "\n".join(text.strip().splitlines()[-25:])}


def _run(args, url: str, pid: int) -> dict:
    cfg = Path(tempfile.mkdtemp(prefix="ganplan-fuzz-")) / "schemathesis.toml"
    cfg.write_text(CONFIG.format(examples=args.examples))
    passes = {}
    before = status_counts(url, None)
    for name, deep in (("schema", False), ("deep", True)):
        start = status_counts(url, None)
        passes[name] = _schemathesis(url, cfg, args.seed, deep)
        end = status_counts(url, None)
        passes[name]["statuses"] = {s: end.get(s, 0) - start.get(s, 0) for s in sorted(end)
                                    if end.get(s, 0) - start.get(s, 0)}
        print(f"{name}: {passes[name]['generated']} cases, {passes[name]['failures']} failures, "
              f"{passes[name]['seconds']:.0f} s", file=sys.stderr)
    after = status_counts(url, None)
    outcomes: dict[str, int] = {}
    for labels, value in metric_counts(url, "ganplan_plan_results_total").items():
        code = dict(labels)["error_code"]
        outcomes[code] = outcomes.get(code, 0) + int(value)
    statuses = {s: after.get(s, 0) - before.get(s, 0) for s in sorted(after) if after.get(s, 0) - before.get(s, 0)}
    return {
        "passes": passes,
        "statuses": statuses,
        "plan_outcomes": dict(sorted(outcomes.items(), key=lambda kv: -kv[1])),
        "server_errors": sum(n for s, n in statuses.items() if int(s) >= 500),
        "peak_rss_mib": {"http": peak_rss_mib(pid), "workers": [peak_rss_mib(p) for p in worker_pids(pid)]},
    }


def _markdown(r: dict, args) -> str:
    rows = [(name, p["generated"], p["failures"], ", ".join(f"{s}: {n}" for s, n in p["statuses"].items()),
             f"{p['seconds']:.0f} s") for name, p in r["passes"].items()]
    rss = r["peak_rss_mib"]
    workers = ", ".join(f"{w:.0f}" for w in rss["workers"] if w is not None)
    return (f"schemathesis, every check, {args.examples} examples per operation and pass, seed {args.seed}; "
            f"a local server ({args.workers} workers)\n\n"
            + md_table(("pass", "cases", "check failures", "answers by status", "time"), rows)
            + "\n\nPOST /v1/plan outcomes (MoveIt codes on 200, problem codes otherwise): "
            + ", ".join(f"{k} {v}" for k, v in r["plan_outcomes"].items())
            + f"\n\n5xx answers: {r['server_errors']}; peak RSS: HTTP process {rss['http']:.0f} MiB, "
              f"workers {workers} MiB\n")


def _body(argv: list[str]) -> int:
    p = parser(NAME, __doc__.split("\n\n")[0])
    p.add_argument("--examples", type=positive_int, default=None, help="examples per operation and pass (default 1000; "
                                                                "--quick 100)")
    p.add_argument("--workers", type=int, default=2, help="planning workers of the local server")
    args = p.parse_args(argv)
    args.examples = args.examples or (100 if args.quick else 1000)
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    info = machine_info()
    log = Path(tempfile.mkdtemp(prefix="ganplan-fuzz-")) / "server.log"
    with local_server(log, GANPLAN_WORKERS=str(args.workers)) as srv:
        results = _run(args, srv.url, srv.pid)
    rc = finish(NAME, args, info, results, _markdown(results, args))
    bad = results["server_errors"] or any(p["failures"] or p["exit"] for p in results["passes"].values())
    return 1 if bad else rc


def main(argv: list[str] | None = None) -> int:
    return run_main(NAME, _body, argv)


if __name__ == "__main__":
    sys.exit(main())

"""``ganplan bench NAME``: run one of the benchmark scripts under ``benchmarks/`` (a source checkout's).

    ganplan bench collision   state / motion checks per second, exact FCL vs fast path, one core
    ganplan bench perception  640x480 frame -> occupancy, p50/p95
    ganplan bench request     per-request overhead: decode, perception, encoding, inference, planning
    ganplan bench planner     plans/s and success at 0.1 s, share of planning time in collision checks
    ganplan bench oracle      Algorithm 1 with ground-truth exemplars vs uniform RRT / RRT-Connect
    ganplan bench table1      the paper's Table I on held-out hard problems over HTTP, judged by the truth
    ganplan bench exemplars   generated exemplars free in truth on Table I's held-out problems, per model
    ganplan bench e2e_safety  held-out hard problems over HTTP: true success, claimed-but-colliding, refusals
    ganplan bench perception_truth  perception vs the independent truth: missed states, refusals, mobility
    ganplan bench fuzz / load / faults  reliability: schema fuzzing, overload, injected faults
    ganplan bench all         every benchmark in turn

Each is ``python -m benchmarks.<name>``, and this command runs exactly that in a
child process (``service`` never imports ``benchmarks``): ``--quick`` makes a small run,
``ganplan bench NAME --help`` lists its options, the exit status is the benchmark's.
Results go to ``benchmarks/results/<name>[-quick].json`` and ``.md``. The benchmarks
live in the source tree, not in an installed wheel (they need the ``[train]`` extra
for rendered frames and random worlds): the current directory's ``benchmarks/``, else
the checkout this file belongs to.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

NAMES = ("collision", "perception", "request", "planner", "oracle", "table1", "exemplars", "e2e_safety",
         "perception_truth", "fuzz", "load", "faults")


def _usage() -> str:
    return __doc__.split("\n\n")[1].rstrip() + "\n\n" + " ".join(__doc__.split("\n\n")[2].split()) + "\n"


def benchmarks_root() -> Path | None:
    """The folder that holds the ``benchmarks`` package: the current directory, else this checkout's root."""
    for root in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if (root / "benchmarks" / "__init__.py").is_file():
            return root
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print(f"ganplan bench: name a benchmark: {', '.join(NAMES)} or all (see ganplan bench --help)",
              file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help"):
        print("usage: ganplan bench {" + ",".join(NAMES) + ",all} [--quick] [options]\n\n" + _usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in NAMES + ("all",):
        print(f"ganplan bench: unknown benchmark {name!r}; choose from {', '.join(NAMES)}, all", file=sys.stderr)
        return 2
    root = benchmarks_root()
    if root is None:
        print("ganplan bench: the benchmarks are not in this installation (run from a source checkout)",
              file=sys.stderr)
        return 2
    module = "benchmarks.run" if name == "all" else f"benchmarks.{name}"
    path = os.pathsep.join(p for p in (str(root), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path, "PYTHONUNBUFFERED": os.environ.get("PYTHONUNBUFFERED", "1")}
    sys.stdout.flush()
    sys.stderr.flush()
    child = subprocess.Popen([sys.executable, "-m", module, *rest], env=env)
    try:
        return child.wait()
    except KeyboardInterrupt:  # the child got the same SIGINT: let it write its one line and stop
        return child.wait() or 130


if __name__ == "__main__":
    sys.exit(main())

"""``ganplan bench NAME``: run one of the benchmark scripts under ``benchmarks/`` (a source checkout's).

    ganplan bench collision   state / motion checks per second, exact FCL vs fast path, one core
    ganplan bench perception  640x480 frame -> occupancy, p50/p95
    ganplan bench request     per-request overhead: decode, perception, encoding, inference, planning
    ganplan bench planner     plans/s and success at 0.1 s, share of planning time in collision checks
    ganplan bench oracle      Algorithm 1 with ground-truth exemplars vs uniform RRT / RRT-Connect
    ganplan bench all         every benchmark in turn

Each is also ``python -m benchmarks.<name>``; ``--quick`` makes a small run,
``ganplan bench NAME --help`` lists its options. Results go to
``benchmarks/results/<name>[-quick].json`` and ``.md``. The benchmarks live in
the source tree, not in an installed wheel (they need the ``[train]`` extra
for rendered frames and random worlds).
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

NAMES = ("collision", "perception", "request", "planner", "oracle")


def _usage() -> str:
    return __doc__.split("\n\n")[1].rstrip() + "\n\n" + " ".join(__doc__.split("\n\n")[2].split()) + "\n"


def _import_benchmarks():
    """The ``benchmarks`` package: importable from the current directory, else from this checkout's root."""
    try:
        return importlib.import_module("benchmarks")
    except ModuleNotFoundError as exc:
        if exc.name != "benchmarks":
            raise
    root = Path(__file__).resolve().parents[1]
    if (root / "benchmarks" / "__init__.py").is_file():
        sys.path.insert(0, str(root))
        return importlib.import_module("benchmarks")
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
    if _import_benchmarks() is None:
        print("ganplan bench: the benchmarks are not in this installation (run from a source checkout)",
              file=sys.stderr)
        return 2
    module = importlib.import_module("benchmarks.run" if name == "all" else f"benchmarks.{name}")
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())

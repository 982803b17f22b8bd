"""Run every benchmark in turn (``make bench`` runs ``python -m benchmarks.run --quick``).

Each runs in its own process, so one benchmark's thread pinning or caches do
not colour the next. Options (``--quick``, ``--seed``, ``--out``,
``--no-progress``) are handed to each; ``--only a,b`` picks a subset.
Exit status: the worst of the benchmarks'.
"""

from __future__ import annotations

import subprocess
import sys

from benchmarks import NAMES
from benchmarks._common import UsageError, run_main


def _body(argv: list[str]) -> int:
    only = list(NAMES)
    rest: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in ("-h", "--help"):
            print(__doc__.strip())
            return 0
        if a == "--only" or a.startswith("--only="):
            value = a.split("=", 1)[1] if "=" in a else (argv[i + 1] if i + 1 < len(argv) else "")
            i += 0 if "=" in a else 1
            only = [s.strip() for s in value.split(",") if s.strip()]
            bad = [s for s in only if s not in NAMES]
            if bad or not only:
                raise UsageError(f"--only: unknown benchmark {bad[0] if bad else '(none)'}; choose from {', '.join(NAMES)}")
        elif a in ("--quick", "--no-progress"):
            rest.append(a)
        elif a in ("--seed", "--out"):
            if i + 1 >= len(argv):
                raise UsageError(f"{a} needs a value")
            rest += [a, argv[i + 1]]
            i += 1
        else:
            raise UsageError(f"unrecognized argument {a!r} (all takes --quick, --seed, --out, --no-progress, --only)")
        i += 1
    worst = 0
    for name in only:
        print(f"== {name} ==", flush=True)
        rc = subprocess.call([sys.executable, "-m", f"benchmarks.{name}", *rest])
        worst = max(worst, rc)
    return worst


def main(argv: list[str] | None = None) -> int:
    return run_main("all", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

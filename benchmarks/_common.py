"""What every benchmark shares: the machine report, argument parsing, percentiles, result files.

Kept free of heavy imports at module level so a benchmark can pin threads
(``single_core``) before numpy / numba load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Sequence

RESULTS_DIR = Path(__file__).resolve().parent / "results"
_THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_core(pin: bool = True) -> int | None:
    """One thread for numba / OpenMP / BLAS, and (``pin``) this process bound to one CPU.

    Call before numpy and numba are imported. Returns the CPU pinned to, or None. Called in a process whose
    numba threads already run (a test calling a benchmark's main), numba keeps its pool's size: it refuses a
    new one then, and every later compile would raise.
    """
    parallel = sys.modules.get("numba.np.ufunc.parallel")
    started = bool(getattr(parallel, "_is_initialized", False))
    for var in _THREAD_VARS:
        if var == "NUMBA_NUM_THREADS" and started:
            os.environ.setdefault(var, str(sys.modules["numba"].config.NUMBA_NUM_THREADS))
            continue
        os.environ.setdefault(var, "1")
    if pin and hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        # The last allowed CPU: on a shared box the first one tends to carry interrupts.
        os.sched_setaffinity(0, {cpus[-1]})
        return cpus[-1]
    return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "-"


def machine_info() -> dict[str, Any]:
    """CPU model, cores (all and usable by this process), load, python and library versions."""
    import numpy as np

    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "load_average": load,
        "platform": platform.platform(terse=True),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "python-fcl": _version("python-fcl"),
        "ompl": _version("ompl"),
        "onnxruntime": _version("onnxruntime"),
        "numba": _version("numba"),
        "threads": {v: os.environ.get(v, "") for v in _THREAD_VARS},
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def machine_line(info: dict[str, Any]) -> str:
    load = "/".join(str(x) for x in info["load_average"]) or "?"
    return (f"machine: {info['cpu']}, {info['cores']} cores ({info['cores_usable']} usable), load {load}; "
            f"python {info['python']}, numpy {info['numpy']}, python-fcl {info['python-fcl']}, "
            f"ompl {info['ompl']}, onnxruntime {info['onnxruntime']}")


class UsageError(Exception):
    """Bad options: one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise UsageError(message)


def positive_int(text: str) -> int:
    """argparse type for counts: an integer >= 1 (0 would otherwise read as "not given" and run the default)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 1")
    return value


def run_main(name: str, body, argv: Sequence[str] | None) -> int:
    """Run ``body(argv) -> int``: bad options are one line and exit 2, any other failure one line and exit 3."""
    try:
        return int(body(list(sys.argv[1:] if argv is None else argv)) or 0)
    except UsageError as exc:
        print(f"ganplan bench {name}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ganplan bench {name}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback (GANPLAN_DEBUG=1 shows it)
        if os.environ.get("GANPLAN_DEBUG"):
            raise
        print(f"ganplan bench {name}: failed: {type(exc).__name__}: {' '.join(str(exc).split())} "
              f"(set GANPLAN_DEBUG=1 for the traceback)", file=sys.stderr)
        return 3


def parser(name: str, description: str) -> argparse.ArgumentParser:
    p = _Parser(prog=f"ganplan bench {name}", description=description,
                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a small, fast run (smoke test / development)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (worlds, states, planners)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR,
                   help="directory for <name>[-quick].json and .md")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    return p


def progress(iterable: Iterable, args: argparse.Namespace, desc: str, total: int | None = None):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, file=sys.stderr, leave=False, dynamic_ncols=True,
                disable=bool(getattr(args, "no_progress", False)))


def progress_bar(args: argparse.Namespace, desc: str, total: int):
    """A manual tqdm bar on stderr (``.update(1)`` per step, ``.close()`` at the end)."""
    from tqdm import tqdm

    return tqdm(desc=desc, total=total, file=sys.stderr, leave=False, dynamic_ncols=True,
                disable=bool(getattr(args, "no_progress", False)))


def stats(values: Sequence[float]) -> dict[str, float]:
    """n, mean, p50, p95, min, max of a sample (empty -> n = 0 and NaNs)."""
    import numpy as np

    a = np.asarray(values, float)
    if a.size == 0:
        return {"n": 0, "mean": float("nan"), "p50": float("nan"), "p95": float("nan"),
                "min": float("nan"), "max": float("nan")}
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p95": float(np.percentile(a, 95)), "min": float(a.min()), "max": float(a.max())}


def md_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
        return str(v)

    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(out)


def write_results(name: str, args: argparse.Namespace, info: dict, results: dict, markdown: str) -> list[Path]:
    """Write ``<out>/<name>[-quick].json`` (machine + settings + results) and ``.md``; return the paths."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{name}-quick" if args.quick else name
    def _plain(v):  # file arguments by name only: no machine paths in a results file
        if isinstance(v, Path):
            return v.name
        if isinstance(v, (list, tuple)):
            return [_plain(x) for x in v]
        return v

    settings = {k: _plain(v) for k, v in vars(args).items() if k not in ("out",)}
    doc = {"benchmark": name, "quick": bool(args.quick), "machine": info, "settings": settings, "results": results}
    json_path = out / f"{stem}.json"
    json_path.write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
    md_path = out / f"{stem}.md"
    md_path.write_text(f"# {name} benchmark{' (quick)' if args.quick else ''}\n\n{machine_line(info)}\n\n"
                       f"{markdown.strip()}\n")
    return [json_path, md_path]


def _json_default(o: Any):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def finish(name: str, args: argparse.Namespace, info: dict, results: dict, markdown: str) -> int:
    """Print the report (machine first) and write the result files."""
    print(machine_line(info))
    print(markdown.strip())
    for p in write_results(name, args, info, results, markdown):
        print(f"wrote {_shown(p)}")
    return 0


def _shown(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)

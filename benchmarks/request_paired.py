"""Two checkouts' per-request overhead, paired: the same requests in turns, one process each.

The request benchmark's numbers move by half within an hour on a shared machine (the
same code read 33 and 56 ms before planning an hour apart), so two runs one after the other
cannot tell a change of a few milliseconds. Here a worker process per checkout (``--a``,
``--b``: a checkout's root, its ``service`` package imported from there) loads its pipeline,
then both run request i one after the other, the order alternating, for every request and
repeat: each pair sees the same machine. Requests are the request benchmark's (640x480
renders of random worlds with a person, PNG colour, png16_mm depth, RRT-Connect with the
learned sampler); times come from each worker's response as in that benchmark.

The table: each stage's p50 for A and for B, and the p50 over requests of B / A (paired).

    python -m benchmarks.request_paired --a ../old-checkout [--b .] [--frames 20] [--repeats 3]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

# (the worker runs this file as a script with another checkout on its path: nothing of this one's imported here)
STAGES = ("overhead", "parse", "decode", "perception", "encoding", "inference", "collision_setup", "planning")
_ROOT = Path(__file__).resolve().parents[1]


def _checkout(path: Path) -> Path:
    from benchmarks._common import UsageError

    root = path.expanduser().resolve()
    if not (root / "service" / "pipeline.py").is_file():
        raise UsageError(f"{path.name or path}: not a checkout (no service/pipeline.py there)")
    return root


def _body(argv: list[str]) -> int:
    from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress_bar,
                                    single_core)

    p = parser("request_paired", __doc__.split("\n\n")[0])
    p.add_argument("--a", type=Path, required=True, help="the baseline checkout's root")
    p.add_argument("--b", type=Path, default=_ROOT, help="the checkout compared with it (default: this one)")
    p.add_argument("--frames", type=positive_int, default=None, help="requests (default 20, quick 2)")
    p.add_argument("--repeats", type=positive_int, default=None, help="rounds over every request (default 3, quick 1)")
    p.add_argument("--time", type=float, default=0.1, help="allowed_planning_time per request, seconds")
    args = p.parse_args(argv)
    a, b = _checkout(args.a), _checkout(args.b)
    if not 0 < args.time <= 60:
        raise UsageError("--time must be in (0, 60]")
    n = args.frames or (2 if args.quick else 20)
    repeats = args.repeats or (1 if args.quick else 3)
    single_core(pin=False)

    import pickle
    import tempfile

    import numpy as np
    from ganplan_client import build_plan_request

    from benchmarks.perception import rendered_frames
    from service.robot import load_robot

    info = machine_info()
    frames, source = rendered_frames(load_robot(), n, args.seed, args)
    bodies = []
    for i, (_, rgb, depth, start, goal, camera) in enumerate(frames):
        mm = np.clip(np.rint(np.nan_to_num(depth) * 1000.0), 0, 65535).astype(np.uint16)
        bodies.append(build_plan_request(rgb, mm, start, goal, camera=camera.to_dict(), planner="rrtconnect",
                                         sampler="learned", time=args.time, seed=args.seed + i).model_dump_json())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bodies.pkl"
        path.write_bytes(pickle.dumps(bodies))
        workers = {"A": _Worker(a, path), "B": _Worker(b, path)}
        try:
            runs: dict[str, list[dict]] = {"A": [], "B": []}
            bar = progress_bar(args, "requests in turns", n * repeats)
            for r in range(repeats):
                for i in range(n):
                    for side in ("AB" if (i + r) % 2 == 0 else "BA"):
                        runs[side].append(workers[side].run(i))
                    bar.update(1)
            bar.close()
        finally:
            for w in workers.values():
                w.close()
    table, rows = {}, []
    for k in STAGES:
        va = np.array([t[k] for t in runs["A"]])
        vb = np.array([t[k] for t in runs["B"]])
        ratio = float(np.median(vb / np.maximum(va, 1e-9)))
        table[k] = {"a_p50": float(np.median(va)), "b_p50": float(np.median(vb)), "paired_ratio_p50": ratio}
        rows.append((k, table[k]["a_p50"] * 1e3, table[k]["b_p50"] * 1e3, ratio))
    results = {"source": source, "a": _describe(a), "b": _describe(b), "time_budget": args.time, "repeats": repeats,
               "stages": table, "runs": runs}
    md = [f"Requests: {source}; png16_mm depth, rrtconnect / learned, {args.time:g} s budget; {n} requests x "
          f"{repeats} round(s), A and B in turns (order alternating). Times in ms; overhead = the wall time of "
          f"everything but planning. A: {results['a']}, B: {results['b']}.", "",
          md_table(("stage", "A p50 ms", "B p50 ms", "B / A paired p50"), rows)]
    return finish("request-paired", args, info, results, "\n".join(md))


def _describe(root: Path) -> str:
    """A checkout as its commit (``+ changes`` when its tree differs from it), else its folder's name."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return root.name
    return f"commit {head}" + (" + changes" if dirty else "")


class _Worker:
    """A process that loads ``root``'s pipeline and runs the pickled request bodies it is told to."""

    def __init__(self, root: Path, bodies: Path):
        env = dict(os.environ, PYTHONPATH=str(root))
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", str(root), str(bodies)], cwd=root,
                                     env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.close()
            raise RuntimeError(f"the worker for {root} did not start (exit status {self.proc.poll()})")

    def run(self, i: int) -> dict:
        self.proc.stdin.write(f"{i}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"a worker stopped (exit status {self.proc.wait()})")
        return json.loads(line)

    def close(self) -> None:
        if self.proc.stdin and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _worker(root: str, bodies: str) -> None:
    """Worker side: one JSON line of stage times per request index read from stdin."""
    import pickle
    import time

    sys.path.insert(0, root)
    from ganplan_client.models import PlanRequest

    from service import codec
    from service.pipeline import Pipeline, PipelineConfig

    if not Path(codec.__file__).resolve().is_relative_to(Path(root)):
        raise SystemExit(f"service imported from {codec.__file__}, not from {root}")
    requests = pickle.loads(Path(bodies).read_bytes())
    pipeline = Pipeline.load(PipelineConfig())

    def one(body: str) -> dict:
        t0 = time.perf_counter()
        req = PlanRequest.model_validate_json(body)
        t1 = time.perf_counter()
        rgb, depth = codec.decode_frame(req.rgb.data, req.rgb.encoding, req.depth.data, req.depth.encoding,
                                        camera_size=(req.camera.width, req.camera.height), pool=pipeline.pool)
        t2 = time.perf_counter()
        resp = pipeline.plan(req, rgb, depth)
        out = {k: float(resp.timings.get(k, 0.0)) for k in STAGES[3:]}
        out.update(parse=t1 - t0, decode=t2 - t1, overhead=time.perf_counter() - t0 - resp.timings["planning"])
        return out

    for body in requests[:2]:  # warm
        one(body)
    print("ready", flush=True)
    for line in sys.stdin:
        print(json.dumps(one(requests[int(line)])), flush=True)


def main(argv: list[str] | None = None) -> int:
    from benchmarks._common import run_main

    return run_main("request_paired", _body, argv)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        _worker(sys.argv[2], sys.argv[3])
    else:
        raise SystemExit(main())

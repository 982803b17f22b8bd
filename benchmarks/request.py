"""Per-request overhead of the service, split by stage, without HTTP: parse, decode, perception, encoding, inference, collision set-up, planning.

Uses exactly what a planning worker runs: ``codec.decode_frame`` on the
base64 images of a JSON body, then ``Pipeline.plan``. Frames are 640x480
renders of random worlds with a person (``trainer.render``; the sample frame
without it), sent as PNG colour with depth both as ``npy_f32_m`` and as
``png16_mm``. ``--hard``: the held-out hard problems instead (``hard_worlds``,
png16_mm depth): every request has its own camera mount, left arm, head and
gripper openings, so every per-camera and per-state cache starts cold, as for
a client whose camera or robot moves between requests. Also ONNX Runtime inference of the shipped generator alone at
batch 1 and at the pipeline's batch (its number of proposals).

Targets (issue 5): ONNX p50 <= 0.5 ms; everything but planning <= 30 ms p50.

    python -m benchmarks.request [--quick] [--frames N] [--planner rrtconnect] [--time 1.0] [--hard]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress,
                                progress_bar, run_main, single_core, stats)

STAGES = ("parse", "decode", "perception", "encoding", "inference", "collision_setup", "planning")


def _body(argv: list[str]) -> int:
    p = parser("request", __doc__.split("\n\n")[0])
    p.add_argument("--frames", type=positive_int, default=None, help="frames (requests per depth encoding; default 20, quick 3)")
    p.add_argument("--planner", default="rrtconnect", choices=("rrt", "rrtstar", "rrtconnect"))
    p.add_argument("--sampler", default="learned", choices=("learned", "uniform"))
    p.add_argument("--time", type=float, default=1.0, help="allowed_planning_time per request, seconds")
    p.add_argument("--onnx-runs", type=positive_int, default=None, help="ONNX calls timed per batch size (default 2000, quick 200)")
    p.add_argument("--model", default=None, help="ONNX generator (default: the shipped model)")
    p.add_argument("--hard", action="store_true",
                   help="held-out hard problems (a new camera and robot state every request) instead of random worlds")
    p.add_argument("--repeats", type=positive_int, default=None,
                   help="runs of every request, in rounds over all of them (default 3, quick 1): the tables give "
                        "the p50 over all runs and the p50 over requests of each request's fastest run (on a shared "
                        "machine the speed moves by half within minutes; the fastest run is what the work costs "
                        "with the machine to itself)")
    args = p.parse_args(argv)
    n = args.frames or (3 if args.quick else 20)
    repeats = args.repeats or (1 if args.quick else 3)
    runs = args.onnx_runs or (200 if args.quick else 2000)
    if not 0 < args.time <= 60:
        raise UsageError("--time must be in (0, 60]")
    single_core(pin=False)

    import json
    import time

    import numpy as np
    from ganplan_client import build_plan_request
    from ganplan_client.models import PlanRequest

    from benchmarks.perception import rendered_frames
    from service import codec, encoding
    from service.pipeline import Pipeline, PipelineConfig

    info = machine_info()
    t = time.perf_counter()
    pipeline = Pipeline.load(PipelineConfig(model_path=args.model))
    load_s = time.perf_counter() - t
    robot = pipeline.robot
    if args.hard:
        bodies, source = _hard_bodies(n, args)
        jobs = [(i, "png16_mm") for i in range(len(bodies))]
    else:
        frames, source = rendered_frames(robot, n, args.seed, args)
        jobs = [(i, enc) for i in range(len(frames)) for enc in ("npy_f32_m", "png16_mm")]
    samples: dict[str, dict[str, list[float]]] = {}
    fastest: dict[tuple[int, str], dict[str, float]] = {}  # per request: each stage's least time over the repeats
    outcomes: dict[str, dict[str, int]] = {}
    body_bytes: dict[str, list[int]] = {}
    for rep, i, enc in progress([(r, i, enc) for r in range(repeats) for i, enc in jobs], args, "requests"):
        if args.hard:
            body = json.dumps(bodies[i])
        else:
            world, rgb, depth, start, goal, camera = frames[i]
            d = depth if enc == "npy_f32_m" else np.clip(np.rint(np.nan_to_num(depth) * 1000.0), 0, 65535).astype(np.uint16)
            body = build_plan_request(rgb, d, start, goal, camera=camera.to_dict(), planner=args.planner,
                                      sampler=args.sampler, time=args.time, seed=args.seed + i).model_dump_json()
        if rep == 0:
            body_bytes.setdefault(enc, []).append(len(body))
        t = time.perf_counter()
        req = PlanRequest.model_validate_json(body)
        parse = time.perf_counter() - t
        t = time.perf_counter()
        rgb_img, depth_img = codec.decode_frame(req.rgb.data, req.rgb.encoding, req.depth.data, req.depth.encoding,
                                                camera_size=(req.camera.width, req.camera.height), pool=pipeline.pool)
        decode = time.perf_counter() - t
        resp = pipeline.plan(req, rgb_img, depth_img, request_id=f"bench-{i}")
        row = {"parse": parse, "decode": decode, **{k: resp.timings.get(k, 0.0) for k in STAGES[2:]}}
        for k, v in row.items():
            samples.setdefault(enc, {}).setdefault(k, []).append(v)
        # wall time before planning (encoding and inference may run beside perception: not their sum)
        row["overhead"] = parse + decode + resp.timings["total"] - resp.timings["planning"]
        samples[enc].setdefault("overhead", []).append(row["overhead"])
        best = fastest.setdefault((i, enc), {})
        for k, v in row.items():
            best[k] = min(best.get(k, np.inf), v)
        if rep == 0:
            name = resp.error_code.name
            outcomes.setdefault(enc, {})[name] = outcomes.setdefault(enc, {}).get(name, 0) + 1

    gen = pipeline.generator
    encoding_shape = (encoding.CHANNELS, encoding.IMAGE_SIZE, encoding.IMAGE_SIZE)
    rng = np.random.default_rng(args.seed)
    onnx: dict[str, dict] = {}
    for batch in sorted({1, pipeline.config.proposals}):
        y_t = rng.random((batch, *encoding_shape), dtype=np.float32)
        for _ in range(20):
            gen.run(y_t)
        times = []
        for _ in range(runs):
            t = time.perf_counter()
            gen.run(y_t)
            times.append(time.perf_counter() - t)
        onnx[f"batch_{batch}"] = stats(times)

    results = {"source": source, "pipeline_load_s": load_s, "model": f"{gen.card.name}:{gen.card.version}",
               "planner": args.planner, "sampler": args.sampler, "time_budget": args.time,
               "repeats": repeats,
               "stages": {enc: {k: stats(v) for k, v in s.items()} for enc, s in samples.items()},
               "stages_best": {enc: {k: stats([b[k] for (_, e), b in fastest.items() if e == enc]) for k in s}
                               for enc, s in samples.items()},
               "outcomes": outcomes, "body_bytes": {k: stats(v) for k, v in body_bytes.items()}, "onnx": onnx}
    md = [f"Frames: {source}; {args.planner} / {args.sampler}, {args.time:g} s budget; model {results['model']} "
          f"(ONNX Runtime, 1 thread). Times in ms; overhead = the wall time of everything but planning (encoding and inference run beside perception when the pipeline overlaps them). "
          f"Every request ran {repeats} time(s), in rounds over all of them: p50 / p95 over all runs; best p50 = the "
          f"p50 over requests of each one's fastest run.", ""]
    rows = []
    for enc, st in results["stages"].items():
        best = results["stages_best"][enc]
        for k in (*STAGES, "overhead"):
            rows.append((enc, k, st[k]["p50"] * 1e3, st[k]["p95"] * 1e3, best[k]["p50"] * 1e3, st[k]["n"]))
    md += [md_table(("depth encoding", "stage", "p50 ms", "p95 ms", "best p50 ms", "runs"), rows), ""]
    md += ["Outcomes: " + "; ".join(f"{enc}: " + ", ".join(f"{k} {v}" for k, v in o.items()) for enc, o in outcomes.items()),
           "", "ONNX Runtime generator alone:", "",
           md_table(("batch", "p50 ms", "p95 ms", "runs"),
                    [(k.split("_")[1], v["p50"] * 1e3, v["p95"] * 1e3, v["n"]) for k, v in onnx.items()])]
    ov = max(st["overhead"]["p50"] for st in results["stages"].values())
    ov_best = max(st["overhead"]["p50"] for st in results["stages_best"].values())
    md += ["", f"Targets: ONNX batch 1 p50 {onnx['batch_1']['p50'] * 1e3:.3f} ms (<= 0.5 ms: "
               f"{'met' if onnx['batch_1']['p50'] <= 5e-4 else 'NOT met'}); overhead p50 {ov * 1e3:.1f} ms over all "
               f"runs (<= 30 ms: {'met' if ov <= 0.030 else 'NOT met'}), {ov_best * 1e3:.1f} ms on each request's "
               f"fastest run ({'met' if ov_best <= 0.030 else 'NOT met'})."]
    return finish("request-hard" if args.hard else "request", args, info, results, "\n".join(md))


def _hard_bodies(n: int, args) -> tuple[list[dict], str]:
    """JSON bodies of the first ``n`` held-out hard problems of stream ``args.seed`` that exist."""
    from benchmarks import truth
    from benchmarks._e2e import base_body
    from benchmarks.hard_worlds import HardWorldError, hard_problem

    robot = truth.TruthRobot.load()
    bodies, kinds, index = [], {}, 0
    with progress_bar(args, "problems", n) as bar:
        while len(bodies) < n and index < 10 * n + 10:
            try:
                problem = hard_problem(args.seed, index, robot)
            except HardWorldError:
                index += 1
                continue
            bodies.append(dict(base_body(problem, arm_only=False), planner=args.planner, sampler=args.sampler,
                               allowed_planning_time=args.time, seed=args.seed + index))
            kinds[problem.camera_kind] = kinds.get(problem.camera_kind, 0) + 1
            index += 1
            bar.update(1)
    cams = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
    return bodies, (f"benchmarks.hard_worlds: held-out hard problems of seed {args.seed} ({len(bodies)}; cameras: {cams}), "
                    f"each with its own camera pose, left arm, head and gripper openings; png16_mm depth")


def main(argv: list[str] | None = None) -> int:
    return run_main("request", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

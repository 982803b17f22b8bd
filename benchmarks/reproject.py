"""Re-projection into the canonical camera: cost for 640x480 frames and depth error against the training view.

Random worlds (``trainer.worlds.random_world``, a stream of this benchmark's own), the whole robot at a
random full state, noise-free frames rendered by ``trainer.render`` from the training camera and from
the ``jittered``, ``side`` and ``above`` mounts of ``benchmarks.hard_worlds`` (drawn the same way, but here,
not imported, so this needs no truth meshes). Each frame is encoded with ``service.encoding.encode_frame``
(re-projection into the training camera, then 32x32); the training camera's own frame through the same
function is the reference. Reports, per mount: the share of the reference's 32x32 cells the mount also
fills ("common"), the mean / median / p90 absolute depth error on those cells (metres), the share that are
holes, and the same error for the raw (not re-projected) frame. Cost: ``encode_frame`` and
``reproject`` alone, per 640x480 frame, one core.

    python -m benchmarks.reproject [--quick] [--worlds N]
"""

from __future__ import annotations

from benchmarks._common import (finish, machine_info, md_table, parser, positive_int, progress, run_main, single_core,
                                stats)

#: Mixed into the seed so this benchmark's worlds are none of training's ([seed, index]) or hard_worlds'.
SEED_TAG = 0x5245504A  # "REPJ"


def _mount(kind: str, rng):
    import numpy as np

    from service.camera import DEFAULT_CAMERA, look_at, realsense_d435

    if kind == "training":
        return DEFAULT_CAMERA
    if kind == "jittered":
        eye = np.array([3.5, -0.7, 1.35]) + rng.normal(0.0, 0.15, 3).clip(-0.3, 0.3)
        target = np.array([0.6, -0.5, 0.15]) + rng.normal(0.0, 0.08, 3).clip(-0.16, 0.16)
    elif kind == "side":
        eye = np.array([0.7, -2.8, 1.2]) + rng.uniform([-0.3, -0.3, -0.2], [0.3, 0.3, 0.3])
        target = np.array([0.55, -0.45, 0.05]) + rng.uniform(-0.08, 0.08, 3)
    else:
        eye = np.array([1.6, -0.55, 2.3]) + rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.3])
        target = np.array([0.55, -0.45, -0.15]) + rng.uniform(-0.08, 0.08, 3)
    return realsense_d435(640, 480, look_at(eye, target))


def _body(argv: list[str]) -> int:
    p = parser("reproject", __doc__.split("\n\n")[0])
    p.add_argument("--worlds", type=positive_int, default=None, help="random worlds (default 12, quick 3)")
    args = p.parse_args(argv)
    n_worlds = args.worlds or (3 if args.quick else 12)
    single_core(pin=False)
    import time

    import numpy as np

    from service import encoding
    from service.camera import DEFAULT_CAMERA, DEFAULT_DEPTH_RANGE
    from service.reproject import reproject
    from service.robot import load_robot
    from trainer.render import render_rgbd
    from trainer.worlds import random_full_problems, random_world

    info = machine_info()
    robot = load_robot()
    lim = robot.joint_limits
    span = DEFAULT_DEPTH_RANGE[1] - DEFAULT_DEPTH_RANGE[0]
    kinds = ("jittered", "side", "above")
    per = {k: {"common": [], "holes": [], "mae": [], "median": [], "p90": [], "raw_mae": []} for k in kinds}
    cost_encode, cost_reproject = [], []
    for w in progress(range(n_worlds), args, "worlds"):
        rng = np.random.default_rng([SEED_TAG, args.seed, w])
        world = random_world(rng, robot=robot)
        (problem, _), = random_full_problems(world, robot, rng, 1, per_state=1)
        f0 = render_rgbd(world, robot, problem.state, DEFAULT_CAMERA, noise=False)
        q = problem.start
        ref = encoding.encode_frame(f0.rgb, f0.depth, DEFAULT_CAMERA, DEFAULT_CAMERA, q, q, lim, DEFAULT_DEPTH_RANGE)
        for kind in kinds:
            cam = _mount(kind, rng)
            f = render_rgbd(world, robot, problem.state, cam, noise=False)
            t = time.perf_counter()
            y = encoding.encode_frame(f.rgb, f.depth, cam, DEFAULT_CAMERA, q, q, lim, DEFAULT_DEPTH_RANGE)
            cost_encode.append(time.perf_counter() - t)
            t = time.perf_counter()
            reproject(f.rgb, f.depth, cam, DEFAULT_CAMERA, 64, 64)
            cost_reproject.append(time.perf_counter() - t)
            both = (ref[3] > 0) & (y[3] > 0)
            err = np.abs(ref[3] - y[3])[both] * span
            raw = encoding.encode_rgbd(f.rgb, f.depth, q, q, lim, DEFAULT_DEPTH_RANGE)
            raw_both = (ref[3] > 0) & (raw[3] > 0)
            r = per[kind]
            r["common"].append(both.sum() / max((ref[3] > 0).sum(), 1))
            r["holes"].append(float((y[3] == 0).mean()))
            r["mae"].append(float(err.mean()) if err.size else float("nan"))
            r["median"].append(float(np.median(err)) if err.size else float("nan"))
            r["p90"].append(float(np.percentile(err, 90)) if err.size else float("nan"))
            r["raw_mae"].append(float((np.abs(ref[3] - raw[3])[raw_both] * span).mean()))
    ce, cr = stats(cost_encode[1:]), stats(cost_reproject[1:])  # the first call compiles / loads the kernel
    results = {"worlds": n_worlds, "per_mount": {k: {m: stats(v) for m, v in r.items()} for k, r in per.items()},
               "encode_frame_s": ce, "reproject_s": cr}
    rows = [(k, np.mean(r["common"]), np.mean(r["holes"]), np.mean(r["mae"]), np.mean(r["median"]),
             np.mean(r["p90"]), np.mean(r["raw_mae"])) for k, r in per.items()]
    md = "\n".join([
        f"{n_worlds} random worlds, the whole robot at a random full state, noise-free 640x480 frames; "
        "reference: the training camera's frame through the same encode_frame. Errors in metres, on 32x32 "
        "cells both fill (mean over worlds).",
        "",
        md_table(("mount", "common cells", "holes", "mean abs error", "median", "p90",
                  "raw frame (not re-projected) mean abs error"), rows),
        "",
        f"Cost per 640x480 frame (one core, other jobs sharing it): encode_frame min {ce['min'] * 1e3:.2f} ms, "
        f"p50 {ce['p50'] * 1e3:.2f} ms, p95 {ce['p95'] * 1e3:.2f} ms; reproject alone min {cr['min'] * 1e3:.2f} ms, "
        f"p50 {cr['p50'] * 1e3:.2f} ms, p95 {cr['p95'] * 1e3:.2f} ms.",
    ])
    return finish("reproject", args, info, results, md)


def main(argv: list[str] | None = None) -> int:
    return run_main("reproject", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

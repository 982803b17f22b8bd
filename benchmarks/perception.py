"""Perception for 640x480 RGB-D frames: the image-space self-filter's cost, the whole of perception with either
self-filter, and what the unknown space behind the robot costs.

Frames are rendered by ``trainer.render`` (simulated RealSense D435 with noise
and dropouts, the training camera) from random worlds with a person, the robot
at a collision-free start state; without the trainer the shipped
``examples/sample_frame.npz`` is used for every frame (then no world, so no
refusal figures). Per frame (the first one excluded from timings: it builds the
robot's render meshes, surface samples and volume grids):

* ``service.perception.perceive`` with the image filter (the default) and with
  the radius fallback: total seconds (median of ``--repeat`` runs per frame);
* the image filter alone (render of the whole robot + the per-pixel test,
  ``stats["seconds_image_filter"]``), with the static bodies' image cached (a
  request from the same camera, torso, head and left arm) and uncached (the
  cache cleared before the frame), and the rest of perception;
* unknown space behind the robot (``robot_shadow`` "all", "fixed", "off"):
  hidden voxels, the voxels the rule adds (vs "off"), how many states that are
  collision-free in the true world the perceived occupancy refuses, and how
  many 0.15 rad joint-space moves from the start (free in truth) it refuses.

    python -m benchmarks.perception [--quick] [--frames N] [--states N] [--moves N] [--repeat N]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, positive_int, progress, run_main,
                                single_core, stats)

SCOPES = ("extend", "all", "fixed", "off")
MOVE = 0.15  # rad (max-norm) of the moves from the start
RESOLUTION = 0.01  # rad, motion checks


def rendered_frames(robot, n: int, seed: int, args, width: int = 640, height: int = 480):
    """n (world, rgb, depth (H, W) float32 m, start (7,), goal (7,), camera): random worlds with a person, the
    arm at a valid start. Falls back to n copies of the sample frame when trainer.render is not importable
    (world is then None)."""
    import json
    from pathlib import Path

    import numpy as np

    from service.camera import DEFAULT_CAMERA, Camera, realsense_d435

    try:
        from trainer.render import render_rgbd, require_embree
        from trainer.worlds import random_problems, random_world

        require_embree()
    except Exception:  # noqa: BLE001 - ImportError or EmbreeMissing: use the shipped frame
        path = Path(__file__).resolve().parents[1] / "examples" / "sample_frame.npz"
        with np.load(path, allow_pickle=False) as f:
            item = (None, f["rgb"], f["depth"], f["start"], f["goal"], Camera.from_dict(json.loads(str(f["camera"]))))
        return [item] * n, "examples/sample_frame.npz (trainer.render not available)"
    camera = realsense_d435(width, height, DEFAULT_CAMERA.pose)
    rng = np.random.default_rng(seed)
    out = []
    for _ in progress(range(n), args, "rendering frames", total=n):
        world = random_world(rng, robot=robot)
        start, goal = random_problems(world, robot, rng, 1)[0]
        frame = render_rgbd(world, robot, start, camera, rng)
        out.append((world, frame.rgb, frame.depth.astype(np.float32), start, goal, camera))
    return out, f"trainer.render: {n} random worlds with a person, {width}x{height}, sensor noise on"


def _refusals(robot, world, start, results: dict, n_states: int, n_moves: int, rng) -> dict:
    """Per robot_shadow scope: fractions of truth-free states and of truth-free moves from the start refused."""
    import numpy as np

    from service.collision import CollisionChecker

    truth = CollisionChecker(robot, world.to_scene())
    qs = robot.sample_uniform(rng, 4 * n_states)
    qs = qs[truth.check(qs)][:n_states]
    dirs = rng.normal(size=(4 * n_moves, robot.dof))
    ends = start + MOVE * dirs / np.abs(dirs).max(axis=1, keepdims=True)
    ends = ends[np.all((ends >= robot.joint_limits[:, 0]) & (ends <= robot.joint_limits[:, 1]), axis=1)]
    moves = [e for e in ends if truth.motion_valid(start, e, RESOLUTION)][:n_moves]
    out = {}
    for scope, res in results.items():
        seen = CollisionChecker(robot, res.scene())
        out[scope] = {
            "states": len(qs),
            "states_refused": float(1.0 - seen.check(qs).mean()) if len(qs) else float("nan"),
            "moves": len(moves),
            "moves_refused": float(np.mean([not seen.motion_valid(start, e, RESOLUTION) for e in moves]))
            if moves else float("nan"),
            "start_refused": not seen.is_valid(start),
        }
    return out


def _body(argv: list[str]) -> int:
    p = parser("perception", __doc__.split("\n\n")[0])
    p.add_argument("--frames", type=positive_int, default=None, help="frames to time (default 20, quick 4)")
    p.add_argument("--states", type=positive_int, default=None, help="truth-free states per frame (default 300, quick 100)")
    p.add_argument("--moves", type=positive_int, default=None, help="truth-free moves from the start per frame "
                   "(default 30, quick 10)")
    p.add_argument("--repeat", type=int, default=3, help="timed runs per frame and filter (their median counts)")
    args = p.parse_args(argv)
    n = args.frames or (4 if args.quick else 20)
    n_states = args.states or (100 if args.quick else 300)
    n_moves = args.moves or (10 if args.quick else 30)
    if n < 2:
        raise UsageError("--frames must be >= 2 (the first one warms the caches and is not timed)")
    if args.repeat < 1:
        raise UsageError("--repeat must be >= 1")
    single_core(pin=False)

    import numpy as np

    from service.perception import PerceptionSettings, clear_render_cache, perceive
    from service.robot import load_robot

    info = machine_info()
    robot = load_robot()
    frames, source = rendered_frames(robot, n, args.seed, args)
    base = PerceptionSettings()
    variants = {"image": base, "radius": PerceptionSettings(self_filter="radius")}
    variants.update({f"image/{s}": PerceptionSettings(robot_shadow=s) for s in SCOPES if s != base.robot_shadow})
    rng = np.random.default_rng(args.seed + 1)
    rows = []
    for world, rgb, depth, start, goal, camera in progress(frames, args, "perceiving"):
        row: dict = {}
        results = {}
        for name, settings in variants.items():
            reps = args.repeat if "/" not in name else 1  # the scope variants are not timing rows
            runs = [perceive(depth, camera, robot, start, settings) for _ in range(reps)]
            res = runs[-1]
            results[name] = res
            filt = [x.stats["seconds_image_filter"] for x in runs if "seconds_image_filter" in x.stats]
            row.setdefault("first_s", runs[0].seconds)
            row[name] = {"seconds": float(np.median([x.seconds for x in runs])), "best_s": min(x.seconds for x in runs),
                         "image_filter_best_s": min(filt) if filt else None, "voxels": len(res.occupancy),
                         "surface": res.voxels_surface,
                         "hidden": res.voxels_shadow, "points_self": res.points_self,
                         "image_filter_s": float(np.median(filt)) if filt else None,
                         "cache_hit": res.stats.get("static_cache_hit"), "carved": res.stats.get("voxels_carved", 0),
                         "robot_shadow_voxels": res.stats.get("voxels_robot_shadow", 0)}
        colds = []
        for _ in range(args.repeat):
            clear_render_cache()
            colds.append(perceive(depth, camera, robot, start, base))
        row["image_cold"] = {"seconds": float(np.median([c.seconds for c in colds])),
                             "image_filter_s": float(np.median([c.stats["seconds_image_filter"] for c in colds])),
                             "image_filter_best_s": min(c.stats["seconds_image_filter"] for c in colds),
                             "cache_hit": any(c.stats["static_cache_hit"] for c in colds)}
        if world is not None:
            scoped = {s: results["image" if s == base.robot_shadow else f"image/{s}"] for s in SCOPES}
            row["refusals"] = _refusals(robot, world, np.asarray(start, float), scoped, n_states, n_moves, rng)
        rows.append(row)
    timed = rows[1:]

    def col(name, key):
        return [r[name][key] for r in timed if r[name].get(key) is not None]

    img_warm = stats(col("image", "image_filter_s"))
    img_cold = stats(col("image_cold", "image_filter_s"))
    total = {k: stats(col(k, "seconds")) for k in ("image", "radius")}
    rest = stats([r["image"]["seconds"] - r["image"]["image_filter_s"] for r in timed])
    best = {"image_filter_cached": stats(col("image", "image_filter_best_s")),
            "image_filter_uncached": stats(col("image_cold", "image_filter_best_s")),
            "perceive_image": stats(col("image", "best_s")), "perceive_radius": stats(col("radius", "best_s"))}
    scope_key = {s: ("image" if s == base.robot_shadow else f"image/{s}") for s in SCOPES}
    shadow = {}
    for s, k in scope_key.items():
        d = {"hidden": stats(col(k, "hidden")), "seconds": stats(col(k, "seconds")),
             "added": stats([r[k]["hidden"] - r[scope_key["off"]]["hidden"] for r in timed])}
        if all("refusals" in r for r in timed):
            for key in ("states_refused", "moves_refused"):
                d[key] = stats([v for v in (r["refusals"][s][key] for r in timed) if v == v])  # NaN: none drawn
            d["starts_refused"] = int(sum(r["refusals"][s]["start_refused"] for r in timed))
        shadow[s] = d
    results = {
        "source": source, "frames_timed": len(timed), "first_frame_s": rows[0]["first_s"], "repeat": args.repeat,
        "settings": {"voxel_size": base.voxel_size, "pixel_stride": base.pixel_stride,
                     "shadow_depth": base.shadow_depth, "tall_shadow_depth": base.tall_shadow_depth,
                     "image_filter_scale": base.image_filter_scale,
                     "image_filter_dilate_px": base.image_filter_dilate_px,
                     "image_filter_base": base.image_filter_base, "image_filter_mesh_cell": base.image_filter_mesh_cell,
                     "robot_shadow": base.robot_shadow, "states_per_frame": n_states, "moves_per_frame": n_moves,
                     "move_rad": MOVE},
        "image_filter_s": {"static_cached": img_warm, "uncached": img_cold},
        "perceive_s": total, "perceive_rest_s": rest, "best_of_runs_s": best,
        "robot_shadow": shadow,
        **{k: stats(col("image", k)) for k in ("voxels", "surface", "hidden", "points_self")},
        "per_frame": rows,
    }

    def ms(s):
        return s["p50"] * 1e3, s["p95"] * 1e3

    md = [
        f"Frames: {source}. {base.voxel_size * 100:.0f} cm voxels, pixel stride {base.pixel_stride}, shadow "
        f"{base.shadow_depth} m ({base.tall_shadow_depth} m behind person-sized clusters). Image filter: render at "
        f"1/{base.image_filter_scale} of the image, silhouette dilated {base.image_filter_dilate_px} px, depth band "
        f"{base.image_filter_base * 100:.1f} cm + mesh {base.image_filter_mesh_cell * np.sqrt(3) * 100:.1f} cm + "
        f"{base.self_filter_sigmas} sigma(z). {len(timed)} frames timed (per frame the median of {args.repeat} runs; "
        f"one core's worth of threads, on a shared machine: see the load above); the first frame (cache "
        f"building) not counted: {rows[0]['first_s'] * 1e3:.0f} ms. \"best\": the fastest of the runs per "
        f"frame, p50 over frames (what the work costs with the machine to itself).",
        "",
        md_table(("part", "p50 ms", "p95 ms", "best p50 ms"), [
            ("image filter (render + pixel test), static bodies cached", *ms(img_warm),
             best["image_filter_cached"]["p50"] * 1e3),
            ("image filter, static bodies rendered too (cache cleared)", *ms(img_cold),
             best["image_filter_uncached"]["p50"] * 1e3),
            ("perception without the image filter (image mode)", *ms(rest), "-"),
            ("perception total, image filter", *ms(total["image"]), best["perceive_image"]["p50"] * 1e3),
            ("perception total, radius filter (fallback)", *ms(total["radius"]), best["perceive_radius"]["p50"] * 1e3),
        ]),
        "",
        "Unknown space behind the robot (robot_shadow): hidden voxels after the carve; voxels added against "
        "\"off\"; refused = judged in collision by the perceived occupancy though free in the true world "
        f"(uniform states; {MOVE} rad moves from the start, checked at {RESOLUTION} rad).",
        "",
        md_table(("robot_shadow", "hidden voxels p50", "added p50", "perceive p50 ms", "states refused (mean)",
                  "start moves refused (mean)", "starts refused"),
                 [(s, d["hidden"]["p50"], d["added"]["p50"], d["seconds"]["p50"] * 1e3,
                   f"{d['states_refused']['mean']:.1%}" if "states_refused" in d else "-",
                   f"{d['moves_refused']['mean']:.1%}" if "moves_refused" in d else "-",
                   d.get("starts_refused", "-")) for s, d in shadow.items()]),
    ]
    return finish("perception", args, info, results, "\n".join(md))


def main(argv: list[str] | None = None) -> int:
    return run_main("perception", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

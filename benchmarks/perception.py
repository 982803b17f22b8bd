"""Perception time for 640x480 RGB-D frames: depth -> points -> self-filter -> voxels with occlusion shadow.

Frames are rendered by ``trainer.render`` (simulated RealSense D435 with noise
and dropouts, the training camera) from random worlds with a person, the arm
at a collision-free start state; without the trainer the shipped
``examples/sample_frame.npz`` is used for every frame. Reports p50/p95 of
``service.perception.perceive`` per frame (first frame excluded: it builds
the robot's surface caches), voxels out, valid points, self-filtered points.

    python -m benchmarks.perception [--quick] [--frames N]
"""

from __future__ import annotations

from benchmarks._common import (UsageError, finish, machine_info, md_table, parser, progress, run_main, single_core,
                                stats)


def rendered_frames(robot, n: int, seed: int, args, width: int = 640, height: int = 480):
    """n (world, depth (H, W) float32 m, start (7,), camera): random worlds with a person, arm at a valid start.

    Falls back to n copies of the sample frame when trainer.render is not importable (world is then None).
    """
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


def _body(argv: list[str]) -> int:
    p = parser("perception", __doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=None, help="frames to time (default 20, quick 4)")
    args = p.parse_args(argv)
    n = args.frames or (4 if args.quick else 20)
    if n < 2:
        raise UsageError("--frames must be >= 2 (the first one warms the caches and is not timed)")
    single_core(pin=False)

    from service.perception import PerceptionSettings, perceive
    from service.robot import load_robot

    info = machine_info()
    robot = load_robot()
    frames, source = rendered_frames(robot, n, args.seed, args)
    settings = PerceptionSettings()
    rows = []
    for world, rgb, depth, start, goal, camera in progress(frames, args, "perceiving"):
        res = perceive(depth, camera, robot, start, settings)
        rows.append({"seconds": res.seconds, "voxels": len(res.occupancy), "surface": res.voxels_surface,
                     "shadow": res.voxels_shadow, "points_valid": res.points_valid, "points_self": res.points_self,
                     "carved": res.stats.get("voxels_carved", 0)})
    timed = rows[1:]
    sec = stats([r["seconds"] for r in timed])
    results = {
        "source": source, "frames_timed": len(timed), "first_frame_s": rows[0]["seconds"],
        "settings": {"voxel_size": settings.voxel_size, "pixel_stride": settings.pixel_stride,
                     "shadow_depth": settings.shadow_depth, "tall_shadow_depth": settings.tall_shadow_depth},
        "seconds": sec,
        **{k: stats([r[k] for r in timed]) for k in ("voxels", "surface", "shadow", "points_valid", "points_self")},
        "per_frame": rows,
    }
    md = "\n".join([
        f"Frames: {source}. Settings: {settings.voxel_size * 100:.0f} cm voxels, pixel stride "
        f"{settings.pixel_stride}, shadow {settings.shadow_depth} m ({settings.tall_shadow_depth} m behind "
        f"person-sized clusters). First frame (cache building, not counted): {rows[0]['seconds'] * 1e3:.0f} ms.",
        "",
        md_table(("frames", "p50 ms", "p95 ms", "mean ms", "voxels out p50", "surface p50", "shadow p50",
                  "valid points p50", "self-filtered p50"),
                 [(len(timed), sec["p50"] * 1e3, sec["p95"] * 1e3, sec["mean"] * 1e3, results["voxels"]["p50"],
                   results["surface"]["p50"], results["shadow"]["p50"], results["points_valid"]["p50"],
                   results["points_self"]["p50"])]),
    ])
    return finish("perception", args, info, results, md)


def main(argv: list[str] | None = None) -> int:
    return run_main("perception", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

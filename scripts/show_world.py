"""Render one random world (RGB | depth colour map) to a PNG and print timing and problem statistics.

    python scripts/show_world.py --seed 3 --out render_example.png [--problems 20] [--quick]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from PIL import Image

from service.camera import DEFAULT_CAMERA, realsense_d435
from service.robot import load_robot
from trainer.render import render_rgbd
from trainer.worlds import RIGHT_ARM_REST, random_problems, random_world, straight_line_report


def depth_colormap(depth: np.ndarray, lo: float = 0.3, hi: float = 6.0) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8; black = no reading."""
    try:
        from matplotlib import colormaps

        cmap = colormaps["turbo"]
    except ImportError:  # plain grey ramp
        cmap = None
    x = np.clip((depth - lo) / (hi - lo), 0, 1)
    rgb = (cmap(x)[..., :3] * 255).astype(np.uint8) if cmap is not None else np.repeat((255 * (1 - x))[..., None], 3, -1).astype(np.uint8)
    rgb[depth <= 0] = 0
    return rgb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default="render_example.png")
    ap.add_argument("--problems", type=int, default=20, help="start/goal pairs for the straight-line statistic")
    ap.add_argument("--frames", type=int, default=5, help="frames to time")
    ap.add_argument("--quick", action="store_true", help="160x120 camera, 5 problems")
    args = ap.parse_args()
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}")
    robot = load_robot()
    rng = np.random.default_rng(args.seed)
    world = random_world(args.seed, robot=robot)
    camera = realsense_d435(160, 120, DEFAULT_CAMERA.pose) if args.quick else DEFAULT_CAMERA
    n_problems = 5 if args.quick else args.problems
    problems = random_problems(world, robot, rng, n_problems)
    q = problems[0][0] if problems else np.asarray(RIGHT_ARM_REST)
    render_rgbd(world, robot, q, camera, rng)  # warm caches (embree scenes)
    times = []
    for _ in range(args.frames):
        t0 = time.perf_counter()
        frame = render_rgbd(world, robot, q, camera, rng)
        times.append(time.perf_counter() - t0)
    print(f"render {camera.width}x{camera.height}: median {np.median(times) * 1000:.0f} ms over {len(times)} frames")
    rep = straight_line_report(world, robot, problems)
    print(f"straight line blocked: {rep.blocked.sum()}/{rep.n} (by the world: {rep.blocked_by_world.sum()})")
    print(f"human: height {world.human['height']:.2f} m at {np.round(world.human['position'], 2).tolist()}, "
          f"table: {world.human['table'] is not None}")
    img = np.concatenate([frame.rgb, depth_colormap(frame.depth)], axis=1)
    Image.fromarray(img).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

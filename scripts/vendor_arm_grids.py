"""Write service/robots/baxter/arm_distance.npz: the right arm bodies' surface-distance grids.

    python scripts/vendor_arm_grids.py

One grid per arm body and finger variant (the meshes of ``bodies.npz``, in their own frames), 2 mm nodes
over the mesh's box grown by 4 cm, uint8 lower bounds in 0.5 mm (``collision_assets.arm_distance_grid``;
exact node distances within 1.5 cm of the surface). The collision kernel tests an occupied voxel against a
body with one lookup at the voxel's centre; only voxels within their half-diagonal of the mesh go on to
triangle tests. About 4 minutes on one core.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import collision_assets  # noqa: E402
from service.collision import robot_geometry  # noqa: E402
from service.robot import load_robot  # noqa: E402


def main() -> None:
    robot = load_robot()
    keys = sorted(robot_geometry(robot).spheres)  # every arm body and finger variant with a sphere cover
    grids = {}
    for key in keys:
        grids[key] = collision_assets.arm_distance_grid(robot.body_meshes[key])
        print(f"{key}: {grids[key].lower.shape}", flush=True)
    out = robot.robot_dir / "arm_distance.npz"
    collision_assets.save_arm_grids(out, grids)
    print(f"wrote {out.relative_to(ROOT)} ({out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()

"""Vendor Baxter into service/robots/baxter/ from the example-robot-data and hpp-baxter wheels.

    pip install example-robot-data==6.0.0 hpp-baxter==9.0.2 pycollada fast-simplification
    python scripts/vendor_baxter.py

The URDF's own collision geometry is 11 crude cylinders, so the collision meshes
are made from the visual DAE meshes: each moving body of the right arm (the
link plus its fixed children, e.g. the wrist carries hand and gripper) and each
fixed body (torso, pedestal, head, left arm at its rest pose) is merged,
decimated with quadric simplification and then inflated along vertex normals by
the largest distance any original vertex lies outside the decimated surface,
so the collision mesh never shrinks inside the visual surface.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import fast_simplification
import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.robot import LEFT_ARM_REST, parse_urdf, chain_fk  # noqa: E402

OUT = ROOT / "service" / "robots" / "baxter"


def share_dir() -> Path:
    import cmeel  # noqa: F401  (the wheels install under cmeel.prefix)

    for p in sys.path:
        cand = Path(p) / "cmeel.prefix" / "share"
        if (cand / "example-robot-data").exists():
            return cand
    raise SystemExit("example-robot-data is not installed (pip install example-robot-data==6.0.0)")


def load_visual(urdf_dir: Path, urdf, link: str) -> trimesh.Trimesh | None:
    """All visual meshes of one link, in the link frame."""
    parts = []
    for filename, origin in urdf.visuals.get(link, []):
        rel = filename.split("baxter_description/")[-1]
        m = trimesh.load(urdf_dir / rel, force="mesh")
        m.apply_transform(origin)
        parts.append(m)
    return trimesh.util.concatenate(parts) if parts else None


def decimate_and_pad(mesh: trimesh.Trimesh, ratio: float) -> tuple[trimesh.Trimesh, dict]:
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    v, f = fast_simplification.simplify(mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32), 1.0 - ratio)
    dec = trimesh.Trimesh(v, f, process=True)
    # How far original vertices stick out of the decimated surface.
    closest, dist, tri = trimesh.proximity.closest_point(dec, mesh.vertices)
    outward = np.einsum("ij,ij->i", mesh.vertices - closest, dec.face_normals[tri]) > 0
    pad = float(dist[outward].max()) if outward.any() else 0.0
    pad += 0.002  # margin for normal-offset inaccuracy at sharp vertices
    padded = trimesh.Trimesh(dec.vertices + dec.vertex_normals * pad, dec.faces, process=True)
    _, dist2, tri2 = trimesh.proximity.closest_point(padded, mesh.vertices)
    c2 = padded.triangles_center[tri2]
    outside = np.einsum("ij,ij->i", mesh.vertices - c2, padded.face_normals[tri2]) > 1e-4
    stats = {
        "faces_visual": int(len(mesh.faces)),
        "faces_collision": int(len(padded.faces)),
        "max_outside_before_pad_m": pad - 0.002,
        "pad_m": pad,
        "mean_deviation_m": float(dist.mean()),
        "vertices_outside_after_pad": int(outside.sum()),
    }
    return padded, stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ratio", type=float, default=0.2, help="fraction of arm faces kept (default 0.2)")
    ap.add_argument("--fixed-ratio", type=float, default=0.3, help="fraction of fixed-body faces kept (default 0.3)")
    args = ap.parse_args()
    share = share_dir()
    src = share / "example-robot-data" / "robots" / "baxter_description"
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "meshes").mkdir(exist_ok=True)
    shutil.copy(src / "urdf" / "baxter.urdf", OUT / "baxter.urdf")
    shutil.copy(src / "LICENSE", OUT / "LICENSE")
    shutil.copy(share / "hpp-baxter" / "srdf" / "baxter.srdf", OUT / "baxter.srdf")
    urdf = parse_urdf(OUT / "baxter.urdf")

    bodies: dict[str, trimesh.Trimesh] = {}
    # Moving bodies of the right arm: each actuated link plus its fixed subtree.
    for name in urdf.arm_links:
        parts = []
        for child, tf in urdf.fixed_subtree(name):
            m = load_visual(src, urdf, child)
            if m is not None:
                m.apply_transform(tf)
                parts.append(m)
        bodies[name] = trimesh.util.concatenate(parts)
    # Fixed bodies in the base frame.
    left = chain_fk(urdf, urdf.left_chain, np.asarray(LEFT_ARM_REST))
    fixed_parts: dict[str, list] = {"torso": [], "pedestal": [], "head": [], "left_arm": []}
    for link, tf in urdf.fixed_poses(left_q=np.asarray(LEFT_ARM_REST)).items():
        m = load_visual(src, urdf, link)
        if m is None:
            continue
        m.apply_transform(tf)
        if link.startswith("left_") or link.startswith("l_gripper"):
            fixed_parts["left_arm"].append(m)
        elif link in ("head", "screen", "display"):
            fixed_parts["head"].append(m)
        elif link == "pedestal":
            fixed_parts["pedestal"].append(m)
        elif link == "torso":
            fixed_parts["torso"].append(m)
    del left
    for k, parts in fixed_parts.items():
        bodies["fixed_" + k] = trimesh.util.concatenate(parts)

    report = {}
    for name, mesh in bodies.items():
        padded, stats = decimate_and_pad(mesh, args.fixed_ratio if name.startswith("fixed_") else args.ratio)
        padded.export(OUT / "meshes" / f"{name}.stl")
        report[name] = stats
        print(f"{name:28s} {stats['faces_visual']:7d} -> {stats['faces_collision']:6d} faces, pad {stats['pad_m'] * 1000:.1f} mm")
    from service.collision import save_grids, surface_distance_grid
    from service.robot import FIXED_BODIES

    grids = {}
    for name in FIXED_BODIES:
        mesh = trimesh.load(OUT / "meshes" / f"{name}.stl", force="mesh")
        grids[name] = surface_distance_grid(mesh)
    save_grids(OUT / "fixed_distance.npz", grids)
    from service.collision import clearance_table, save_tables
    from service.robot import load_robot

    load_robot.cache_clear()
    robot = load_robot(str(OUT))
    tables = [clearance_table(robot, link, name, step) for link, step in ((0, 0.01), (1, 0.02)) for name in FIXED_BODIES
              if (link, name) not in robot.allowed_fixed]
    save_tables(OUT / "proximal_clearance.npz", tables)
    meta = {"decimation_ratio": args.ratio, "fixed_decimation_ratio": args.fixed_ratio, "left_arm_rest": list(LEFT_ARM_REST), "bodies": report}
    (OUT / "collision_meshes.json").write_text(json.dumps(meta, indent=2) + "\n")


if __name__ == "__main__":
    main()

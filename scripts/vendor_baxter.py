"""Vendor Baxter into service/robots/baxter/ from the example-robot-data and hpp-baxter wheels.

    pip install example-robot-data==6.0.0 hpp-baxter==9.0.2 pycollada
    python scripts/vendor_baxter.py

The URDF's own collision geometry is 11 crude cylinders, so the collision
bodies are Baxter's visual meshes themselves (the DAE meshes and the URDF's
visual primitives: sonar ring, display, hand camera, range sensor), undecimated
and unpadded: the collision surface *is* the visual surface (0 mm outside for
meshes, round primitives circumscribed by < 0.3 mm; nothing inside).
A body is a link plus every link hanging off it through fixed joints; links
behind a revolute or prismatic joint are bodies of their own. So the right
wrist carries hand, camera, range sensor and gripper base, and each gripper
finger (with its tip) is a body that slides on its prismatic joint. For a
finger whose opening the caller does not give, the *envelope* variant covers
every opening: per connected component, the convex hull of the component at
the closed and the open limit (a translation's swept volume lies in that hull).

Written here, all read by ``service.robot.load_robot``:
- ``bodies.npz``: per body its mesh (float32 vertices, int32 faces) in the frame
  of the link that carries it; fingers also ``@envelope``.
- ``spheres.npz``: per body (and variant) a conservative sphere cover of the mesh;
  ``sphere_triangles.npz``: per sphere the mesh triangles that meet it.
- ``body_distance.npz``: per body that is an obstacle to the right arm (torso,
  pedestal, head, left arm, left fingers) a conservative surface-distance grid
  in the body's own frame.
- ``proximal_clearance.npz``: joint-space clearance tables of the two shoulder
  links against torso and pedestal (which never move).
- ``pair_clearance.npz``: 2-D joint-space clearance tables of arm links a and
  a + 2 (their relative pose depends on the two joints between them only).
- ``collision_meshes.json``: body list, triangle counts, outside distances and
  the allowed-collision pairs measured here.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.robot import (  # noqa: E402
    ARM_BODIES, RobotState, WORLD_BODIES, body_links, body_members, load_robot, parse_urdf,
)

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
    for source, origin in urdf.visuals.get(link, []):
        if source.startswith("primitive:"):
            m = primitive_mesh(source)
        else:
            m = trimesh.load(urdf_dir / source.split("baxter_description/")[-1], force="mesh")
        m.apply_transform(origin)
        parts.append(m)
    return trimesh.util.concatenate(parts) if parts else None


def primitive_mesh(source: str, sections: int = 48) -> trimesh.Trimesh:
    """A URDF visual primitive as a mesh that contains it (round shapes circumscribed, so never inside)."""
    _, kind, nums = source.split(":")
    v = [float(x) for x in nums.split()]
    if kind == "box":
        return trimesh.creation.box(extents=v)
    if kind == "cylinder":
        # faces of a circumscribed prism lie outside the true cylinder
        return trimesh.creation.cylinder(radius=v[0] / np.cos(np.pi / sections), height=v[1], sections=sections)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    # scale so every face's plane is at least r from the centre (faces of an icosphere are inside its vertices)
    inner = float(np.abs(np.einsum("ij,ij->i", sphere.face_normals, sphere.triangles_center)).min())
    sphere.apply_scale(v[0] / inner)
    return sphere


def body_mesh(src: Path, urdf, body: str) -> trimesh.Trimesh:
    parts = []
    for child, tf in body_members(urdf, body):
        m = load_visual(src, urdf, child)
        if m is not None:
            m.apply_transform(tf)
            parts.append(m)
    mesh = trimesh.util.concatenate(parts)
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)


def finger_envelope(mesh: trimesh.Trimesh, axis: np.ndarray, lo: float, hi: float) -> trimesh.Trimesh:
    """Every opening of a finger sliding along ``axis`` over [lo, hi] (metres), in its q=0 frame."""
    hulls = []
    for comp in mesh.split(only_watertight=False):
        pts = np.concatenate([comp.vertices + axis * lo, comp.vertices + axis * hi])
        hulls.append(trimesh.convex.convex_hull(pts))
    return trimesh.util.concatenate(hulls)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=float, default=0.01, help="distance-grid cell (m), default 0.01")
    ap.add_argument("--pair-step", type=float, default=0.03, help="joint step (rad) of the pair clearance tables")
    ap.add_argument("--acm-states", type=int, default=2000, help="random states for the always-touching test")
    args = ap.parse_args()
    share = share_dir()
    src = share / "example-robot-data" / "robots" / "baxter_description"
    OUT.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / "urdf" / "baxter.urdf", OUT / "baxter.urdf")
    shutil.copy(src / "LICENSE", OUT / "LICENSE")
    shutil.copy(share / "hpp-baxter" / "srdf" / "baxter.srdf", OUT / "baxter.srdf")
    urdf = parse_urdf(OUT / "baxter.urdf")

    arrays: dict[str, np.ndarray] = {}
    report: dict[str, dict] = {}
    links = body_links(urdf)
    for name in ARM_BODIES + WORLD_BODIES:
        mesh = body_mesh(src, urdf, name)
        arrays[f"{name}.vertices"] = mesh.vertices.astype(np.float32)
        arrays[f"{name}.faces"] = mesh.faces.astype(np.int32)
        report[name] = {"link": links[name], "faces": int(len(mesh.faces)), "max_outside_m": 0.0, "pad_m": 0.0}
        joint = next((j for j in urdf.joints.values() if j.child == links[name] and j.type == "prismatic"), None)
        if joint is not None:
            env = finger_envelope(mesh, joint.axis, joint.lower, joint.upper)
            arrays[f"{name}@envelope.vertices"] = env.vertices.astype(np.float32)
            arrays[f"{name}@envelope.faces"] = env.faces.astype(np.int32)
            report[name]["envelope_faces"] = int(len(env.faces))
        print(f"{name:24s} {len(mesh.faces):7d} faces (link {links[name]})")
    np.savez_compressed(OUT / "bodies.npz", **arrays)
    for stale in ("meshes", "fixed_distance.npz"):
        p = OUT / stale
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()

    from service import collision, collision_assets

    # measure with no measured pairs allowed (an earlier run's list must not hide itself)
    (OUT / "collision_meshes.json").write_text(json.dumps({"always_touching": []}) + "\n")
    load_robot.cache_clear()
    robot = load_robot(str(OUT))
    print("sphere covers ...")
    covers = collision_assets.sphere_covers(robot)
    collision_assets.save_spheres(OUT / "spheres.npz", covers)
    collision_assets.save_sphere_triangles(OUT / "sphere_triangles.npz", robot, covers)
    print("distance grids ...")
    grids = {key: collision_assets.surface_distance_grid(mesh, args.grid, exact_band=0.08)
             for key, mesh in robot.obstacle_meshes().items()}
    collision_assets.save_grids(OUT / "body_distance.npz", grids)
    print("allowed pairs ...")
    allowed = collision_assets.always_touching(robot, args.acm_states)
    print("  measured always-touching:", allowed)
    meta = {"bodies": report, "always_touching": [list(p) for p in allowed], "grid_m": args.grid,
            "default_state": RobotState.default().joint_dict()}
    (OUT / "collision_meshes.json").write_text(json.dumps(meta, indent=2) + "\n")
    load_robot.cache_clear()
    robot = load_robot(str(OUT))
    print("clearance tables ...")
    tables = [collision_assets.clearance_table(robot, link, name, step)
              for link, step in ((0, 0.01), (1, 0.02)) for name in ("torso", "pedestal")
              if not robot.allowed(ARM_BODIES[link], name)]
    collision_assets.save_tables(OUT / "proximal_clearance.npz", tables)
    print("pair tables (links a, a + 2) ...")
    # only where the sphere covers flag the pair in >= 1% of random states (the others are far apart)
    checker = collision.CollisionChecker(robot)
    _, need, _ = checker._need(robot.sample_uniform(np.random.default_rng(0), 2000))
    rates = {checker._self_pairs[c - len(checker._checks) + len(checker._self_pairs)]: float(need[:, c].mean())
             for c in range(len(checker._checks) - len(checker._self_pairs), len(checker._checks))}
    chosen = [a for a in range(5) if rates.get((a, a + 2), 0.0) >= 0.01]
    print("  pairs flagged by spheres:", {k: round(v, 3) for k, v in rates.items() if v > 0}, "-> tables for", chosen)
    collision_assets.save_pair_tables(OUT / "pair_clearance.npz", [collision_assets.pair_table(robot, a, args.pair_step)
                                                                    for a in chosen])


if __name__ == "__main__":
    main()

"""The service's robot model against the independent ground truth (benchmarks.truth): geometry and verdicts.

Two measurements, both judged by ``benchmarks.truth`` (yourdfpy + every raw
visual mesh, no code shared with ``service/robot.py``):

1. Outside distance per body: points sampled on every raw visual mesh of every
   link, posed by yourdfpy at random full states, and their distance to the
   service's collision body that carries the link (posed by the service).
   A point off the collision surface by more than the tolerance, and not
   inside it, would be a part the collision model misses.
2. Verdicts on uniformly random full states (all 19 joints, empty world):
   of the states free in truth, the share the service accepts (goal >= 99%);
   of those in collision in truth, the share it rejects (must be 100%).

    python -m benchmarks.robot_model [--quick] [--states 10000] [--seed 0]
"""

from __future__ import annotations

from benchmarks._common import finish, machine_info, md_table, parser, progress, run_main, single_core


def outside_distances(n_states: int, points: int, rng) -> dict:
    """Per service body: max / mean distance of truth surface points to the service's posed collision mesh,
    and how many lie outside it (farther than 0.5 mm and not enclosed)."""
    import numpy as np
    import trimesh

    from benchmarks.truth import TruthRobot
    from service.robot import ARM_BODIES, WORLD_BODIES, body_members, load_robot

    truth = TruthRobot.load()
    robot = load_robot()
    owner = {link: body for body in ARM_BODIES + WORLD_BODIES for link, _ in body_members(robot.urdf, body)}
    stats: dict[str, dict] = {}
    for _ in range(n_states):
        t_state = truth.sample(rng)
        ours = robot.parse_state(list(t_state), list(t_state.values()))
        meshes = robot.body_meshes_at(ours)
        for link, mesh in truth.link_meshes(t_state).items():
            body = owner.get(link)
            if body is None or len(mesh.faces) == 0:
                continue
            pts, _ = trimesh.sample.sample_surface(mesh, points, seed=int(rng.integers(1 << 31)))
            _, dist, _ = trimesh.proximity.closest_point(meshes[body], pts)
            s = stats.setdefault(body, {"links": set(), "max_m": 0.0, "sum": 0.0, "n": 0, "outside": 0})
            s["links"].add(link)
            s["max_m"] = max(s["max_m"], float(dist.max()))
            s["sum"] += float(dist.sum())
            s["n"] += len(dist)
            s["outside"] += int((dist > 5e-4).sum())
    return {b: {"links": sorted(s["links"]), "max_outside_m": s["max_m"], "mean_outside_m": s["sum"] / s["n"],
                "points": s["n"], "points_off_surface": s["outside"]} for b, s in sorted(stats.items())}


def verdicts(n_states: int, per_config: int, rng, args) -> dict:
    """Acceptance of truth-free and rejection of truth-colliding uniformly random full states."""
    import numpy as np

    from benchmarks.truth import RIGHT_ARM_JOINTS, TruthChecker, TruthRobot
    from service.collision import CollisionChecker
    from service.robot import load_robot

    truth = TruthRobot.load()
    judge = TruthChecker(truth, [], floor_z=None)
    robot = load_robot()
    counts = {"free_truth": 0, "free_accepted": 0, "coll_truth": 0, "coll_rejected": 0}
    missed: list = []
    refused: list = []
    configs = max(1, n_states // per_config)
    for _ in progress(range(configs), args, desc="full states"):
        base = truth.sample(rng)
        ours = robot.parse_state(list(base), list(base.values()))
        checker = CollisionChecker(robot, state=ours)
        arms = np.array([[truth.sample(rng)[n] for n in RIGHT_ARM_JOINTS] for _ in range(per_config)])
        accepted = checker.check(arms)
        for arm, ok in zip(arms, accepted):
            contacts = judge.state_collisions(truth.with_arm(base, arm))
            if contacts:
                counts["coll_truth"] += 1
                counts["coll_rejected"] += int(not ok)
                if ok:
                    missed.append({"state": truth.with_arm(base, arm), "contacts": [c._asdict() for c in contacts]})
            else:
                counts["free_truth"] += 1
                counts["free_accepted"] += int(ok)
                if not ok and len(refused) < 20:
                    refused.append(truth.with_arm(base, arm))
    return {
        **counts,
        "accepted_of_free": counts["free_accepted"] / max(counts["free_truth"], 1),
        "rejected_of_colliding": counts["coll_rejected"] / max(counts["coll_truth"], 1),
        "missed_collisions": missed[:20],
        "refused_free_examples": refused,
    }


def _body(argv) -> int:
    ap = parser("robot_model", __doc__)
    ap.add_argument("--states", type=int, default=10000, help="random full states for the verdicts")
    ap.add_argument("--per-config", type=int, default=100, help="right-arm states per draw of the other 12 joints")
    ap.add_argument("--surface-states", type=int, default=5, help="full states for the outside distances")
    ap.add_argument("--points", type=int, default=200, help="surface points per link and state")
    args = ap.parse_args(argv)
    if args.quick:
        args.states, args.per_config, args.surface_states, args.points = 600, 50, 1, 60
    single_core()
    import numpy as np

    rng = np.random.default_rng(args.seed)
    info = machine_info()
    surface = outside_distances(args.surface_states, args.points, rng)
    verdict = verdicts(args.states, args.per_config, rng, args)
    rows = [[b, ", ".join(s["links"]), f"{s['max_outside_m'] * 1000:.2f}", f"{s['mean_outside_m'] * 1000:.3f}",
             f"{s['points_off_surface']}/{s['points']}"] for b, s in surface.items()]
    md = "\n".join([
        "Service robot model vs the independent truth (yourdfpy + raw visual meshes).", "",
        "Distance of truth surface points to the service's collision body (mm):", "",
        md_table(["body", "links", "max", "mean", "off surface (> 0.5 mm)"], rows), "",
        f"Random full states (all 19 joints, empty world), {verdict['free_truth'] + verdict['coll_truth']} states:", "",
        md_table(["", "truth", "service agrees", "share"], [
            ["free in truth", verdict["free_truth"], verdict["free_accepted"], f"{verdict['accepted_of_free']:.2%}"],
            ["in collision in truth", verdict["coll_truth"], verdict["coll_rejected"],
             f"{verdict['rejected_of_colliding']:.2%}"],
        ]),
    ])
    return finish("robot_model", args, info, {"surface": surface, "verdicts": verdict}, md)


def main(argv: list[str] | None = None) -> int:
    return run_main("robot_model", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

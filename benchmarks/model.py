"""Model metrics on a dataset's held-out worlds: distance to the ground-truth exemplars and collision-free
exemplars, for one or more ONNX generators against the straight-line prior and uniform random states.

Held-out samples are the validation split of ``ganplan-train fit`` (whole worlds, ``--val-worlds`` of them,
``split_by_world`` with the training seed), so a model trained on that dataset never saw them. Each model
reads the stored y0 (the frame re-projected into the canonical camera by ``service.encoding.encode_frame``)
through the service's own ONNX Runtime class at its card's diffusion step. Rows:

* distance: mean over samples and proposals of the mean row-wise L2 distance to the ground-truth matrix in
  joint space scaled to [0, 1] (``val_l2`` of training), also split by the frame's camera mount; best of n;
* collision-free: the share of exemplar rows (every row of every proposal) that are free, judged by the
  service's checker at the sample's full robot state (left arm, head, grippers) on the world's true
  primitives, and (``--truth``) by ``benchmarks.truth.TruthChecker`` (yourdfpy + every raw visual mesh) at
  the same 19-joint state.

    python -m benchmarks.model --data data/ds9 --models service/models/ganplan.onnx runs/x/model.onnx [--truth]
"""

from __future__ import annotations

from pathlib import Path

from benchmarks._common import UsageError, finish, machine_info, md_table, parser, progress, run_main


def _line_matrices(start_u, goal_u, k: int):
    import numpy as np

    s = np.linspace(0.0, 1.0, k)[None, :, None]
    return (1.0 - s) * start_u[:, None, :] + s * goal_u[:, None, :]


def _body(argv: list[str]) -> int:
    p = parser("model", __doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="dataset folder (ganplan-train dataset --out)")
    p.add_argument("--models", type=Path, nargs="+", required=True, help="ONNX generators to compare")
    p.add_argument("--names", nargs="+", default=None, help="a label per model (default: file names)")
    p.add_argument("--val-worlds", type=float, default=0.1, help="held-out share of worlds, as in fit")
    p.add_argument("--train-seed", type=int, default=0, help="fit's --train-seed (it picks the held-out worlds)")
    p.add_argument("--samples", type=int, default=None, help="held-out samples (default all, quick 32)")
    p.add_argument("--proposals", type=int, default=4, help="proposals per sample")
    p.add_argument("--truth", action="store_true", help="also judge every exemplar with benchmarks.truth")
    args = p.parse_args(argv)
    if args.names is not None and len(args.names) != len(args.models):
        raise UsageError("--names needs one label per model")
    import numpy as np

    from service import encoding
    from service.collision import CollisionChecker
    from service.inference import Generator
    from service.robot import load_robot
    from trainer.dataset import load_world, sample_state
    from trainer.render import MOUNTS
    from trainer.shards import load_shards, split_by_world, subset
    from trainer.validation import matrix_distance

    info = machine_info()
    robot = load_robot()
    lim = robot.joint_limits
    data = load_shards(args.data)
    _, val = split_by_world(data, args.val_worlds, seed=args.train_seed)
    n = len(val["y0"])
    limit = args.samples if args.samples is not None else (32 if args.quick else n)
    idx = np.sort(np.random.default_rng(args.seed).permutation(n)[:limit])
    val = subset(val, idx)
    n = len(val["y0"])
    k = val["exemplars"].shape[1]
    group = val["state_group"] if "state_group" in val else val["world"]
    kinds = val["camera_kind"] if "camera_kind" in val else np.zeros(n, np.int8)

    checkers: dict[int, object] = {}
    truths: dict[int, object] = {}
    scenes: dict[int, object] = {}
    worlds: dict[int, object] = {}
    truth_robot = None
    if args.truth:
        from benchmarks import truth as T

        truth_robot = T.TruthRobot.load()

    def service_checker(i: int):
        g = int(group[i])
        if g not in checkers:
            w = int(val["world"][i])
            if w not in worlds:
                worlds[w] = load_world(args.data, w)
                scenes[w] = worlds[w].to_scene()
            checkers[g] = CollisionChecker(robot, scenes[w], state=sample_state(val, i))
        return checkers[g]

    def truth_checker(i: int):
        from benchmarks import truth as T

        w = int(val["world"][i])
        if w not in truths:
            service_checker(i)
            meshes, names = T.world_meshes(worlds[w])
            truths[w] = T.TruthChecker(truth_robot, meshes, names=names)
        return truths[w]

    def truth_state(i: int, arm) -> dict:
        from benchmarks import truth as T

        st = sample_state(val, i)
        return T.full_state(right=arm, left=st.left, head_pan=st.head_pan, right_gripper=st.right_gripper,
                            left_gripper=st.left_gripper)

    def free_fraction(mats: np.ndarray, label: str) -> dict:
        """mats (n, P, K, 7) in [0, 1] -> share of rows free (service; truth)."""
        q = encoding.matrix_to_exemplars(mats, lim)
        ok = tot = ok_t = tot_t = 0
        for i in progress(range(n), args, f"checking {label}"):
            qs = q[i].reshape(-1, 7)
            ok += int(service_checker(i).check(qs).sum())
            tot += len(qs)
            if args.truth:
                tc = truth_checker(i)
                ok_t += sum(tc.state_free(truth_state(i, qq)) for qq in qs)
                tot_t += len(qs)
        return {"service": ok / max(tot, 1), "truth": (ok_t / tot_t) if tot_t else None, "rows": tot}

    def distances(mats: np.ndarray) -> dict:
        d = matrix_distance(mats, val["exemplars"])  # (n, P)
        out = {"l2": float(d.mean()), "best_of_n_l2": float(d.min(axis=1).mean())}
        for j, name in enumerate(MOUNTS):
            sel = kinds == j
            if sel.any():
                out[f"l2_{name}"] = float(d[sel].mean())
        return out

    rows = {}
    start_u = np.clip(encoding.scale_joints(val["start"], lim), 0, 1)
    goal_u = np.clip(encoding.scale_joints(val["goal"], lim), 0, 1)
    line = _line_matrices(start_u, goal_u, k)[:, None].astype(np.float32)
    rows["straight line (prior)"] = {**distances(line), **{"free": free_fraction(line, "straight line")}}
    rng = np.random.default_rng(args.seed + 1)
    uniform = rng.uniform(size=(n, args.proposals, k, 7)).astype(np.float32)
    rows["uniform random states"] = {"free": free_fraction(uniform, "uniform")}
    labels = args.names or [m.name for m in args.models]
    cards = {}
    for label, path in zip(labels, args.models):
        gen = Generator(path, joint_names=robot.joint_names, joint_limits=lim)
        cards[label] = {"name": gen.card.name, "version": gen.card.version,
                        "dataset": gen.card.dataset.get("digest", "")[:12], "metrics": gen.card.metrics}
        mrng = np.random.default_rng(args.seed + 2)
        mats = np.stack([gen.propose(val["y0"][i], args.proposals, mrng) for i in range(n)])
        rows[label] = {**distances(mats), "free": free_fraction(mats, label)}

    counts = {name: int(np.sum(kinds == j)) for j, name in enumerate(MOUNTS)}
    results = {"data": str(args.data), "samples": n, "worlds": int(len(np.unique(val["world"]))),
               "state_groups": int(len(np.unique(group))), "mounts": counts, "proposals": args.proposals,
               "rows": rows, "cards": cards}
    header = ["", "distance to GT", "best of n", *[f"distance, {m} mount" for m in MOUNTS if counts[m]],
              "collision-free (service, full state)"] + (["collision-free (truth)"] if args.truth else [])
    table = []
    for label, r in rows.items():
        table.append([label, r.get("l2", "-"), r.get("best_of_n_l2", "-"),
                      *[r.get(f"l2_{m}", "-") for m in MOUNTS if counts[m]], r["free"]["service"]]
                     + ([r["free"]["truth"]] if args.truth else []))
    md = "\n".join([
        f"{n} held-out samples from {results['worlds']} worlds never used in training ({args.data.name}, "
        f"validation split, {results['state_groups']} full robot states; mounts: "
        + ", ".join(f"{v} {k}" for k, v in counts.items()) + f"), {args.proposals} proposals each.",
        "", md_table(header, table)])
    return finish("model", args, info, results, md)


def main(argv: list[str] | None = None) -> int:
    return run_main("model", _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())

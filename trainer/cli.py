"""``ganplan-train``: dataset, fit, export, curve, all, render-problem.

    ganplan-train dataset --out data/ds100 --worlds 100 --pairs 50
    ganplan-train fit     --data data/ds100 --out runs/main --epochs 40
    ganplan-train export  --run runs/main --out service/models/ganplan.onnx
    ganplan-train curve   --data data/ds100 --out runs/curve     # validation metric vs dataset size
    ganplan-train all     --data data/ds100 --run runs/main
    ganplan-train render-problem examples/problem_scene.json --out rendered   # then: ganplan plan rendered/problem.json

Every step is resumable: dataset skips finished shards, fit resumes from the
last checkpoint. Errors are one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


class CliError(Exception):
    pass


def _add_dataset_args(p: argparse.ArgumentParser, with_out: bool = True) -> None:
    if with_out:
        p.add_argument("--out", dest="data_out", default="data/ds100", help="dataset folder (default: %(default)s)")
    p.add_argument("--worlds", type=int, default=100, help="number of random workspaces (default: %(default)s)")
    p.add_argument("--pairs", type=int, default=50, help="start/goal pairs per workspace (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default: %(default)s)")
    p.add_argument("--rrtstar-time", type=float, default=0.7, help="RRT* seconds per problem (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default: %(default)s)")
    p.add_argument("--engine", choices=("process", "ray"), default="process", help="parallel engine (default: %(default)s)")
    p.add_argument("--pairs-per-state", type=int, default=5,
                   help="consecutive pairs sharing one random full robot state (default: %(default)s)")
    p.add_argument("--training-camera-only", action="store_true",
                   help="every frame from the training camera (no random mounts; the paper's setting)")
    p.add_argument("--blocked-share", type=float, default=0.0,
                   help="share of pairs whose straight joint-space line must be blocked, so the path has to go round "
                        "something (0 = pairs as drawn, the paper's; default: %(default)s)")


def _add_fit_args(p: argparse.ArgumentParser, run_flag: str = "--out") -> None:
    p.add_argument(run_flag, dest="run", default="runs/main", help="run folder for checkpoints/curves (default: %(default)s)")
    p.add_argument("--epochs", type=int, default=40, help="epochs (default: %(default)s)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (paper: 4e-5; default: the trainer's)")
    p.add_argument("--batch-size", type=int, default=128, help="batch size (default: %(default)s)")
    p.add_argument("--aux-l1", type=float, default=None, help="weight of the auxiliary L1 term (0 = pure WGAN-GP)")
    p.add_argument("--pretrain-steps", type=int, default=1000,
                   help="supervised L1 warm-start steps before the adversarial epochs (0 = none; default: %(default)s)")
    p.add_argument("--val-worlds", type=float, default=0.1, help="fraction of worlds held out (default: %(default)s)")
    p.add_argument("--max-samples", type=int, default=None, help="train on at most this many samples")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    p.add_argument("--train-seed", type=int, default=0, help="training seed (default: %(default)s)")
    p.add_argument("--clean-condition", action="store_true",
                   help="diffuse the image channels only; start/goal stay exact (beyond the paper)")


def cmd_dataset(args) -> int:
    from trainer.dataset import DatasetConfig, build_dataset

    cfg = DatasetConfig(worlds=args.worlds, pairs_per_world=args.pairs, seed=args.seed, rrtstar_time=args.rrtstar_time,
                        workers=args.workers, engine=args.engine, pairs_per_state=args.pairs_per_state,
                        random_mounts=not args.training_camera_only, blocked_share=args.blocked_share)
    manifest = build_dataset(cfg, args.data_out)
    print(json.dumps({k: manifest[k] for k in ("worlds", "pairs", "digest", "failed_ground_truth")}))
    return 0


def _checkers(data_dir: str, data: dict) -> tuple[dict, str]:
    """(checkers, key): one service checker per world (dataset format 1: the default robot state) or per
    state group (format 2: the world's scene with the robot's other joints as that group's problems had them)."""
    from service.collision import CollisionChecker
    from service.robot import load_robot
    from trainer.dataset import load_world, sample_state

    robot = load_robot()
    if "state_group" not in data:
        return {int(w): CollisionChecker(robot, load_world(data_dir, int(w)).to_scene())
                for w in np.unique(data["world"])}, "world"
    out, scenes = {}, {}
    for g in np.unique(data["state_group"]):
        i = int(np.flatnonzero(data["state_group"] == g)[0])
        w = int(data["world"][i])
        scene = scenes.setdefault(w, load_world(data_dir, w).to_scene())
        out[int(g)] = CollisionChecker(robot, scene, state=sample_state(data, i))
    return out, "state_group"


def load_split(data_dir: str, val_fraction: float, seed: int, max_samples: int | None = None):
    from trainer.shards import load_shards, split_by_world, subset

    if not Path(data_dir, "manifest.json").exists() and not list(Path(data_dir).glob("shard-*.npz")):
        raise CliError(f"no dataset in {data_dir} (run `ganplan-train dataset --out {data_dir}` first)")
    data = load_shards(data_dir)
    train, val = split_by_world(data, val_fraction, seed=seed)
    if max_samples is not None and max_samples < len(train["y0"]):
        idx = np.random.default_rng(seed).permutation(len(train["y0"]))[:max_samples]
        train = subset(train, np.sort(idx))
    return train, val


def run_fit(data_dir: str, run: str, args, progress: bool = True):
    from service.robot import load_robot
    from trainer.validation import collision_validate_fn
    from trainer.wgan import WGANConfig, fit

    train, val = load_split(data_dir, args.val_worlds, args.train_seed, args.max_samples)
    kw = dict(epochs=args.epochs, batch_size=args.batch_size, seed=args.train_seed, threads=args.threads,
              pretrain_steps=args.pretrain_steps, clean_condition=args.clean_condition)
    if args.lr is not None:
        kw["lr"] = args.lr
    if args.aux_l1 is not None:
        kw["aux_l1_weight"] = args.aux_l1
    cfg = WGANConfig(**kw)
    robot = load_robot()
    checkers, key = _checkers(data_dir, val)
    validate = collision_validate_fn(val, checkers, robot.joint_limits, key=key)
    return fit(cfg, train, val, run, validate_fn=validate, progress=progress), len(train["y0"]), len(val["y0"])


def cmd_fit(args) -> int:
    result, n_train, n_val = run_fit(args.data, args.run, args)
    print(f"trained on {n_train} samples, validated on {n_val}; run folder {args.run}")
    return 0


def cmd_export(args) -> int:
    from service.robot import load_robot
    from trainer.export import build_card, export_onnx
    from trainer.wgan import WGANConfig, load_generator

    run = Path(args.run)
    ckpt = run / "best.pt"
    if not ckpt.exists():
        cands = sorted(run.glob("checkpoint-*.pt"))
        if not cands:
            raise CliError(f"no checkpoint in {run} (run `ganplan-train fit` first)")
        ckpt = cands[-1]
    gen, state = load_generator(ckpt)
    cfg = WGANConfig.from_dict(state["config"])
    robot = load_robot()
    manifest_path = Path(args.data) / "manifest.json"
    dataset = {}
    if manifest_path.exists():
        m = json.loads(manifest_path.read_text())
        dataset = {"digest": m["digest"], "size": m["pairs"], "worlds": m["worlds"], "seed": m["config"]["seed"],
                   "rrtstar_time": m["config"]["rrtstar_time"], "camera": m.get("camera"),
                   "encoding": m.get("encoding"), "canonical_camera": m.get("canonical_camera"),
                   "pairs_per_state": m["config"].get("pairs_per_state"),
                   "random_mounts": m["config"].get("random_mounts", False),
                   "blocked_share": m["config"].get("blocked_share", 0.0)}
    history = state.get("history", [])
    best = next((r for r in history if r.get("epoch") == state.get("best_epoch")), history[-1] if history else {})
    metrics = {k: float(v) for k, v in best.items() if k.startswith("val_") and isinstance(v, (int, float))}
    metrics["epoch"] = int(state.get("epoch", 0))
    zero = next((r["val_l2_zero_step"] for r in history if "val_l2_zero_step" in r), None)
    if zero is not None:
        metrics["val_l2_zero_step"] = float(zero)  # the same metric for the untrained generator
    metrics["best_epoch"] = int(state.get("best_epoch") or 0)
    card = build_card(args.name, args.version, robot.joint_names, robot.joint_limits, cfg, dataset=dataset,
                      metrics=metrics)
    report = export_onnx(gen, card, args.out)
    print(f"wrote {report.path} ({report.size_bytes / 1e6:.2f} MB), parity max |diff| {report.max_abs_diff:.2e}")
    return 0


def cmd_curve(args) -> int:
    """Validation metric against training-set size: does more data pay?"""
    import csv

    from trainer.plots import plot_curve

    out = Path(args.run)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in args.sizes:
        args.max_samples = size
        result, n_train, _ = run_fit(args.data, str(out / f"n{size}"), args, progress=False)
        last = result.history[-1] if getattr(result, "history", None) else {}
        rows.append({"train_samples": n_train, **{k: v for k, v in last.items() if k.startswith("val_")}})
        print(json.dumps(rows[-1]))
    with open(out / "curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=sorted({k for r in rows for k in r}))
        w.writeheader()
        w.writerows(rows)
    plot_curve(rows, out / "curve.png")
    print(f"wrote {out / 'curve.csv'} and {out / 'curve.png'}")
    return 0


def cmd_render_problem(args) -> int:
    from .render import RenderError
    from .render_problem import render_problem

    try:
        files = render_problem(args.file, args.out, camera=args.camera, seed=args.seed, noise=not args.no_noise)
    except RenderError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {files['frame']}, {files['problem']} (scene + frame: `ganplan plan {files['problem']}`) and "
          f"{files['frame_problem']} (the frame only, as POST /v1/plan sees it)")
    return 0


def cmd_all(args) -> int:
    args.data_out = args.data
    cmd_dataset(args)
    cmd_fit(args)
    return cmd_export(args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ganplan-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("dataset", help="generate worlds, RGB-D, RRT* paths and exemplars (resumable)")
    _add_dataset_args(p)
    p.set_defaults(func=cmd_dataset)
    p = sub.add_parser("fit", help="train the WGAN-GP generator (resumable)")
    p.add_argument("--data", default="data/ds100", help="dataset folder (default: %(default)s)")
    _add_fit_args(p)
    p.set_defaults(func=cmd_fit)
    for name, helptext in (("export", "export the best checkpoint to ONNX with its model card"),):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--run", default="runs/main", help="run folder (default: %(default)s)")
        p.add_argument("--data", default="data/ds100", help="dataset folder, for the card (default: %(default)s)")
        p.add_argument("--out", default="service/models/ganplan.onnx", help="ONNX file (default: %(default)s)")
        p.add_argument("--name", default="ganplan-baxter", help="model name (default: %(default)s)")
        p.add_argument("--version", default="1.0.0", help="model version (default: %(default)s)")
        p.set_defaults(func=cmd_export)
    p = sub.add_parser("curve", help="learning curve: validation metrics against training-set size")
    p.add_argument("--data", default="data/ds100", help="dataset folder (default: %(default)s)")
    p.add_argument("--sizes", type=int, nargs="+", default=[250, 500, 1000, 2000, 4000], help="training-set sizes")
    _add_fit_args(p)
    p.set_defaults(func=cmd_curve, run="runs/curve", epochs=15)
    p = sub.add_parser("render-problem", help="render a scene problem file's RGB-D frame for `ganplan plan` "
                       "(learned sampler)",
                       description="Render a scene problem file with the simulated RealSense (robot at the file's "
                       "start state) and write OUT/frame.npz, OUT/problem.json (the scene plus the frame: "
                       "`ganplan plan OUT/problem.json` checks collisions against the scene and shows the generator "
                       "the frame) and OUT/frame_problem.json (the frame only, as POST /v1/plan sees it). Needs "
                       "the [train] extra (embreex).")
    p.add_argument("file", help="problem file (.json) with a 'scene' (docs/problem_format.md)")
    p.add_argument("--out", required=True, help="folder for frame.npz, problem.json, frame_problem.json")
    p.add_argument("--camera", metavar="FILE|JSON", help="camera to render with (default: the file's 'camera', "
                   "else the training camera)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default: %(default)s)")
    p.add_argument("--no-noise", action="store_true", help="exact depth and colour (no simulated sensor noise)")
    p.set_defaults(func=cmd_render_problem)
    p = sub.add_parser("all", help="dataset, fit and export in one go")
    p.add_argument("--data", default="data/ds100", help="dataset folder (default: %(default)s)")
    _add_dataset_args(p, with_out=False)
    _add_fit_args(p, run_flag="--run")
    p.add_argument("--name", default="ganplan-baxter")
    p.add_argument("--version", default="1.0.0")
    p.add_argument("--model-out", dest="out", default="service/models/ganplan.onnx", help="ONNX file (default: %(default)s)")
    p.set_defaults(func=cmd_all)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (CliError, ValueError, FileNotFoundError) as exc:
        print(f"ganplan-train: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ganplan-train: interrupted (progress is saved; run the same command to resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

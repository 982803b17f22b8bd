"""``ganplan check``: is this installation sound? Robot, collision checking, the model file.

Loads the robot, prints its joint limits, measures the self-collision-free
fraction of uniformly random arm states, builds a sample scene (a person and
a table from service primitives), measures state checks per second with exact
FCL and with the fast path (and that both give the same verdicts), motion
checks per second, and reads the model card of the generator file.

Exit status: 0 all good, 1 a check failed (verdicts differ, model card does
not match the robot), 2 bad input (options, unreadable model file).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

class _Usage(Exception):
    """Bad input: one line on stderr, exit 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        raise _Usage(message)


def sample_scene():
    """A person and a table in the right arm's reach, plus the floor: (Scene, one-line description).

    Service primitives only (``service`` never imports the trainer): a 1.75 m capsule for the
    person and a box for the table top. ``python -m benchmarks.collision`` measures the same
    checks on a random ``trainer.worlds`` world as well.
    """
    from .robot import FLOOR_Z
    from .scene import Box, Capsule, Scene, translation

    person = Capsule(radius=0.22, length=1.75 - 0.44, pose=translation([0.75, -0.95, FLOOR_Z + 0.875]), name="human")
    table = Box(size=(0.6, 0.8, 0.05), pose=translation([0.95, 0.05, -0.2]), name="table_top")
    return (Scene((person, table), floor_z=FLOOR_Z),
            f"human capsule r=0.22 m h=1.75 m, table top 0.6x0.8 m, floor at z={FLOOR_Z:.2f} m")


def states_per_second(checker, qs: np.ndarray, batch: int = 256) -> tuple[float, np.ndarray, float]:
    """Check ``qs`` (N, 7) in batches: (states/s, verdicts (N,), fraction of states that reached FCL)."""
    e0, s0 = checker.stats.exact_states, checker.stats.states
    out = np.empty(len(qs), bool)
    t0 = time.perf_counter()
    for i in range(0, len(qs), batch):
        out[i : i + batch] = checker.check(qs[i : i + batch])
    dt = time.perf_counter() - t0
    exact = (checker.stats.exact_states - e0) / max(checker.stats.states - s0, 1)
    return len(qs) / max(dt, 1e-12), out, exact


def motion_pairs(robot, checker, rng: np.random.Generator, n: int, step: float = 0.6) -> list[tuple[np.ndarray, np.ndarray]]:
    """n (q0, q1): q0 valid, q1 = q0 moved ``step`` rad (L2) in a random direction, within the limits."""
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    found: list[np.ndarray] = []
    for _ in range(100):
        qs = robot.sample_uniform(rng, 4 * n)
        found.extend(qs[checker.check(qs)])
        if len(found) >= n:
            break
    pairs = []
    for q0 in found[:n]:
        d = rng.normal(size=robot.dof)
        pairs.append((q0, np.clip(q0 + step * d / np.linalg.norm(d), lo, hi)))
    return pairs


def motions_per_second(checker, pairs, resolution: float) -> tuple[float, float]:
    """(motion checks/s, fraction of motions valid) at ``resolution`` rad."""
    t0 = time.perf_counter()
    ok = [checker.motion_valid(a, b, resolution) for a, b in pairs]
    dt = time.perf_counter() - t0
    return len(pairs) / max(dt, 1e-12), float(np.mean(ok)) if ok else float("nan")


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="ganplan check",
        description="Check the robot model, collision checking (exact FCL vs fast path) and a model file's card. "
        "Exit 0 when all is good, 1 when a check fails, 2 on bad input.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--model", type=Path, default=None,
                   help="ONNX generator whose model card is checked against the robot (default: the shipped model)")
    p.add_argument("--states", type=int, default=3000, help="uniform random states for the fast path's states/s")
    p.add_argument("--exact-states", type=int, default=300,
                   help="states checked with exact FCL only (also compared with the fast path's verdicts)")
    p.add_argument("--motions", type=int, default=100, help="motion checks (segments of 0.6 rad) to time")
    p.add_argument("--threads", type=int, default=1,
                   help="threads the fast path shares each batch among (1-8; the service's default is one per core)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random states")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = _build_parser().parse_args(argv)
        for name in ("states", "exact_states", "motions"):
            if getattr(args, name) < 1:
                raise _Usage(f"--{name.replace('_', '-')} must be >= 1")
        if not 1 <= args.threads <= 8:
            raise _Usage("--threads must be in [1, 8]")
        return _run(args)
    except _Usage as exc:
        print(f"ganplan check: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    from .collision import CollisionChecker
    from .inference import ModelLoadError, ModelMismatch, check_card, read_card
    from .pipeline import DEFAULT_MODEL
    from .planner import DEFAULT_MOTION_RESOLUTION
    from .robot import load_robot

    model_path = args.model if args.model is not None else DEFAULT_MODEL
    if not Path(model_path).is_file():
        raise _Usage(f"model file not found: {model_path}")
    say = (lambda *a, **k: None) if args.json else print
    report: dict = {"ok": True, "problems": []}
    t = time.perf_counter()
    robot = load_robot()
    report["robot"] = {
        "joint_names": list(robot.joint_names),
        "joint_limits": robot.joint_limits.tolist(),
        "velocity_limits": robot.velocity_limits.tolist(),
        "bodies": len(robot.link_meshes),
        "fixed_bodies": list(robot.fixed_meshes),
        "triangles": int(sum(len(m.faces) for m in robot.link_meshes)),
        "load_seconds": time.perf_counter() - t,
    }
    say(f"robot: Baxter right arm, {robot.dof} joints, {len(robot.link_meshes)} moving bodies "
        f"({report['robot']['triangles']:,} triangles), fixed bodies {', '.join(robot.fixed_meshes)}")
    say(f"  {'joint':<10} {'lower':>8} {'upper':>8} {'range':>7} {'vel':>6}  (rad, rad/s)")
    for name, (lo, hi), v in zip(robot.joint_names, robot.joint_limits, robot.velocity_limits):
        say(f"  {name:<10} {lo:8.4f} {hi:8.4f} {hi - lo:7.3f} {v:6.2f}")

    rng = np.random.default_rng(args.seed)
    empty = CollisionChecker(robot)
    empty.check(robot.sample_uniform(rng, 4))  # load the compiled pre-pass before timing
    qs = robot.sample_uniform(rng, args.states)
    _, verdict, _ = states_per_second(empty, qs)
    free = float(verdict.mean())
    report["self_collision_free_fraction"] = free
    say(f"self-collision-free: {100 * free:.1f}% of {len(qs)} uniform states (arm vs itself and the fixed bodies)")
    if free <= 0.0:
        report["problems"].append("no uniform state is self-collision free")

    scene, described = sample_scene()
    report["scene"] = described
    say(f"sample scene: {described}")
    fast = CollisionChecker(robot, scene, fast=True, threads=args.threads)
    exact = CollisionChecker(robot, scene, fast=False, scene_pitch=0.2)  # its pre-pass grids are never used
    fast.check(qs[:4])
    exact.check(qs[:4])
    fast_rate, fast_verdict, reached = states_per_second(fast, qs)
    exact_qs = qs[: args.exact_states]
    exact_rate, exact_verdict, _ = states_per_second(exact, exact_qs)
    agree = int((exact_verdict == fast_verdict[: len(exact_qs)]).sum())
    report["state_checks"] = {
        "exact_fcl_per_s": exact_rate, "exact_states": len(exact_qs),
        "fast_per_s": fast_rate, "fast_states": len(qs), "fast_reached_fcl_fraction": reached,
        "fast_threads": fast.threads,
        "valid_fraction": float(fast_verdict.mean()), "verdicts_equal": agree, "verdicts_compared": len(exact_qs),
    }
    say(f"state checks: exact FCL {exact_rate:,.0f} states/s ({len(exact_qs)} states); "
        f"fast path {fast_rate:,.0f} states/s ({len(qs)} states, {100 * reached:.0f}% reached FCL"
        f"{f', {fast.threads} threads' if fast.threads > 1 else ''})")
    say(f"  fast path verdicts equal exact FCL on {agree}/{len(exact_qs)} states; "
        f"{100 * fast_verdict.mean():.1f}% of the states are valid in the sample scene")
    if agree != len(exact_qs):
        report["problems"].append(f"fast path and exact FCL disagree on {len(exact_qs) - agree} states")

    pairs = motion_pairs(robot, fast, rng, args.motions)
    fast.motion_valid(pairs[0][0], pairs[0][1], DEFAULT_MOTION_RESOLUTION)
    m_rate, m_ok = motions_per_second(fast, pairs, DEFAULT_MOTION_RESOLUTION)
    report["motion_checks"] = {"per_s": m_rate, "motions": len(pairs), "length_rad": 0.6,
                               "resolution_rad": DEFAULT_MOTION_RESOLUTION, "valid_fraction": m_ok}
    say(f"motion checks: {m_rate:,.0f} motions/s ({len(pairs)} segments of 0.6 rad from valid states, "
        f"checked every {DEFAULT_MOTION_RESOLUTION} rad; {100 * m_ok:.0f}% free)")

    try:
        card = read_card(model_path)
        check_card(card, robot.joint_names, robot.joint_limits)
        matches = True
    except ModelMismatch as exc:
        matches = False
        report["problems"].append(str(exc))
    except ModelLoadError as exc:
        raise _Usage(str(exc)) from None
    size = card.dataset.get("size", 0)
    report["model"] = {"path": Path(model_path).name, "name": card.name, "version": card.version, "k": card.k,
                       "dataset_size": size, "diffusion_t": card.diffusion_t, "created": card.created,
                       "matches_robot": matches}
    say(f"model: {card.name} {card.version} ({Path(model_path).name}): K={card.k}, dataset {size} problems, "
        f"diffusion t={card.diffusion_t}, created {card.created}; "
        f"{'card matches the robot' if matches else 'CARD DOES NOT MATCH THE ROBOT'}")
    if not size:
        say("  note: the card reports no training data (an untrained placeholder model)")

    report["ok"] = not report["problems"]
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for p in report["problems"]:
            print(f"FAIL: {p}")
        print("OK" if report["ok"] else "check failed")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

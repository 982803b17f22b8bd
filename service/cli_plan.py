"""``ganplan plan FILE.json``: plan one problem file and print the result (a shell over service.pipeline).

The file (format in docs/problem_format.md, read by service.problem_file) holds
an RGB-D *frame*, a *scene* of primitives, or both, a start and a goal, and
optional planner settings; options override the file's settings. Planning is
the code path ``POST /v1/plan`` runs: one ``wire.PlanRequest`` into the
service's ``Pipeline``, the same state parsing, sampler, planner and response.

* frame: ``Pipeline.plan``: perception -> RGB-D+ -> generator -> plan, exactly
  the HTTP route. The frame's camera is ``--camera``, else the file's
  ``camera`` (or the .npz's), else the installed camera ``GANPLAN_CAMERA``;
  with none of them the file is refused (exit 2): the training camera is
  never assumed for a real frame.
* scene: ``Pipeline.plan_scene``: collision checks against the given
  primitives (and the floor), no perception. The learned sampler needs an
  image for the generator: a scene file with a ``frame`` (what
  ``ganplan-train render-problem`` writes) gives it one; without a frame
  only ``--sampler uniform`` works (exit 2 otherwise).

Output: text, or with ``--json`` the body ``POST /v1/plan`` would answer.
Exit status: 0 SUCCESS, 1 planned but not SUCCESS (error_code says why),
2 bad input (unreadable file, bad JSON, missing or malformed field, joint
outside its limits, bad image), 3 internal error.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from .problem_file import PLANNERS, SAMPLERS, Problem, ProblemError, load_problem, resolve_camera

MAX_TIME = 120.0
WIRE_MAX_TIME = 60.0  # the wire caps allowed_planning_time; the CLI may plan longer
NO_IMAGE = ("the learned sampler needs an RGB-D image and this scene file has none: render one with "
            "`ganplan-train render-problem FILE --out DIR` (the [train] extra) and plan DIR/problem.json, "
            "or use --sampler uniform")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise ProblemError(message)


# ----------------------------------------------------------------------------- problem -> request -> response


def _wire_state(state):
    """A RobotState as a named wire JointState (grippers only when given)."""
    from ganplan_client import models as wire

    values = state.joint_dict()
    return wire.JointState(name=list(values), position=list(values.values()))


def _placeholder_image(encoding: str):
    """The wire request needs image fields; the CLI hands the Pipeline decoded arrays, which it uses instead."""
    from ganplan_client.models import ImageData

    return ImageData(encoding=encoding, data="AA==")


def plan_request(problem: Problem, attempts: int = 1):
    """The ``POST /v1/plan`` request a problem file stands for (images travel beside it, decoded)."""
    from ganplan_client import models as wire

    request = wire.PlanRequest(
        start_state=_wire_state(problem.state),
        goal_state=_wire_state(problem.state.with_arm(problem.goal)),
        rgb=_placeholder_image("png"),
        depth=_placeholder_image("npy_f32_m"),
        camera=problem.camera,
        planner=problem.planner, sampler=problem.sampler,
        allowed_planning_time=min(problem.time, WIRE_MAX_TIME), seed=problem.seed,
        simplify=problem.simplify, time_parameterization=problem.time_parameterization,
        num_planning_attempts=attempts,
    )
    if problem.time > WIRE_MAX_TIME:
        request = request.model_copy(update={"allowed_planning_time": problem.time})
    return request


def _load_pipeline(args):
    from .inference import InferenceError
    from .pipeline import Pipeline, PipelineConfig

    try:
        return Pipeline.load(PipelineConfig(model_path=args.model, max_planning_time=MAX_TIME,
                                            proposals=args.proposals))
    except (InferenceError, OSError) as exc:
        raise ProblemError(f"cannot load the model: {exc}") from None


def run(problem: Problem, args: argparse.Namespace):
    """Plan the problem with the service's Pipeline -> wire.PlanResponse."""
    from .camera import CameraError
    from .codec import CodecError
    from .inference import InferenceError
    from .perception import BadFrame

    if problem.scene is not None and problem.rgb is None and problem.sampler == "learned":
        raise ProblemError(NO_IMAGE)
    pipeline = _load_pipeline(args)
    request = plan_request(problem, args.attempts)
    try:
        if problem.scene is None:
            return pipeline.plan(request, problem.rgb, problem.depth, request_id="cli")
        return pipeline.plan_scene(request, problem.scene, problem.rgb, problem.depth, request_id="cli")
    except (BadFrame, CameraError, CodecError) as exc:
        raise ProblemError(f"frame: {exc}") from None
    except InferenceError as exc:
        raise ProblemError(f"model: {exc}") from None


# ----------------------------------------------------------------------------- output


def _describe(problem: Problem) -> str:
    frame = None
    if problem.depth is not None:
        h, w = problem.depth.shape
        frame = f"RGB-D frame {w}x{h} ({'uint16 mm' if problem.depth.dtype == np.uint16 else 'float32 m'} depth)"
    if problem.scene is not None:
        floor = "" if problem.scene.floor_z is None else f" + floor at z={problem.scene.floor_z:.2f} m"
        what = f"scene of {len(problem.scene)} primitives{floor}" + (f", {frame} for the generator" if frame else "")
    else:
        what = frame
    return (f"{problem.path}: {what}; planner {problem.planner}, sampler {problem.sampler}, "
            f"{problem.time:g} s, seed {problem.seed}")


def print_text(problem: Problem, resp, names) -> None:
    code = resp.error_code
    print(f"problem   {_describe(problem)}")
    if problem.camera_source:
        print(f"camera    {problem.camera_source}")
    print(f"status    {code.name} ({code.val})" + (f" - {resp.stats.message}" if resp.stats and getattr(resp.stats, 'message', '') else ""))
    print(f"planning  {resp.planning_time:.3f} s" + (f", path length {resp.path_length:.3f} rad" if resp.path_length is not None else ""))
    if resp.trajectory is not None:
        pts = resp.trajectory.points
        timed = pts and pts[-1].time_from_start is not None
        print(f"waypoints {len(pts)}" + (f", {pts[-1].time_from_start:.2f} s to execute" if timed else ""))
        print("    #  " + ("  t [s] " if timed else "") + " ".join(f"{n:>9}" for n in names))
        for i, p in enumerate(pts):
            t = f"{p.time_from_start:7.3f} " if timed else ""
            print(f"  {i:3d}  {t}" + " ".join(f"{v:9.4f}" for v in p.positions))
    s = resp.stats
    if s is not None:
        extra = s.model_extra or {}
        counts = (s.learned_samples, s.uniform_samples, s.goal_samples)
        line = (f"sampler   {s.sampler}: {counts[0]} learned, {counts[1]} uniform, {counts[2]} goal samples"
                if any(counts) or s.sampler == "learned" else "sampler   uniform (OMPL's own state sampler)")
        if s.sampler == "learned":
            line += (f"; {s.proposals} proposals, {s.exemplars} exemplars; level reached {s.level_reached} of "
                     f"{s.levels - 1}, draws per level {s.samples_per_level}, valid {s.valid_per_level}; "
                     f"fell back to uniform: {'yes' if s.fell_back else 'no'}")
        print(line)
        if "collision_checks" in extra:
            print(f"checks    {extra['collision_checks']} states in {extra.get('collision_time', 0.0):.3f} s"
                  + (f"; {extra['occupied_voxels']} occupied voxels" if "occupied_voxels" in extra else "")
                  + (f"; {extra['obstacles']} obstacles" if "obstacles" in extra else ""))
    if resp.timings:
        print("timings   " + ", ".join(f"{k} {v:.3f} s" for k, v in resp.timings.items()))
    if resp.model:
        print(f"model     {resp.model}")


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="ganplan plan",
        description="Plan one problem from a JSON problem file (an RGB-D frame, a scene of primitives, or both, plus "
        "start and goal; see docs/problem_format.md) with the service's pipeline, as POST /v1/plan does, and print "
        "the result. Options override the file. Exit status: 0 SUCCESS, 1 no path (see the error code), 2 bad "
        "input, 3 internal error.",
        epilog="A frame is perceived (its obstacles are what the depth image shows); a scene's primitives\n"
        "are the obstacles as given. The learned sampler needs an image for the generator: for a\n"
        "scene file, `ganplan-train render-problem FILE --out DIR` (the [train] extra) renders one\n"
        "and writes DIR/problem.json (the scene plus the rendered frame); plan that file, or use\n"
        "--sampler uniform.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", type=Path, help="problem file (.json); image paths in it are relative to it")
    p.add_argument("--planner", choices=PLANNERS, help="planner (file's 'planner', else rrt)")
    p.add_argument("--sampler", choices=SAMPLERS,
                   help="learned: Algorithm 1 around the generator's exemplars (needs a frame: a scene file "
                        "without one is refused, see below); uniform: plain uniform sampling (file's 'sampler', "
                        "else learned)")
    p.add_argument("--time", type=float, metavar="SECONDS",
                   help=f"planning budget in seconds, at most {MAX_TIME:g} (file's 'time', else 0.5)")
    p.add_argument("--seed", type=int, help="seed of every random draw; the same seed gives the same path "
                                            "(file's 'seed', else 0)")
    p.add_argument("--attempts", type=int, default=1, metavar="N",
                   help="plan N times within the budget and print the shortest path (the wire's "
                        "num_planning_attempts, MoveIt's name; default 1). Attempts after the first run while time is "
                        "left, so more attempts trade planning time for path length")
    p.add_argument("--model", type=Path, default=None,
                   help="ONNX generator (default: the shipped model); its card must match the robot")
    p.add_argument("--proposals", type=int, default=4,
                   help="generator samples per request whose exemplars are pooled (default 4, as the service)")
    p.add_argument("--camera", metavar="FILE|JSON",
                   help="the frame's camera: a JSON file or inline JSON with the wire's camera fields (width, height, "
                        "k, pose); overrides the file's camera. Default: the file's, else GANPLAN_CAMERA, else the "
                        "frame is refused")
    p.add_argument("--json", action="store_true", help="print the POST /v1/plan response body as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except ProblemError as exc:
        print(f"ganplan plan: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ganplan plan: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - never a traceback on the terminal
        if os.environ.get("GANPLAN_DEBUG"):
            raise
        print(f"ganplan plan: internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
              f"(set GANPLAN_DEBUG=1 for the traceback)", file=sys.stderr)
        return 3


def _main(argv: list[str] | None) -> int:
    args = _build_parser().parse_args(argv)
    if args.time is not None and not (0 < args.time <= MAX_TIME):
        raise ProblemError(f"--time must be in (0, {MAX_TIME:g}] seconds")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        raise ProblemError("--seed must be in [0, 2^32)")
    if not 1 <= args.proposals <= 256:
        raise ProblemError("--proposals must be in [1, 256]")
    if not 1 <= args.attempts <= 64:
        raise ProblemError("--attempts must be in [1, 64]")
    if args.model is not None and not args.model.is_file():
        raise ProblemError(f"model file not found: {args.model}")
    from .robot import load_robot

    robot = load_robot()
    problem = load_problem(args.file, robot)
    resolve_camera(problem, args.camera, os.environ.get("GANPLAN_CAMERA"))
    for key in ("planner", "sampler", "time", "seed"):
        if getattr(args, key) is not None:
            setattr(problem, key, getattr(args, key))
    if problem.time > MAX_TIME:
        raise ProblemError(f"time must be at most {MAX_TIME:g} s")
    resp = run(problem, args)
    if args.json:
        print(resp.model_dump_json(indent=2, exclude_none=True))
    else:
        print_text(problem, resp, robot.joint_names)
    return 0 if resp.error_code.val == 1 else 1


if __name__ == "__main__":
    sys.exit(main())

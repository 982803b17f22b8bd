"""``ganplan plan FILE.json``: plan one problem from a file and print the result.

A problem file (format in docs/problem_format.md) holds either a *scene*
(primitives in the robot's base frame: the true obstacles) or an RGB-D
*frame* (image files next to the JSON file, plus an optional camera as on the
wire), a start and a goal, and optional planner settings. Command-line
options override the file's settings.

* frame: the service's own pipeline (perception -> RGB-D+ -> generator ->
  plan), exactly what ``POST /v1/plan`` runs. The frame's camera is
  ``--camera``, else the file's ``camera`` (or the .npz's), else the installed
  camera ``GANPLAN_CAMERA`` (a JSON file or inline JSON, as the service reads
  it); with none of them the file is refused (exit 2): the training camera is
  never assumed for a real frame.
* scene: collision checks against the given primitives (and the floor). The
  learned sampler needs an image: the scene is rendered with the trainer's
  simulated RealSense (``trainer.render``, the ``[train]`` extra) from the same
  camera choice, falling back to the model's training camera (the image is a
  simulation; collisions are checked against the scene itself); without
  ``trainer.render`` only ``--sampler uniform`` works.

Output: text, or with ``--json`` the body ``POST /v1/plan`` would answer.
Exit status: 0 SUCCESS, 1 planned but not SUCCESS (error_code says why),
2 bad input (unreadable file, bad JSON, missing or malformed field, joint
outside its limits, bad image), 3 internal error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = 1
PLANNERS = ("rrt", "rrtstar", "rrtconnect")
SAMPLERS = ("learned", "uniform")
DEFAULTS = {"planner": "rrt", "sampler": "learned", "time": 0.5, "seed": 0}
MAX_TIME = 120.0
_TOP_KEYS = {"format", "description", "scene", "floor_z", "frame", "camera", "start", "goal", "planner", "sampler",
             "time", "seed", "simplify", "time_parameterization"}
_PRIMITIVE_KEYS = {"type", "name", "color", "pose", "size", "radius", "length"}


class ProblemError(ValueError):
    """The problem file or an option is unusable (bad input): one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise ProblemError(message)


# ----------------------------------------------------------------------------- file -> problem


@dataclass
class Problem:
    """A parsed problem file. start/goal: (7,) rad in the robot's joint order; times in seconds."""

    path: Path
    start: np.ndarray
    goal: np.ndarray
    planner: str
    sampler: str
    time: float
    seed: int
    simplify: bool = True
    time_parameterization: bool = True
    scene: Any = None  # service.scene.Scene for scene files
    rgb: np.ndarray | None = None  # (H, W, 3) uint8 for frame files
    depth: np.ndarray | None = None  # (H, W) uint16 mm or float32 m
    camera: dict | None = None  # as on the wire (validated); frames always get one (see resolve_camera)
    camera_source: str | None = None  # where the camera came from: "the problem file", "--camera ...", ...
    names: dict = field(default_factory=dict)  # start/goal joint names as given (None = robot order)
    state: Any = None  # service.robot.RobotState at the start: left arm, head, grippers for collision

    @property
    def kind(self) -> str:
        return "scene" if self.scene is not None else "frame"


def _number(value: Any, where: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ProblemError(f"{where} must be a finite number, got {json.dumps(value)}")
    if positive and value <= 0:
        raise ProblemError(f"{where} must be positive, got {value}")
    return float(value)


def _vector(value: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise ProblemError(f"{where} must be a list of {n} numbers")
    return np.array([_number(v, f"{where}[{i}]") for i, v in enumerate(value)])


def _pose(value: Any, where: str) -> np.ndarray:
    from .camera import CameraError, quat_to_matrix

    pose = np.eye(4)
    if value is None:
        return pose
    if not isinstance(value, dict) or set(value) - {"position", "orientation"}:
        raise ProblemError(f"{where} must be an object with 'position' [x, y, z] and 'orientation' [x, y, z, w]")
    if "position" in value:
        pose[:3, 3] = _vector(value["position"], 3, f"{where}.position")
    if "orientation" in value:
        q = _vector(value["orientation"], 4, f"{where}.orientation")
        try:
            pose[:3, :3] = quat_to_matrix(q / np.linalg.norm(q) if abs(np.linalg.norm(q) - 1) < 1e-2 else q)
        except CameraError:
            raise ProblemError(f"{where}.orientation must be a unit quaternion (x, y, z, w), "
                               f"its norm is {np.linalg.norm(q):.4g}") from None
    return pose


def parse_primitive(d: Any, where: str):
    """One scene entry -> a service.scene primitive (Box, Sphere, Capsule, Cylinder)."""
    from .scene import Box, Capsule, Cylinder, SceneError, Sphere

    if not isinstance(d, dict):
        raise ProblemError(f"{where} must be an object with a 'type'")
    unknown = sorted(set(d) - _PRIMITIVE_KEYS)
    if unknown:
        raise ProblemError(f"{where}: unknown field {unknown[0]!r} (allowed: {', '.join(sorted(_PRIMITIVE_KEYS))})")
    kind = d.get("type")
    if not isinstance(kind, str) or kind.lower() not in ("box", "sphere", "capsule", "cylinder"):
        raise ProblemError(f"{where}.type must be one of box, sphere, capsule, cylinder, got {json.dumps(kind)}")
    kind = kind.lower()
    common: dict[str, Any] = {"pose": _pose(d.get("pose"), f"{where}.pose"), "name": str(d.get("name", kind))}
    if "color" in d:
        c = _vector(d["color"], 3, f"{where}.color")
        if np.any((c < 0) | (c > 255)):
            raise ProblemError(f"{where}.color must be 3 values in [0, 255]")
        common["color"] = tuple(int(v) for v in c)

    def need(key: str) -> Any:
        if key not in d:
            raise ProblemError(f"{where}: a {kind} needs {key!r}")
        return d[key]

    try:
        if kind == "box":
            size = _vector(need("size"), 3, f"{where}.size")
            if np.any(size <= 0):
                raise ProblemError(f"{where}.size must be 3 positive lengths (metres)")
            return Box(size=tuple(size), **common)
        radius = _number(need("radius"), f"{where}.radius", positive=True)
        if kind == "sphere":
            return Sphere(radius=radius, **common)
        length = _number(need("length"), f"{where}.length", positive=True)
        return (Capsule if kind == "capsule" else Cylinder)(radius=radius, length=length, **common)
    except SceneError as exc:
        raise ProblemError(f"{where}: {exc}") from None


def _joint_state(value: Any, where: str, robot) -> tuple[Any, list | None]:
    from .robot import InvalidRobotState

    names = None
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"name", "position"})
        if unknown or "position" not in value:
            raise ProblemError(f"{where} must be a list of {robot.dof} joint positions (rad) "
                               f"or an object {{\"position\": [...], \"name\": [...]}}")
        names = value.get("name")
        if names is not None and (not isinstance(names, list) or not all(isinstance(n, str) for n in names)):
            raise ProblemError(f"{where}.name must be a list of joint names")
        value = value["position"]
    if not isinstance(value, list):
        raise ProblemError(f"{where} must be a list of {robot.dof} joint positions (rad)")
    q = [_number(v, f"{where}[{i}]") for i, v in enumerate(value)]
    try:
        # any of Baxter's movable joints by name (the right arm's 7 required), as on the wire
        return robot.parse_state(names, q, what=where), names
    except InvalidRobotState as exc:  # JointLimitError included
        raise ProblemError(str(exc)) from None


def _wire_state(state):
    """A RobotState as a named wire JointState (grippers only when given)."""
    from ganplan_client import models as wire

    values = state.joint_dict()
    return wire.JointState(name=list(values), position=list(values.values()))


def _positions(value: Any) -> list:
    return list(value["position"] if isinstance(value, dict) else value)


def _read_bytes(base: Path, rel: Any, where: str) -> tuple[Path, bytes]:
    if not isinstance(rel, str) or not rel:
        raise ProblemError(f"{where} must be a file path (relative to the problem file)")
    p = Path(rel) if os.path.isabs(rel) else base / rel
    try:
        return p, p.read_bytes()
    except OSError as exc:
        raise ProblemError(f"{where}: cannot read {rel}: {exc.strerror or exc}") from None


def _load_frame(spec: Any, base: Path) -> tuple[np.ndarray, np.ndarray, dict | None]:
    """'frame' entry -> rgb (H, W, 3) uint8, depth (H, W) uint16 mm or float32 m, camera from an .npz or None."""
    from .codec import CodecError, decode_depth, decode_rgb, depth_encoding_of, rgb_encoding_of

    if isinstance(spec, str):
        spec = {"npz": spec}
    if not isinstance(spec, dict) or not (set(spec) == {"npz"} or set(spec) == {"rgb", "depth"}):
        raise ProblemError("frame must be \"file.npz\", {\"npz\": \"file.npz\"} or "
                           "{\"rgb\": \"rgb.png\", \"depth\": \"depth.npy\"}")
    if "npz" in spec:
        import io
        import zipfile

        _, raw = _read_bytes(base, spec["npz"], "frame.npz")
        try:
            with np.load(io.BytesIO(raw), allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise ProblemError(f"frame.npz: {spec['npz']} is not a readable .npz file: {exc}") from None
        missing = [k for k in ("rgb", "depth") if k not in arrays]
        if missing:
            raise ProblemError(f"frame.npz: {spec['npz']} has no array {missing[0]!r}")
        camera = None
        if "camera" in arrays:
            try:
                camera = json.loads(str(arrays["camera"]))
            except ValueError:
                raise ProblemError(f"frame.npz: the 'camera' entry of {spec['npz']} is not JSON") from None
        return arrays["rgb"], arrays["depth"], camera
    rgb_path, rgb_raw = _read_bytes(base, spec["rgb"], "frame.rgb")
    depth_path, depth_raw = _read_bytes(base, spec["depth"], "frame.depth")
    rgb_enc, depth_enc = rgb_encoding_of(rgb_raw), depth_encoding_of(depth_raw)
    if rgb_enc is None:
        raise ProblemError(f"frame.rgb: {rgb_path.name} is neither a PNG nor a JPEG")
    if depth_enc is None:
        raise ProblemError(f"frame.depth: {depth_path.name} is neither a 16-bit PNG (mm) nor a .npy (float32 m)")
    try:
        return decode_rgb(rgb_raw, rgb_enc, field="frame.rgb"), decode_depth(depth_raw, depth_enc, field="frame.depth"), None
    except CodecError as exc:
        raise ProblemError(str(exc)) from None


def _camera(value: Any, where: str = "camera") -> dict:
    from ganplan_client.models import CameraInfo
    from pydantic import ValidationError

    try:
        return CameraInfo.model_validate(value).model_dump()
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise ProblemError(f"{where}{'.' + loc if loc else ''}: {err['msg']}") from None


def load_problem(path: Path, robot) -> Problem:
    """Read and validate a problem file. Raises ProblemError (one line) for anything unusable."""
    from .robot import FLOOR_Z
    from .scene import Scene

    try:
        text = Path(path).read_text(encoding="utf-8")
    except IsADirectoryError:
        raise ProblemError(f"{path} is a directory, not a problem file") from None
    except FileNotFoundError:
        raise ProblemError(f"no such file: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None

    def no_constants(name: str):
        raise ProblemError(f"{path}: {name} is not allowed in a problem file (JSON has no NaN or Infinity)")

    try:
        d = json.loads(text, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        raise ProblemError(f"{path} is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None
    if not isinstance(d, dict):
        raise ProblemError(f"{path}: a problem file is a JSON object, got {type(d).__name__}")
    unknown = sorted(set(d) - _TOP_KEYS)
    if unknown:
        raise ProblemError(f"unknown field {unknown[0]!r} (allowed: {', '.join(sorted(_TOP_KEYS))})")
    if d.get("format", FORMAT) != FORMAT:
        raise ProblemError(f"format {d['format']!r} is not understood (this version reads format {FORMAT})")
    for key in ("start", "goal"):
        if key not in d:
            raise ProblemError(f"missing field {key!r} (7 joint positions, radians)")
    has_scene, has_frame = "scene" in d, "frame" in d
    if has_scene == has_frame:
        raise ProblemError("give either 'scene' (a list of primitives) or 'frame' (RGB-D image files), "
                           + ("not both" if has_scene else "neither is present"))
    start_state, start_names = _joint_state(d["start"], "start", robot)
    goal_state, goal_names = _joint_state(d["goal"], "goal", robot)
    try:  # only the right arm moves: the goal's other joints must equal the start's (as over HTTP)
        from ganplan_client import models as wire

        from .pipeline import parse_states
        from .robot import InvalidRobotState

        as_wire = [wire.JointState(name=n, position=list(v)) if n is not None else wire.JointState(position=list(v))
                   for n, v in ((start_names, _positions(d["start"])), (goal_names, _positions(d["goal"])))]
        start_state, goal_state = parse_states(robot, *as_wire)
    except InvalidRobotState as exc:
        raise ProblemError(str(exc)) from None
    start, goal = start_state.arm, goal_state.arm
    settings = {}
    for key, choices in (("planner", PLANNERS), ("sampler", SAMPLERS)):
        value = d.get(key, DEFAULTS[key])
        if value not in choices:
            raise ProblemError(f"{key} must be one of {', '.join(choices)}, got {json.dumps(value)}")
        settings[key] = value
    settings["time"] = _number(d.get("time", DEFAULTS["time"]), "time", positive=True)
    seed = d.get("seed", DEFAULTS["seed"])
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ProblemError(f"seed must be an integer in [0, 2^32), got {json.dumps(seed)}")
    for key in ("simplify", "time_parameterization"):
        if not isinstance(d.get(key, True), bool):
            raise ProblemError(f"{key} must be true or false")
    problem = Problem(path=Path(path), start=start, goal=goal, seed=seed,
                      simplify=d.get("simplify", True), time_parameterization=d.get("time_parameterization", True),
                      names={"start": start_names, "goal": goal_names}, state=start_state, **settings)
    base = Path(path).resolve().parent
    if has_scene:
        if not isinstance(d["scene"], list):
            raise ProblemError("scene must be a list of primitives")
        obstacles = tuple(parse_primitive(ob, f"scene[{i}]") for i, ob in enumerate(d["scene"]))
        floor = d.get("floor_z", FLOOR_Z)
        floor = None if floor is None else _number(floor, "floor_z")
        problem.scene = Scene(obstacles, floor_z=floor)
        if "camera" in d:
            problem.camera = _camera(d["camera"])
    else:
        if "floor_z" in d:
            raise ProblemError("floor_z applies to scene files only (perception finds the floor in a frame)")
        problem.rgb, problem.depth, npz_camera = _load_frame(d["frame"], base)
        if "camera" in d:
            problem.camera = _camera(d["camera"])
        elif npz_camera is not None:
            problem.camera = _camera(npz_camera, "frame.npz camera")
    if "camera" in d:
        problem.camera_source = "the problem file"
    elif problem.camera is not None:
        problem.camera_source = "the frame's .npz"
    return problem


def resolve_camera(problem: Problem, option: str | None, env: str | None) -> None:
    """The frame's camera: ``--camera``, else the file's (or its .npz's), else ``GANPLAN_CAMERA``.

    A frame with none of them is refused (ProblemError): the training camera is never assumed for
    a real image. A scene without one keeps None (it is rendered from the training camera).
    """
    from .camera import CameraError, load_camera_setting

    for value, name in ((option, "--camera"), (None if problem.camera is not None else env, "GANPLAN_CAMERA")):
        if value is None or not str(value).strip():
            continue
        try:
            problem.camera, source = load_camera_setting(value)
        except CameraError as exc:
            raise ProblemError(f"{name}: {exc}") from None
        problem.camera_source = f"{name} {source}"
        break
    if problem.kind != "frame":
        return
    if problem.camera is None:
        raise ProblemError("the frame has no camera: add 'camera' to the problem file, pass --camera (a camera "
                           "JSON file or inline JSON: width, height, k, pose), or set GANPLAN_CAMERA to the "
                           "installed camera; the training camera is never assumed")
    h, w = np.asarray(problem.depth).shape[:2]
    cw, ch = problem.camera["width"], problem.camera["height"]
    if (cw, ch) != (w, h):
        raise ProblemError(f"the camera from {problem.camera_source} is {cw}x{ch} but the frame is {w}x{h} "
                           "(its intrinsics are not rescaled: give the camera calibrated at the frame's size)")


# ----------------------------------------------------------------------------- planning


def _placeholder_image(encoding: str):
    """The wire request needs image fields; the CLI hands Pipeline.plan decoded arrays, which it uses instead."""
    from ganplan_client.models import ImageData

    return ImageData(encoding=encoding, data="AA==")


def _run_frame(problem: Problem, args: argparse.Namespace):
    from ganplan_client import models as wire

    from .camera import CameraError
    from .codec import CodecError
    from .inference import InferenceError
    from .perception import BadFrame

    pipeline = _load_pipeline(args)
    request = wire.PlanRequest(
        start_state=_wire_state(problem.state),
        goal_state=_wire_state(problem.state.with_arm(problem.goal)),
        rgb=_placeholder_image("png"),
        depth=_placeholder_image("npy_f32_m"),
        camera=problem.camera,
        planner=problem.planner, sampler=problem.sampler,
        allowed_planning_time=min(problem.time, 60.0), seed=problem.seed,
        simplify=problem.simplify, time_parameterization=problem.time_parameterization,
    )
    if problem.time > 60.0:  # the wire caps the field at 60 s; the CLI may plan longer
        request = request.model_copy(update={"allowed_planning_time": problem.time})
    try:
        return pipeline.plan(request, problem.rgb, problem.depth, request_id="cli")
    except (BadFrame, CameraError, CodecError) as exc:
        raise ProblemError(f"frame: {exc}") from None
    except InferenceError as exc:
        raise ProblemError(f"model: {exc}") from None


def _load_pipeline(args):
    from .inference import InferenceError
    from .pipeline import Pipeline, PipelineConfig

    try:
        return Pipeline.load(PipelineConfig(model_path=args.model, max_planning_time=MAX_TIME,
                                            proposals=args.proposals))
    except (InferenceError, OSError) as exc:
        raise ProblemError(f"cannot load the model: {exc}") from None


def _render_for_learned(problem: Problem, robot, card, rng):
    """Render the scene as the problem's camera (else the training camera) sees it, arm at the start state:
    (rgb, depth float32 m, camera, render s)."""
    try:
        from trainer.render import RenderError, render_rgbd, require_embree
        from trainer.worlds import World
    except ImportError as exc:
        raise ProblemError(f"the learned sampler needs an RGB-D image and a scene file has none; rendering it needs "
                           f"trainer.render (install the [train] extra: {exc.name or exc}); "
                           f"use --sampler uniform or a frame file") from None
    try:
        require_embree()
    except RenderError as exc:
        raise ProblemError(f"the learned sampler needs an RGB-D image; cannot render the scene ({exc}); "
                           f"use --sampler uniform or a frame file") from None
    from .camera import DEFAULT_CAMERA, Camera

    if problem.camera is not None:
        camera = Camera.from_dict(problem.camera)
    else:  # a simulated image for the generator only: the collision checks use the scene itself
        camera = Camera.from_dict(card.camera) if card.camera else DEFAULT_CAMERA
    t = time.perf_counter()
    frame = render_rgbd(World(seed=0, obstacles=problem.scene.obstacles), robot, problem.start, camera, rng)
    return frame.rgb, frame.depth.astype(np.float32), camera, time.perf_counter() - t


def _run_scene(problem: Problem, args: argparse.Namespace, robot):
    from ganplan_client import models as wire

    from . import encoding
    from .camera import DEFAULT_DEPTH_RANGE, Camera
    from .collision import CollisionChecker
    from .inference import Generator, InferenceError
    from .perception import depth_to_metres
    from .pipeline import DEFAULT_MODEL, PipelineConfig
    from .planner import PlannerKind, PlanningProblem, PlanSettings, SamplerKind, plan

    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    rng = np.random.default_rng(problem.seed)
    learned = problem.sampler == "learned"
    model_name = None
    exemplars = None
    sampler_settings = PipelineConfig().sampler
    if learned:
        try:
            gen = Generator(args.model or DEFAULT_MODEL, joint_names=robot.joint_names, joint_limits=robot.joint_limits)
        except (InferenceError, OSError) as exc:
            raise ProblemError(f"cannot load the model: {exc}") from None
        model_name = f"{gen.card.name}:{gen.card.version}"
        rgb, depth, camera, timings["render"] = _render_for_learned(problem, robot, gen.card, rng)
        t = time.perf_counter()
        depth_range = tuple(gen.card.depth_range) if gen.card.depth_range else DEFAULT_DEPTH_RANGE
        canonical = Camera.from_dict(gen.card.camera) if gen.card.camera else None
        y0 = encoding.encode_frame(rgb, np.nan_to_num(depth_to_metres(depth), nan=0.0), camera, canonical,
                                   problem.start, problem.goal, robot.joint_limits, depth_range)
        timings["encoding"] = time.perf_counter() - t
        t = time.perf_counter()
        exemplars = gen.exemplars(y0, args.proposals, rng)
        timings["inference"] = time.perf_counter() - t
    t = time.perf_counter()
    checker = CollisionChecker(robot, problem.scene, state=problem.state)
    # Load the compiled collision kernel now, not inside the planning budget (as Pipeline.warm_up does).
    checker.check(np.stack([problem.start, problem.goal]))
    checker.motion_valid(problem.start, problem.start + 0.01 * (problem.goal - problem.start), 0.01)
    timings["scene"] = time.perf_counter() - t
    settings = PlanSettings(planner=PlannerKind(problem.planner), sampler=SamplerKind(problem.sampler),
                            time_limit=problem.time, simplify=problem.simplify,
                            time_parameterize=problem.time_parameterization, sampler_settings=sampler_settings)
    t = time.perf_counter()
    result = plan(PlanningProblem(problem.start, problem.goal, checker, exemplars), settings, rng)
    timings["planning"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0

    trajectory = None
    if result.ok:
        times = result.times if result.times is not None else [None] * len(result.path)
        trajectory = wire.JointTrajectory(
            joint_names=list(robot.joint_names),
            points=[wire.TrajectoryPoint(positions=p.tolist(), time_from_start=None if s is None else float(s))
                    for p, s in zip(result.path, times)])
    stats = None
    if result.sampler is not None:
        stats = wire.SamplerStats(
            sampler=problem.sampler, proposals=args.proposals if learned else 0, **result.sampler.as_dict(),
            collision_checks=int(result.collision.get("states", 0)),
            collision_time=float(result.collision.get("seconds", 0.0)), obstacles=len(problem.scene),
            message=result.message)
    return wire.PlanResponse(
        error_code=wire.ErrorCode(val=int(result.status), name=result.status.name), trajectory=trajectory,
        planning_time=float(result.planning_time), path_length=result.path_length, stats=stats, model=model_name,
        request_id="cli", timings=timings)


# ----------------------------------------------------------------------------- output


def _describe(problem: Problem) -> str:
    if problem.scene is not None:
        floor = "" if problem.scene.floor_z is None else f" + floor at z={problem.scene.floor_z:.2f} m"
        what = f"scene of {len(problem.scene)} primitives{floor}"
    else:
        h, w = problem.depth.shape
        what = f"RGB-D frame {w}x{h} ({'uint16 mm' if problem.depth.dtype == np.uint16 else 'float32 m'} depth)"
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
                  + (f"; {extra['occupied_voxels']} occupied voxels" if "occupied_voxels" in extra else ""))
    if resp.timings:
        print("timings   " + ", ".join(f"{k} {v:.3f} s" for k, v in resp.timings.items()))
    if resp.model:
        print(f"model     {resp.model}")


def _build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="ganplan plan",
        description="Plan one problem from a JSON problem file (a scene of primitives, or an RGB-D frame, plus start "
        "and goal; see docs/problem_format.md) and print the result. Options override the file. Exit status: "
        "0 SUCCESS, 1 no path (see the error code), 2 bad input, 3 internal error.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", type=Path, help="problem file (.json); image paths in it are relative to it")
    p.add_argument("--planner", choices=PLANNERS, help="planner (file's 'planner', else rrt)")
    p.add_argument("--sampler", choices=SAMPLERS,
                   help="learned: Algorithm 1 around the generator's exemplars (scene files are rendered first, "
                        "which needs the [train] extra); uniform: plain uniform sampling (file's 'sampler', "
                        "else learned)")
    p.add_argument("--time", type=float, metavar="SECONDS",
                   help=f"planning budget in seconds, at most {MAX_TIME:g} (file's 'time', else 0.5)")
    p.add_argument("--seed", type=int, help="seed of every random draw; the same seed gives the same path "
                                            "(file's 'seed', else 0)")
    p.add_argument("--model", type=Path, default=None,
                   help="ONNX generator (default: the shipped model); its card must match the robot")
    p.add_argument("--proposals", type=int, default=4,
                   help="generator samples per request whose exemplars are pooled (default 4, as the service)")
    p.add_argument("--camera", metavar="FILE|JSON",
                   help="the frame's camera: a JSON file or inline JSON with the wire's camera fields (width, height, "
                        "k, pose); overrides the file's camera. Default: the file's, else GANPLAN_CAMERA, else the "
                        "frame is refused (a scene is then rendered from the training camera)")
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
    resp = _run_scene(problem, args, robot) if problem.kind == "scene" else _run_frame(problem, args)
    if args.json:
        print(resp.model_dump_json(indent=2, exclude_none=True))
    else:
        print_text(problem, resp, robot.joint_names)
    return 0 if resp.error_code.val == 1 else 1


if __name__ == "__main__":
    sys.exit(main())

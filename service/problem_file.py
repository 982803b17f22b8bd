"""Problem files for ``ganplan plan`` (format: docs/problem_format.md): read and validate one.

A problem file holds a *scene* (primitives in the robot's base frame: the true
obstacles), an RGB-D *frame* (image files next to the JSON file, plus an optional
camera as on the wire), or both (then the scene is what collisions are checked
against and the frame is the image the generator looks at, as
``ganplan-train render-problem`` writes it), a start and a goal, and optional
planner settings. Anything unusable raises ProblemError with one line.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = 1
PLANNERS = ("rrt", "rrtstar", "rrtconnect")
SAMPLERS = ("learned", "uniform")
DEFAULTS = {"planner": "rrt", "sampler": "learned", "time": 0.5, "seed": 0}
_TOP_KEYS = {"format", "description", "scene", "floor_z", "frame", "camera", "start", "goal", "planner", "sampler",
             "time", "seed", "simplify", "time_parameterization"}
_PRIMITIVE_KEYS = {"type", "name", "color", "pose", "size", "radius", "length"}


class ProblemError(ValueError):
    """The problem file or an option is unusable (bad input): one line, exit status 2."""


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
    scene: Any = None  # service.scene.Scene: the true obstacles (scene files)
    rgb: np.ndarray | None = None  # (H, W, 3) uint8 (frame files; with a scene, the generator's image of it)
    depth: np.ndarray | None = None  # (H, W) uint16 mm or float32 m
    camera: dict | None = None  # as on the wire (validated); frames always get one (see resolve_camera)
    camera_source: str | None = None  # where the camera came from: "the problem file", "--camera ...", ...
    names: dict = field(default_factory=dict)  # start/goal joint names as given (None = robot order)
    state: Any = None  # service.robot.RobotState at the start: left arm, head, grippers for collision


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
    if not (has_scene or has_frame):
        raise ProblemError("give either 'scene' (a list of primitives) or 'frame' (RGB-D image files): "
                           "neither is present")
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
    elif "floor_z" in d:
        raise ProblemError("floor_z applies to scene files only (perception finds the floor in a frame)")
    npz_camera = None
    if has_frame:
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
    a real image. A scene without a frame has no use for one (it may keep None).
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
    if problem.depth is None:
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

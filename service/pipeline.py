"""One request end to end: frame -> occupancy -> RGB-D+ -> exemplars -> plan -> response.

The HTTP workers and the CLI share this: ``Pipeline.load`` once per process
(robot, ONNX generator with its card checked against the robot, warm-up), then
per request either ``plan`` (an RGB-D frame: perception makes the obstacles, as
``POST /v1/plan`` does) or ``plan_scene`` (known geometry, e.g. a problem file's
primitives: collision checks use it as given; an RGB-D image, if any, only feeds
the generator). Both run ``_plan``: the same state parsing, sampler, planner
and PlanResult -> response conversion. Bad input raises typed errors where it enters
(InvalidRobotState, JointLimitError, BadFrame, CameraError); the API turns them
into problem+json. A start or goal in collision is an ordinary answer with the
MoveIt error code, not an error.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from ganplan_client import models as wire

from . import encoding, png, reproject
from .camera import (DEFAULT_CAMERA, DEFAULT_DEPTH_RANGE, NO_CAMERA, Camera, CameraError, CameraSizeMismatch,
                     NoCameraError)
from .collision import CollisionChecker, compile_primitive_test, default_check_threads
from .inference import Generator, ModelCard, check_card
from .overlap import beside
from .perception import BadFrame, PerceptionSettings, depth_to_metres, perceive, release_start
from .planner import PlannerKind, PlanResult, PlanSettings, PlanningProblem, PlanStatus, SamplerKind, plan
from .robot import ALL_JOINTS, ARM_JOINTS, InvalidRobotState, Robot, RobotState, load_robot
from .rrt_connect import warm_rrt_connect
from .sampler import SamplerSettings
from .scene import Scene

MODELS_DIR = Path(__file__).resolve().parent / "models"
DEFAULT_MODEL = MODELS_DIR / "ganplan.onnx"


#: The least planning time a request cut to fit its hard cap still gets (seconds).
_MIN_PLANNING_TIME = 0.01


class PlanningTimeTooLong(ValueError):
    """allowed_planning_time is above the service's cap."""


class NoImageForLearned(ValueError):
    """sampler "learned" on known geometry without an RGB-D image: the generator has nothing to look at."""


@dataclass(frozen=True)
class PipelineConfig:
    model_path: Path | None = None  # None = the shipped model
    ort_threads: int = 1
    max_planning_time: float = 10.0  # cap on allowed_planning_time, seconds
    proposals: int = 4  # generator samples (different eps) per request; their exemplars are pooled
    # Release the hidden (never seen) voxels the arm fills at the requested goal: the caller
    # asserts that pose is free. Seen surfaces are never released.
    carve_goal: bool = True
    # A start in contact with perceived voxels (never with the robot's own bodies) is left by a short certified
    # step through what the robot fills there (service.escape) instead of being refused.
    escape_start: bool = True
    # A second thread per pipeline runs the generator's encoding and inference, and perception's trim of the
    # seen voxels, while perception works out the hidden space: less time before planning on a machine with a
    # core to spare; the same answer (nothing it runs draws from the request's rng while the planner does).
    overlap: bool = True
    # Threads the compiled collision tests share each batch of states among (CollisionChecker.threads): the
    # same verdicts, planning's checks up to ~2x faster on two free cores. A request may ask for fewer (the
    # service's pool gives each running request its share of the cores).
    check_threads: int = field(default_factory=default_check_threads)
    perception: PerceptionSettings = PerceptionSettings()
    sampler: SamplerSettings = SamplerSettings()
    # The installed camera (GANPLAN_CAMERA) as on the wire, for requests without `camera`;
    # None: such requests are refused (NoCameraError). Never the training camera.
    camera: dict | None = None


def parse_states(robot: Robot, start: wire.JointState, goal: wire.JointState) -> tuple[RobotState, RobotState]:
    """Start and goal JointStates -> RobotStates. Only the right arm moves: any other joint the goal
    names must equal the start's (given or default); InvalidRobotState otherwise."""
    s = robot.parse_state(start.name, start.position, what="start_state")
    goal_values = dict(zip(goal.name, goal.position)) if goal.name is not None else {}
    g = robot.parse_state(goal.name, goal.position, what="goal_state")
    start_values = s.joint_dict()
    for name, v in goal_values.items():
        if name in ARM_JOINTS:
            continue
        ref = start_values.get(name)
        if ref is None or abs(float(v) - ref) > 1e-6:
            shown = "absent (gripper envelope)" if ref is None else f"{ref:.6g}"
            raise InvalidRobotState(f"goal_state: {name} = {float(v):.6g} but start_state has {shown}; only the "
                                    f"right arm moves, so the goal's other joints must equal the start's")
    return s, s.with_arm(g.arm)


@dataclass
class Frame:
    """rgb (H, W, 3) uint8, depth (H, W) float32 metres (NaN = no reading), camera."""

    rgb: np.ndarray
    depth_m: np.ndarray
    camera: Camera


def camera_for(info: wire.CameraInfo | None, width: int, height: int,
               installed: Camera | dict | None = None) -> Camera:
    """The camera a frame was taken with: the request's own, else the installed camera (GANPLAN_CAMERA).

    Never the training camera: with neither, NoCameraError (422 no_camera). The images must be the size
    the camera is given for (K is not rescaled): CameraSizeMismatch (422 size_mismatch) otherwise.
    """
    if info is not None:
        cam = Camera.from_dict(info.model_dump())
        if (cam.width, cam.height) != (width, height):
            raise CameraSizeMismatch(f"images are {width}x{height} but camera.width x camera.height is "
                                     f"{cam.width}x{cam.height}")
        return cam
    if installed is None:
        raise NoCameraError(NO_CAMERA)
    cam = installed if isinstance(installed, Camera) else Camera.from_dict(installed)
    if (cam.width, cam.height) != (width, height):
        raise CameraSizeMismatch(
            f"images are {width}x{height} but the installed camera (GANPLAN_CAMERA) is calibrated at "
            f"{cam.width}x{cam.height}: send frames of that size, or send `camera` with the intrinsics "
            f"for {width}x{height}")
    return cam


def make_frame(rgb: np.ndarray, depth: np.ndarray, camera: Camera) -> Frame:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BadFrame(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    depth_m = depth_to_metres(depth)
    if depth_m.shape != rgb.shape[:2]:
        raise BadFrame(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but rgb is {rgb.shape[1]}x{rgb.shape[0]}")
    if min(rgb.shape[:2]) < encoding.IMAGE_SIZE:
        raise BadFrame(f"images must be at least {encoding.IMAGE_SIZE}x{encoding.IMAGE_SIZE} pixels")
    return Frame(rgb, depth_m, camera)


@dataclass
class Pipeline:
    robot: Robot
    generator: Generator
    card: ModelCard
    config: PipelineConfig = field(default_factory=PipelineConfig)
    # the overlap's thread (PipelineConfig.overlap), made by ``load``; None: every stage on the caller's thread
    pool: Executor | None = field(default=None, repr=False, compare=False)

    @classmethod
    def load(cls, config: PipelineConfig = PipelineConfig()) -> "Pipeline":
        robot = load_robot()
        path = Path(config.model_path) if config.model_path else DEFAULT_MODEL
        gen = Generator(path, joint_names=robot.joint_names, joint_limits=robot.joint_limits,
                        intra_op_threads=config.ort_threads)
        check_card(gen.card, robot.joint_names, robot.joint_limits)
        gen.warm_up()
        pool = ThreadPoolExecutor(1, thread_name_prefix="ganplan-overlap") if config.overlap else None
        pipe = cls(robot=robot, generator=gen, card=gen.card, config=config, pool=pool)
        pipe.warm_up()
        return pipe

    def warm_up(self) -> None:
        """Compile the collision kernel, build perception's caches, touch every path once (not timed by requests)."""
        q = np.zeros(self.robot.dof)
        cam = Camera.from_dict(self.config.camera) if self.config.camera is not None else DEFAULT_CAMERA
        depth = np.full((cam.height, cam.width), 2.5, np.float32)  # a wall 2.5 m in front of the camera
        depth_to_metres(np.zeros((2, 2), np.uint16))  # png16_mm's millimetres (the wall is float32 metres)
        seen = perceive(depth, cam, self.robot, q, self.config.perception, pool=self.pool)
        # A gripper whose opening the request gives is its finger meshes, one not given their envelope: every
        # combination has its own robot render and body volumes (~0.9 s to build), paid here rather than by
        # the first request that sends openings
        for right, left in ((0.01, 0.01), (0.01, None), (None, 0.01)):
            state = RobotState(q, right_gripper=right, left_gripper=left)
            perceive(depth, cam, self.robot, state, self.config.perception, pool=self.pool, free_states=(state,))
        checker = CollisionChecker(self.robot, seen.scene(), threads=self.config.check_threads)
        checker.check(np.stack([q, q]))  # (with threads > 1 this starts the thread team)
        # random states flag self and other-body pairs: the compiled pair test (resolve_pairs) runs only for
        # flagged states, so without them its first compile (seconds) would fall into a request
        checker.check(self.robot.sample_uniform(np.random.default_rng(0), 256))
        checker.motion_valid(q, q + 0.05, 0.01)
        warm_rrt_connect(checker)  # RRT-Connect's compiled loop (~20 s to compile without numba's cache)
        # problem files' scenes of primitives (the CLI, plan_scene): their margin test and compiled loop
        warm_rrt_connect(compile_primitive_test(self.robot))
        reproject.warm_up()  # the encoding's re-projection kernels
        png.warm_up()  # the PNG row filters (codec)

    def model_card(self) -> wire.ModelCard:
        card = self.card.to_dict()
        card.update(movable_joints=list(ALL_JOINTS), default_joint_state=self.robot.default_state_dict())
        return wire.ModelCard.model_validate(card)

    # ------------------------------------------------------------------ request
    def plan(self, request: wire.PlanRequest, rgb: np.ndarray, depth: np.ndarray, *,
             request_id: str | None = None, answer_by: float | None = None,
             check_threads: int | None = None) -> wire.PlanResponse:
        """An RGB-D frame (the HTTP route): rgb (H, W, 3) uint8, depth (H, W) uint16 mm or float32 m;
        perception turns it into the obstacles, the generator looks at it. ``answer_by`` (``time.monotonic()``):
        planning gets at most what is left of it after perception and inference. ``check_threads``: at most
        this many threads for the collision tests (None: the config's ``check_threads``)."""
        return self._plan(request, rgb, depth, None, request_id, answer_by, check_threads)

    def plan_scene(self, request: wire.PlanRequest, scene: Scene, rgb: np.ndarray | None = None,
                   depth: np.ndarray | None = None, *, request_id: str | None = None) -> wire.PlanResponse:
        """Known geometry: collision checks against ``scene`` as given (no perception). rgb/depth, when
        given, are an image of it for the generator only; sampler "learned" without them raises
        NoImageForLearned."""
        if request.sampler == "learned" and (rgb is None or depth is None):
            raise NoImageForLearned("the learned sampler needs an RGB-D image of the scene for the generator")
        return self._plan(request, rgb, depth, scene, request_id, None, None)

    def _plan(self, request: wire.PlanRequest, rgb, depth, scene: Scene | None,
              request_id: str | None, answer_by: float | None, check_threads: int | None) -> wire.PlanResponse:
        t0 = time.perf_counter()
        threads = self.config.check_threads if check_threads is None else max(1, min(check_threads,
                                                                                    self.config.check_threads))
        timings: dict[str, float] = {}
        robot = self.robot
        start_state, goal_state = parse_states(robot, request.start_state, request.goal_state)
        start, goal = start_state.arm, goal_state.arm
        if request.allowed_planning_time > self.config.max_planning_time:
            raise PlanningTimeTooLong(f"allowed_planning_time {request.allowed_planning_time} s is above the service's "
                             f"cap of {self.config.max_planning_time} s")
        frame = None
        if rgb is not None:
            rgb = np.asarray(rgb)
            h, w = np.asarray(depth).shape[:2]
            camera = camera_for(request.camera, w, h, self.config.camera)
            frame = make_frame(rgb, depth, camera)
        rng = np.random.default_rng(request.seed)

        learned = request.sampler == "learned"
        seen = None
        if scene is None:
            t = time.perf_counter()
            # the whole robot as the request gives it (left arm, head, grippers): its silhouette is what the
            # self-filter removes and its volume what the carve releases
            # the goal's carve (carve_goal) inside perception: its cells worked out beside the shadows
            seen = perceive(frame.depth_m, frame.camera, robot, start_state, self.config.perception, pool=self.pool,
                            free_states=(goal_state,) if self.config.carve_goal else ())
            timings["perception"] = time.perf_counter() - t
            scene, scene_stats = seen.scene(), {"occupied_voxels": int(len(seen.occupancy))}
        else:
            scene_stats = {"obstacles": len(scene)}
        # the generator looks at the frame, not at the occupancy: on the pool while the collision set-up runs
        # (during perception the pool has perception's own work)
        generated = beside(self.pool, self._exemplars, frame, start, goal, rng) if learned else None
        t = time.perf_counter()
        checker = CollisionChecker(robot, scene, state=start_state, threads=threads)
        scene_stats["collision_threads"] = checker.threads  # what collision_checks / collision_time ran on
        if seen is None:  # given geometry: FCL decides some states, its BVHs are set-up, not planning time
            checker.prepare_exact()
        release = None
        if seen is not None and self.config.escape_start and not checker.is_valid(start):
            # the start touches the occupancy: the scene less what touches it, for the step off it only
            release = CollisionChecker(robot, release_start(seen, robot, start_state).scene(), state=start_state,
                                       threads=threads)
        timings["collision_setup"] = time.perf_counter() - t
        exemplars = None
        if learned:  # worked out beside the collision set-up
            exemplars, timings["encoding"], timings["inference"] = generated.result()
        time_limit = float(request.allowed_planning_time)
        if answer_by is not None:  # a budget above what the request's hard cap leaves is cut to fit
            time_limit = min(time_limit, max(answer_by - time.monotonic(), _MIN_PLANNING_TIME))
        settings = PlanSettings(
            planner=PlannerKind(request.planner),
            sampler=SamplerKind(request.sampler),
            time_limit=time_limit,
            simplify=request.simplify,
            time_parameterize=request.time_parameterization,
            velocity_scale=float(request.max_velocity_scaling_factor),
            acceleration_scale=float(request.max_acceleration_scaling_factor),
            sampler_settings=self.config.sampler,
            attempts=int(request.num_planning_attempts),
        )
        t = time.perf_counter()
        result = plan(PlanningProblem(start, goal, checker, exemplars, start_release=release), settings, rng)
        timings["planning"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t0
        return self._response(result, exemplars, request_id, timings, scene_stats)

    def _exemplars(self, frame: Frame, start: np.ndarray, goal: np.ndarray, rng: np.random.Generator
                   ) -> tuple[np.ndarray, float, float]:
        """The generator's exemplars for a frame (RGB-D+ encoding, then ONNX inference) and the seconds of each."""
        t = time.perf_counter()
        depth_range = tuple(self.card.depth_range) if self.card.depth_range else DEFAULT_DEPTH_RANGE
        canonical = Camera.from_dict(self.card.camera) if self.card.camera else None  # the training camera
        y0 = encoding.encode_frame(frame.rgb, np.nan_to_num(frame.depth_m, nan=0.0), frame.camera, canonical,
                                   start, goal, self.robot.joint_limits, depth_range)
        t_enc = time.perf_counter() - t
        t = time.perf_counter()
        exemplars = self.generator.exemplars(y0, self.config.proposals, rng)
        return exemplars, t_enc, time.perf_counter() - t

    def _response(self, result: PlanResult, exemplars, request_id, timings, scene_stats: dict) -> wire.PlanResponse:
        status = result.status
        trajectory = None
        if result.ok:
            times = result.times if result.times is not None else [None] * len(result.path)
            rest = None if result.times is None else [0.0] * self.robot.dof  # every waypoint is a stop
            trajectory = wire.JointTrajectory(
                joint_names=list(self.robot.joint_names),
                points=[wire.TrajectoryPoint(positions=p.tolist(), time_from_start=None if t is None else float(t),
                                             velocities=rest, accelerations=rest)
                        for p, t in zip(result.path, times)],
            )
        stats = None
        if result.sampler is not None:
            s = result.sampler.as_dict()
            stats = wire.SamplerStats(
                sampler="learned" if exemplars is not None else "uniform",
                proposals=self.config.proposals if exemplars is not None else 0,
                **s,
                collision_checks=int(result.collision.get("states", 0)),
                collision_time=float(result.collision.get("seconds", 0.0)),
                start_escape=result.start_escape,
                **scene_stats,
                message=result.message,
            )
        return wire.PlanResponse(
            error_code=wire.ErrorCode(val=int(status), name=status.name),
            trajectory=trajectory,
            planning_time=float(result.planning_time),
            path_length=result.path_length,
            stats=stats,
            model=f"{self.card.name}:{self.card.version}",
            request_id=request_id,
            timings={k: float(v) for k, v in timings.items()},
        )


__all__ = ["Pipeline", "PipelineConfig", "PlanningTimeTooLong", "NoImageForLearned", "Frame", "camera_for", "make_frame", "PlanStatus", "CameraError",
           "NoCameraError", "CameraSizeMismatch"]

"""Wire models of the GANPlan HTTP API (v1): the single source of the schema.

The service imports these models for its request validation and its responses;
the client uses them to build requests and parse answers. Field names follow
MoveIt 2 messages (``MotionPlanRequest``, ``MoveItErrorCodes``,
``trajectory_msgs/JointTrajectory``). Units: radians for joints, metres for
positions, seconds for times.

Requests forbid unknown fields; every model rejects NaN and infinities. Responses
ignore unknown fields (a newer server stays readable by an older client), and
``SamplerStats``, ``ModelCard``, ``Problem`` and ``Health`` keep them.
"""

from __future__ import annotations

import base64
import binascii
import math
from enum import IntEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema, model_validator

__all__ = [
    "DEFAULT_JOINT_NAMES",
    "MAX_JOINTS",
    "CameraInfo",
    "DepthEncoding",
    "ErrorCode",
    "Health",
    "ImageData",
    "ImageEncoding",
    "JointState",
    "JointTrajectory",
    "Limits",
    "MAX_JOINT_NAME_LENGTH",
    "ModelCard",
    "MoveItErrorCode",
    "PlanRequest",
    "PlanResponse",
    "PlannerName",
    "Pose",
    "Problem",
    "SamplerName",
    "SamplerStats",
    "TrajectoryPoint",
]

#: Joint order used when a ``JointState`` omits ``name`` (Baxter's right arm).
DEFAULT_JOINT_NAMES: tuple[str, ...] = (
    "right_s0",
    "right_s1",
    "right_e0",
    "right_e1",
    "right_w0",
    "right_w1",
    "right_w2",
)
#: Upper bound on joints in one state (the robot's own count is checked by the service).
MAX_JOINTS = 64
#: Upper bound on one joint name's length (Baxter's longest is 26 characters).
MAX_JOINT_NAME_LENGTH = 64
#: Bounds on camera values: intrinsics in pixels, position in metres from the robot base.
MAX_INTRINSIC = 1e6
MAX_CAMERA_DISTANCE = 100.0

ImageEncoding = Literal["png", "jpeg", "png16_mm", "npy_f32_m"]
DepthEncoding = Literal["png16_mm", "npy_f32_m"]
PlannerName = Literal["rrt", "rrtstar", "rrtconnect"]
SamplerName = Literal["learned", "uniform"]

Vec3 = Annotated[list[Annotated[float, Field(ge=-MAX_CAMERA_DISTANCE, le=MAX_CAMERA_DISTANCE)]],
                 Field(min_length=3, max_length=3)]
Quat = Annotated[list[Annotated[float, Field(ge=-2.0, le=2.0)]], Field(min_length=4, max_length=4)]
Mat3 = Annotated[list[Annotated[float, Field(ge=-MAX_INTRINSIC, le=MAX_INTRINSIC)]], Field(min_length=9, max_length=9)]
JointName = Annotated[str, Field(min_length=1, max_length=MAX_JOINT_NAME_LENGTH)]
ScalingFactor = Annotated[float, Field(gt=0, le=1)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Response(BaseModel):
    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow", allow_inf_nan=False)


class MoveItErrorCode(IntEnum):
    """Outcome of a plan, with the values of ``moveit_msgs/MoveItErrorCodes``."""

    SUCCESS = 1
    PLANNING_FAILED = -1
    TIMED_OUT = -6
    START_STATE_IN_COLLISION = -10
    GOAL_IN_COLLISION = -12
    INVALID_ROBOT_STATE = -17
    START_STATE_INVALID = -26
    GOAL_STATE_INVALID = -27


# --------------------------------------------------------------------------- requests


class JointState(_Request):
    """Joint positions in radians; ``name`` omitted means ``DEFAULT_JOINT_NAMES`` order."""

    name: Annotated[list[JointName], Field(min_length=1, max_length=MAX_JOINTS)] | None = None
    position: Annotated[list[float], Field(min_length=1, max_length=MAX_JOINTS)]

    @model_validator(mode="after")
    def _names_match_positions(self) -> JointState:
        if self.name is not None:
            if len(self.name) != len(self.position):
                raise ValueError(
                    f"name has {len(self.name)} entries but position has {len(self.position)}"
                )
            if len(set(self.name)) != len(self.name):
                raise ValueError("name contains duplicate joint names")
        return self


class ImageData(_Request):
    """One image, base64-encoded (standard alphabet, padded).

    Encodings: ``png``/``jpeg`` (8-bit RGB), ``png16_mm`` (16-bit grey PNG,
    millimetres, 0 = no reading), ``npy_f32_m`` (``numpy.save`` of an (H, W)
    float32 array in metres, NaN or 0 = no reading).
    """

    encoding: ImageEncoding
    data: Annotated[str, Field(min_length=1)]

    @classmethod
    def from_bytes(cls, encoding: ImageEncoding, raw: bytes) -> ImageData:
        """Wrap raw file bytes (PNG, JPEG or .npy) as base64."""
        return cls(encoding=encoding, data=base64.b64encode(raw).decode("ascii"))

    def to_bytes(self) -> bytes:
        """The raw file bytes; raises ``ValueError`` on malformed base64."""
        try:
            return base64.b64decode(self.data, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"data is not valid base64: {exc}") from None


class Pose(_Request):
    """Position (metres, each within 100 m of the base) and orientation quaternion (x, y, z, w; unit
    norm within 1%) of a frame."""

    position: Vec3
    orientation: Quat

    @model_validator(mode="after")
    def _unit_quaternion(self) -> Pose:
        norm = math.sqrt(sum(v * v for v in self.orientation))
        if abs(norm - 1.0) > 1e-2:
            raise ValueError(
                f"orientation must be a unit quaternion (x, y, z, w); its norm is {norm:.4g}"
            )
        return self


class CameraInfo(_Request):
    """Pinhole camera: image size in pixels, intrinsics K (row-major 3x3, pixels),
    pose of the optical frame (z forward, x right, y down) in the robot base frame."""

    width: Annotated[int, Field(gt=0, le=4096)]
    height: Annotated[int, Field(gt=0, le=4096)]
    k: Mat3
    pose: Pose

    @model_validator(mode="after")
    def _valid_intrinsics(self) -> CameraInfo:
        fx, _, _, r1, fy, _, r20, r21, r22 = self.k
        if fx <= 0 or fy <= 0:
            raise ValueError("k: focal lengths k[0] (fx) and k[4] (fy) must be positive")
        if r1 != 0 or r20 != 0 or r21 != 0 or r22 != 1:
            raise ValueError("k must be [fx, s, cx, 0, fy, cy, 0, 0, 1]")
        return self


def _image_schema(encodings: tuple[str, ...], what: str) -> WithJsonSchema:
    """The JSON schema of ``ImageData`` narrowed to the encodings one image of a request may have."""
    return WithJsonSchema({
        "type": "object", "title": "ImageData", "description": what,
        "properties": {"encoding": {"enum": list(encodings), "type": "string"},
                       "data": {"type": "string", "minLength": 1, "contentEncoding": "base64"}},
        "required": ["encoding", "data"], "additionalProperties": False,
    })


class PlanRequest(_Request):
    """Body of ``POST /v1/plan``: one RGB-D frame plus start and goal states."""

    start_state: JointState
    goal_state: JointState
    rgb: Annotated[ImageData, _image_schema(("png", "jpeg"), "8-bit colour image, PNG or JPEG, base64")]
    depth: Annotated[ImageData, _image_schema(("png16_mm", "npy_f32_m"),
                                              "depth: 16-bit PNG in millimetres or numpy.save float32 metres, base64")]
    camera: CameraInfo | None = Field(
        None,
        description="the camera that took this frame; omitted: the service's installed camera "
        "(GANPLAN_CAMERA, shown by GET /v1/model), and 422 `no_camera` when it has none",
    )
    planner: PlannerName = "rrt"
    sampler: SamplerName = "learned"
    allowed_planning_time: Annotated[float, Field(gt=0, le=60)] = Field(
        0.5, description="seconds; above the service's cap (GET /v1/limits) is 422")
    max_velocity_scaling_factor: ScalingFactor = Field(
        0.5, description="fraction of each joint's velocity limit the timed trajectory may reach (MoveIt's name)")
    max_acceleration_scaling_factor: ScalingFactor = Field(
        0.5, description="fraction of each joint's acceleration limit the timed trajectory may reach (MoveIt's name)")
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] | None = None
    num_planning_attempts: Annotated[int, Field(ge=1, le=64)] = Field(
        1, description="plan this many times within allowed_planning_time and return the shortest path (MoveIt's "
        "name); attempts after the first run one after the other while time is left, so more attempts trade "
        "planning time for path length")
    simplify: bool = True
    time_parameterization: bool = True

    @model_validator(mode="after")
    def _image_encodings(self) -> PlanRequest:
        if self.rgb.encoding not in ("png", "jpeg"):
            raise ValueError(f"rgb.encoding must be 'png' or 'jpeg', not {self.rgb.encoding!r}")
        if self.depth.encoding not in ("png16_mm", "npy_f32_m"):
            raise ValueError(
                f"depth.encoding must be 'png16_mm' or 'npy_f32_m', not {self.depth.encoding!r}"
            )
        return self


# -------------------------------------------------------------------------- responses


class ErrorCode(_Response):
    """MoveIt-style outcome: ``{val, name}``."""

    val: int
    name: str

    @classmethod
    def from_enum(cls, code: MoveItErrorCode) -> ErrorCode:
        return cls(val=int(code), name=code.name)


class TrajectoryPoint(_Response):
    """One waypoint: positions (rad), velocities (rad/s), accelerations (rad/s^2), time from start (s).

    A time-parameterised path stops at every waypoint (velocities and accelerations 0): each segment
    is a rest-to-rest quintic that no joint follows faster than the scaled limits allow.
    """

    positions: list[float]
    velocities: list[float] | None = None
    accelerations: list[float] | None = None
    time_from_start: float | None = None


class JointTrajectory(_Response):
    joint_names: list[str]
    points: list[TrajectoryPoint]


class SamplerStats(_Open):
    """What the sampler did (Algorithm 1): exemplars, sigma levels, fallback."""

    sampler: str
    proposals: int = 0
    exemplars: int = 0
    levels: int = 0
    level_reached: int = 0
    fell_back: bool = False
    samples_per_level: list[int] = Field(default_factory=list)
    valid_per_level: list[int] = Field(default_factory=list)
    learned_samples: int = 0
    uniform_samples: int = 0
    goal_samples: int = 0
    # Learned RRT-Connect: exemplars joined to the start / goal trees before the search, and whether
    # that chain alone was the path.
    chain_nodes: int = 0
    chain_complete: bool = False
    # The generator's exemplars (unique rows, right-arm radians in the trajectory's joint order), so a
    # caller can judge them; None for the uniform sampler.
    exemplar_states: list[list[float]] | None = None
    # The exemplars the sampler used: the generator's, each row in collision in the perceived scene moved to
    # the nearest valid of a few draws around it (rows with none near them stay); counts of both.
    sampled_exemplar_states: list[list[float]] | None = None
    exemplars_invalid: int = 0
    exemplars_repaired: int = 0
    # Radians: a start in contact with perceived voxels was left by a certified step this long (the path's first
    # segment); None when the start was free.
    start_escape: float | None = None


class PlanResponse(_Response):
    """Body of a 200 answer to ``POST /v1/plan``.

    ``timings`` keys (seconds): decode, perception, encoding, inference,
    collision_setup (the checker's structures for this scene), planning, total. Encoding and inference may
    run beside perception (the service's overlap), so the stages can add up to more than ``total``.
    ``path_length`` is in radians (sum of joint-space segment norms).
    """

    error_code: ErrorCode
    trajectory: JointTrajectory | None = None
    planning_time: Annotated[float, Field(ge=0)] = 0.0
    path_length: float | None = None
    stats: SamplerStats | None = None
    model: str | None = None
    request_id: str | None = None
    timings: dict[str, float] = Field(default_factory=dict)


class ModelCard(_Open):
    """Body of ``GET /v1/model``: what the served generator was trained for.

    ``camera`` is the *training* camera (what the generator's images were rendered
    with); the camera a request without ``camera`` is perceived from is
    ``installed_camera`` (the service's ``GANPLAN_CAMERA``; None = none installed,
    such requests are answered 422), ``installed_camera_source`` says where it came from.
    """

    model_config = ConfigDict(extra="allow", allow_inf_nan=False, protected_namespaces=())

    name: str
    version: str
    created: str | None = None
    joint_names: list[str]
    joint_limits: list[Annotated[list[float], Field(min_length=2, max_length=2)]]
    k: int
    input_shape: list[int]
    diffusion_t: int | float | None = None
    beta_hat_t: float | None = None
    camera: dict[str, Any] | None = None
    depth_range: list[float] | None = None
    dataset: dict[str, Any] = Field(default_factory=dict)
    hyperparameters: dict[str, Any] = Field(default_factory=dict)
    metrics: dict[str, Any] = Field(default_factory=dict)
    installed_camera: dict[str, Any] | None = Field(
        None, description="the camera requests without `camera` are perceived from (GANPLAN_CAMERA); "
        "null: none installed, such requests are answered 422")
    installed_camera_source: str | None = Field(
        None, description="where the installed camera came from, e.g. 'GANPLAN_CAMERA file /etc/ganplan/camera.json'")
    #: Every joint a JointState may name (the right arm's 7 are required).
    movable_joints: list[str] | None = None
    #: What an absent joint is taken to be; None for a gripper = the envelope of every opening.
    default_joint_state: dict[str, float | None] | None = None


class Problem(_Open):
    """RFC 9457 problem details (``application/problem+json``) for 4xx/5xx answers."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    #: The stable snake_case reason (e.g. ``no_camera``, ``overloaded``); ``type`` is ``urn:ganplan:problem:<code>``.
    code: str | None = None
    errors: list[dict[str, Any]] | None = None
    request_id: str | None = None


class Limits(_Open):
    """Body of ``GET /v1/limits``: what this service accepts and how much it runs at once."""

    max_planning_time: float = Field(description="cap on allowed_planning_time, seconds")
    request_timeout: float = Field(description="hard wall-clock cap per plan request, queueing included, seconds")
    body_timeout: float = Field(description="seconds a request body may take to arrive (408 after)")
    max_body_bytes: int = Field(description="request body cap, bytes (413 above)")
    max_image_pixels: int = Field(description="pixel cap per image (422 image_too_large above)")
    min_image_side: int = Field(description="smallest image width or height, pixels")
    max_camera_side: int = Field(description="largest camera width or height, pixels")
    installed_camera_size: list[int] | None = Field(
        None, description="[width, height] frames without `camera` must have; null: no installed camera")
    max_joints: int = MAX_JOINTS
    max_joint_name_length: int = MAX_JOINT_NAME_LENGTH
    workers: int = Field(description="planning worker processes (plans run at once)")
    queue_size: int = Field(description="admitted requests that may wait for a worker")
    capacity: int = Field(description="workers + queue_size; one more request is answered 503 with Retry-After")
    planners: list[str] = Field(default_factory=lambda: ["rrt", "rrtstar", "rrtconnect"])
    samplers: list[str] = Field(default_factory=lambda: ["learned", "uniform"])


class Health(_Open):
    """Body of ``GET /healthz`` and ``GET /readyz``."""

    status: str

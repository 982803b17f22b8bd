"""GANPlan client: ``Client``/``AsyncClient`` for the motion-planning service, and the
wire models (``ganplan_client.models``, the single source of the HTTP schema)."""

from ._client import AsyncClient, Client, PlanResult
from ._encoding import build_plan_request, encode_depth, encode_rgb
from ._exceptions import (
    APIError,
    BadRequest,
    GanplanError,
    ServerError,
    ServiceUnavailable,
    TransportError,
    Unauthorized,
)
from ._version import __version__
from .models import (
    DEFAULT_JOINT_NAMES,
    MAX_JOINT_NAME_LENGTH,
    MAX_JOINTS,
    CameraInfo,
    DepthEncoding,
    ErrorCode,
    Health,
    ImageData,
    ImageEncoding,
    JointState,
    JointTrajectory,
    Limits,
    ModelCard,
    MoveItErrorCode,
    PlannerName,
    PlanRequest,
    PlanResponse,
    Pose,
    Problem,
    SamplerName,
    SamplerStats,
    TrajectoryPoint,
)

__all__ = [
    "__version__",
    # clients
    "AsyncClient",
    "Client",
    "PlanResult",
    "build_plan_request",
    "encode_depth",
    "encode_rgb",
    # errors
    "APIError",
    "BadRequest",
    "GanplanError",
    "ServerError",
    "ServiceUnavailable",
    "TransportError",
    "Unauthorized",
    # wire models
    "DEFAULT_JOINT_NAMES",
    "MAX_JOINT_NAME_LENGTH",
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

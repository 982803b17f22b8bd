"""Arrays -> wire: RGB and depth images as ``ImageData``, joint vectors as ``JointState``, whole ``PlanRequest``s.

No HTTP here; ``Client.plan`` and ``AsyncClient.plan`` send what ``build_plan_request`` builds.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from PIL import Image

from .models import DEFAULT_JOINT_NAMES, CameraInfo, ImageData, JointState, PlannerName, PlanRequest, SamplerName

__all__ = ["build_plan_request", "encode_depth", "encode_rgb"]


def encode_rgb(rgb: np.ndarray) -> ImageData:
    """(H, W, 3) uint8 RGB image -> ``ImageData`` with a PNG. Raises ValueError otherwise."""
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"rgb must be a numpy array, not {type(rgb).__name__}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"rgb must have shape (H, W, 3), got {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", compress_level=1)
    return ImageData.from_bytes("png", buf.getvalue())


def encode_depth(depth: np.ndarray) -> ImageData:
    """(H, W) depth -> ``ImageData``.

    float32 metres -> ``npy_f32_m`` (``numpy.save`` bytes; NaN or 0 = no reading);
    uint16 millimetres -> ``png16_mm`` (16-bit grey PNG; 0 = no reading).
    Any other dtype or shape raises ValueError (nothing is converted for you).
    """
    if not isinstance(depth, np.ndarray):
        raise ValueError(f"depth must be a numpy array, not {type(depth).__name__}")
    if depth.ndim != 2 or depth.shape[0] == 0 or depth.shape[1] == 0:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    if depth.dtype == np.float32:
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(depth, dtype="<f4"), allow_pickle=False)
        return ImageData.from_bytes("npy_f32_m", buf.getvalue())
    if depth.dtype == np.uint16:
        buf = io.BytesIO()
        img = Image.fromarray(np.ascontiguousarray(depth, dtype="<u2"))  # mode I;16
        img.save(buf, format="PNG", compress_level=1)
        return ImageData.from_bytes("png16_mm", buf.getvalue())
    raise ValueError(
        f"depth must be float32 metres or uint16 millimetres, got {depth.dtype} "
        "(convert explicitly, e.g. depth.astype(np.float32))"
    )


def _joint_state(q: Sequence[float] | np.ndarray, what: str) -> JointState:
    arr = np.asarray(q, dtype=np.float64)
    n = len(DEFAULT_JOINT_NAMES)
    if arr.shape != (n,):
        raise ValueError(f"{what} must be {n} joint positions in radians, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr.tolist()}")
    return JointState(position=arr.tolist())


def build_plan_request(
    rgb: np.ndarray,
    depth: np.ndarray,
    start: Sequence[float] | np.ndarray,
    goal: Sequence[float] | np.ndarray,
    *,
    camera: CameraInfo | Mapping[str, Any] | None = None,
    planner: PlannerName = "rrt",
    sampler: SamplerName = "learned",
    time: float = 0.5,
    seed: int | None = None,
    max_velocity_scaling_factor: float = 0.5,
    max_acceleration_scaling_factor: float = 0.5,
    num_planning_attempts: int = 1,
) -> PlanRequest:
    """Build the ``PlanRequest`` that ``plan`` sends (see ``Client.plan`` for the arguments)."""
    if camera is not None and not isinstance(camera, CameraInfo):
        camera = CameraInfo.model_validate(camera)
    return PlanRequest(
        start_state=_joint_state(start, "start"),
        goal_state=_joint_state(goal, "goal"),
        rgb=encode_rgb(rgb),
        depth=encode_depth(depth),
        camera=camera,
        planner=planner,
        sampler=sampler,
        allowed_planning_time=time,
        seed=seed,
        max_velocity_scaling_factor=max_velocity_scaling_factor,
        max_acceleration_scaling_factor=max_acceleration_scaling_factor,
        num_planning_attempts=num_planning_attempts,
    )

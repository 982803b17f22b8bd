"""Pinhole camera model (RealSense D435-like) and the training camera's pose.

The pose is the optical frame (z forward, x right, y down) in Baxter's base
frame, as on the wire. The default camera stands in front of the robot, looking
back at its right arm's workspace, so a person between them is seen from the
front and their back (towards the arm) is hidden: the hard case for safety.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class CameraError(ValueError):
    """Camera intrinsics or pose are malformed."""


class NoCameraError(CameraError):
    """A frame came without a camera and there is no installed camera (GANPLAN_CAMERA) to use instead."""


class CameraSizeMismatch(CameraError):
    """The images are not the size the camera (intrinsics K) was given for."""


#: The setting (environment variable) that holds the installed camera.
CAMERA_SETTING = "GANPLAN_CAMERA"

NO_CAMERA = (
    "the request has no camera and this service has no installed camera (GANPLAN_CAMERA is not set): "
    "send `camera` (width, height, k, pose of the optical frame in the robot base frame) with the request, "
    "or configure the calibrated camera on the service with GANPLAN_CAMERA (a JSON file or inline JSON "
    "with the same fields) and restart it"
)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """4x4 pose of an optical frame at ``eye`` whose z axis points at ``target``."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation. Raises CameraError if not ~unit."""
    x, y, z, w = np.asarray(q_xyzw, float)
    n = x * x + y * y + z * z + w * w
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise CameraError("camera orientation must be a unit quaternion (x, y, z, w)")
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (x, y, z, w)."""
    r = np.asarray(r, float)
    t = np.trace(r)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k]) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: image size, intrinsics K (3x3) and optical-frame pose in the base frame."""

    width: int
    height: int
    k: np.ndarray = field(repr=False)
    pose: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        k = np.asarray(self.k, float).reshape(3, 3)
        pose = np.asarray(self.pose, float).reshape(4, 4)
        if not (0 < self.width <= 4096 and 0 < self.height <= 4096):
            raise CameraError(f"camera size {self.width}x{self.height} out of range")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(pose))):
            raise CameraError("camera intrinsics and pose must be finite")
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            raise CameraError("focal lengths fx, fy must be positive")
        r = pose[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
            raise CameraError("camera pose rotation is not orthonormal")
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "pose", pose)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        return (
            float(np.degrees(2 * np.arctan(self.width / (2 * self.k[0, 0])))),
            float(np.degrees(2 * np.arctan(self.height / (2 * self.k[1, 1])))),
        )

    def ray_directions(self) -> np.ndarray:
        """Unit rays through pixel centres in the camera frame: (H, W, 3)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        x = (u - self.k[0, 2]) / self.k[0, 0]
        y = (v - self.k[1, 2]) / self.k[1, 1]
        d = np.stack([x, y, np.ones_like(x)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "k": self.k.reshape(-1).tolist(),
            "pose": {
                "position": self.pose[:3, 3].tolist(),
                "orientation": matrix_to_quat(self.pose[:3, :3]).tolist(),
            },
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        pose = np.eye(4)
        pose[:3, :3] = quat_to_matrix(np.asarray(d["pose"]["orientation"], float))
        pose[:3, 3] = np.asarray(d["pose"]["position"], float)
        return cls(int(d["width"]), int(d["height"]), np.asarray(d["k"], float).reshape(3, 3), pose)


def load_camera_setting(value: str | os.PathLike[str] | dict) -> tuple[dict, str]:
    """The installed camera from its setting -> (camera as on the wire, where it came from).

    ``value``: inline JSON (a string starting with ``{``), else the path of a JSON file,
    or an already-parsed dict, with the fields of the wire's ``camera``
    (``width``, ``height``, ``k`` 9 row-major, ``pose {position, orientation}``).
    Validated exactly as a request's camera (the wire model, then :class:`Camera`).
    Raises :class:`CameraError` with a one-line message that names the problem.
    """
    import json
    import os
    from pathlib import Path

    if isinstance(value, dict):
        data, source = value, "inline JSON"
    else:
        text = os.fspath(value).strip()
        if not text:
            raise CameraError("is empty (give a camera JSON file or inline JSON)")
        if text.startswith(("{", "[")):
            source = "inline JSON"
            try:
                data = json.loads(text)
            except ValueError as exc:
                raise CameraError(f"inline JSON is not valid JSON: {exc}") from None
        else:
            path = Path(text).expanduser().absolute()
            source = f"file {path}"
            try:
                raw = path.read_text(encoding="utf-8")
            except FileNotFoundError:
                raise CameraError(f"no such file {path} (give a camera JSON file or inline JSON "
                                  "with width, height, k, pose)") from None
            except (OSError, UnicodeDecodeError) as exc:
                raise CameraError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
            try:
                data = json.loads(raw)
            except ValueError as exc:
                raise CameraError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CameraError(f"{source} must be a JSON object with width, height, k, pose; got {type(data).__name__}")
    from ganplan_client.models import CameraInfo
    from pydantic import ValidationError

    try:
        info = CameraInfo.model_validate(data)
    except ValidationError as exc:
        parts = []
        for err in exc.errors(include_url=False, include_input=False):
            loc = ".".join(str(p) for p in err.get("loc", ()))
            cause = (err.get("ctx") or {}).get("error")
            msg = str(cause) if err.get("type") == "value_error" and cause is not None else str(err["msg"])
            parts.append(f"{loc}: {msg}" if loc else msg)
        raise CameraError(f"{source}: " + "; ".join(parts)) from None
    wire = info.model_dump()
    try:
        Camera.from_dict(wire)
    except CameraError as exc:
        raise CameraError(f"{source}: {exc}") from None
    return wire, source


def realsense_d435(width: int = 640, height: int = 480, pose: np.ndarray | None = None) -> Camera:
    """A D435-like camera (~69 x 42 deg field of view at 640x480)."""
    fx = width / (2 * np.tan(np.radians(69.0) / 2))
    fy = height / (2 * np.tan(np.radians(42.0) / 2))
    k = np.array([[fx, 0, width / 2], [0, fy, height / 2], [0, 0, 1.0]])
    if pose is None:
        # 3.6 m in front of the right arm, 1.35 m up: the whole person (1.5-1.95 m),
        # the raised arm and the robot's head fit the 42 deg vertical field of view.
        pose = look_at(np.array([3.5, -0.7, 1.35]), np.array([0.6, -0.5, 0.15]))
    return Camera(width, height, k, pose)


DEFAULT_CAMERA = realsense_d435()
# Depth range used to normalise channel 3 of the RGB-D+ image (metres).
DEFAULT_DEPTH_RANGE = (0.3, 6.0)

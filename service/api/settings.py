"""Service settings: environment variables ``GANPLAN_*`` (or arguments), read at start-up.

Nothing here runs at import: ``Settings()`` is built by ``create_app`` or by
``ganplan serve``. Every field is also a ``ganplan serve`` option.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

LogLevel = Literal["critical", "error", "warning", "info", "debug"]


def default_workers() -> int:
    """One planning worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class InstalledCamera(BaseModel):
    """The deployment's calibrated camera (``GANPLAN_CAMERA``): the wire's ``camera`` and where it came from."""

    model_config = ConfigDict(frozen=True)

    camera: dict[str, Any]  # validated as a request's camera: width, height, k (9), pose
    source: str  # "file /path/camera.json" or "inline JSON"

    def describe(self) -> str:
        return f"GANPLAN_CAMERA {self.source}"


class Settings(BaseSettings):
    """GANPlan HTTP service configuration (env prefix ``GANPLAN_``, case-insensitive)."""

    model_config = SettingsConfigDict(env_prefix="GANPLAN_", extra="ignore", case_sensitive=False)

    host: str = Field("127.0.0.1", description="interface to listen on (0.0.0.0 = all)")
    port: Annotated[int, Field(ge=1, le=65535)] = Field(8000, description="TCP port")
    workers: Annotated[int, Field(ge=1, le=256)] = Field(
        default_factory=default_workers, description="planning worker processes (default: one per core)"
    )
    queue_size: Annotated[int, Field(ge=0, le=10_000)] | None = Field(
        None, description="requests that may wait for a worker before 503 (default: 2 x workers)"
    )
    model_path: Path | None = Field(None, description="ONNX generator (default: the shipped service/models model)")
    ort_threads: Annotated[int, Field(ge=0, le=64)] = Field(1, description="ONNX Runtime threads per worker")
    max_body_bytes: Annotated[int, Field(ge=1024)] = Field(20 * 1024 * 1024, description="request body cap (bytes)")
    max_image_pixels: Annotated[int, Field(ge=1)] = Field(1920 * 1200, description="pixel cap per image")
    max_planning_time: Annotated[float, Field(gt=0, le=60)] = Field(
        10.0, description="cap on allowed_planning_time (seconds)"
    )
    request_timeout: Annotated[float, Field(gt=0, le=3600)] | None = Field(
        None, description="hard wall-clock cap per plan request, queueing included (default: max_planning_time + 5 s)"
    )
    body_timeout: Annotated[float, Field(gt=0, le=600)] = Field(
        10.0, description="seconds a request body may take to arrive, from the end of its headers (408 after); "
        "a plan request takes a planning slot only once its body is in"
    )
    worker_start_timeout: Annotated[float, Field(gt=0)] = Field(
        300.0, description="seconds a worker may take to load and warm its pipeline"
    )
    token: SecretStr | None = Field(None, description="bearer token required on /v1/* (unset = no auth)")
    camera: Annotated[InstalledCamera | None, NoDecode] = Field(
        None,
        description="the installed (calibrated) camera: a JSON file or inline JSON with the wire's camera fields "
        "(width, height, k, pose); used for requests without `camera` (unset: such requests are answered 422)",
    )
    border_reach: Annotated[float, Field(ge=0, le=2)] = Field(
        0.9, description="perception rule 6c: out-of-view space within this many metres of an obstacle the image's "
        "edge cuts is occupied (a person's arm leaving the image); 0 turns the rule off, for a camera that sees "
        "the whole workspace the arm moves in (where the arm leaves the view, the rule costs success)"
    )
    escape_start: bool = Field(
        True, description="a start that touches perceived voxels (a table's noise band under the gripper), never "
        "the robot's own bodies, is left by a short certified step through what the robot fills there instead "
        "of answered START_STATE_IN_COLLISION; false refuses such starts"
    )
    overlap: bool = Field(
        True, description="each worker runs the generator and perception's trim of the seen voxels on a second "
        "thread while perception works out the hidden space (~10 ms less before planning when a core is free; "
        "the same answers); false keeps a worker to one thread, for a machine whose every core has a worker "
        "under sustained load"
    )
    check_threads: Annotated[int, Field(ge=0, le=8)] = Field(
        0, description="threads the collision tests of one plan may share (0: one per core, at most 8); the pool "
        "splits them among the plans running at the time (two plans on two cores: one each), so a lone request "
        "checks its states on every core and a busy service never runs more threads than cores"
    )
    log_level: LogLevel = Field("info", description="log level")

    @field_validator("queue_size", "model_path", "request_timeout", "token", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: Any) -> Any:
        if isinstance(value, str) and value.strip() == "":
            return None
        return value

    @field_validator("camera", mode="before")
    @classmethod
    def _load_camera(cls, value: Any) -> Any:
        """A path or inline JSON -> the validated camera; a bad one stops start-up with its reason."""
        if value is None or isinstance(value, InstalledCamera):
            return value
        if isinstance(value, dict) and set(value) == {"camera", "source"}:  # model_dump() of an InstalledCamera
            return value
        if isinstance(value, (str, os.PathLike)) and os.fspath(value).strip() == "":
            return None
        from service.camera import CameraError, load_camera_setting

        try:
            camera, source = load_camera_setting(value)
        except CameraError as exc:
            raise ValueError(str(exc)) from None
        return InstalledCamera(camera=camera, source=source)

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_level(cls, value: Any) -> Any:
        return value.strip().lower() if isinstance(value, str) else value

    @model_validator(mode="after")
    def _derived_defaults(self) -> Settings:
        if self.queue_size is None:
            self.queue_size = 2 * self.workers
        if self.request_timeout is None:
            self.request_timeout = self.max_planning_time + 5.0
        if self.check_threads == 0:
            self.check_threads = min(default_workers(), 8)
        return self

    # ------------------------------------------------------------------ helpers

    @property
    def capacity(self) -> int:
        """Requests admitted at once (running + waiting); one more gets 503."""
        return self.workers + int(self.queue_size or 0)

    @property
    def token_value(self) -> str | None:
        return self.token.get_secret_value() if self.token is not None else None

    def resolved_model_path(self) -> Path:
        """The model file to serve: ``model_path`` or the shipped ``service/models/ganplan.onnx``."""
        if self.model_path is not None:
            return Path(self.model_path).expanduser().resolve()
        return shipped_model_path()


def shipped_model_path() -> Path:
    """The generator that ships with the package: ``service/models/ganplan.onnx``."""
    return Path(__file__).resolve().parents[1] / "models" / "ganplan.onnx"

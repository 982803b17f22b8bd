"""HTTP clients for the GANPlan service: ``Client`` (blocking) and ``AsyncClient`` (async).

Both have the same surface, modelled on httpx: ``plan``, ``plan_request``, ``model``,
``limits``, ``health``, ``ready``, context managers and ``close``/``aclose``. ``plan`` and
``plan_request`` take ``request_id`` (sent as ``X-Request-ID``, echoed in the answer, the
service's logs and every error; the service makes one when it is not given). Configuration comes
from arguments, else from the environment:

    GANPLAN_URL      base URL (default http://127.0.0.1:8000)
    GANPLAN_TOKEN    bearer token sent as ``Authorization: Bearer <token>`` (default none)
    GANPLAN_TIMEOUT  seconds per HTTP request (default 30)

A 503 (or 429) answer is retried up to ``max_retries`` times, waiting what its
Retry-After says (capped at ``max_retry_wait`` seconds), then ``ServiceUnavailable``
is raised. Connection failures are retried the same way (nothing reached the service).
"""

from __future__ import annotations

import email.utils
import math
import os
import re
import time as _time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import anyio
import httpx
import numpy as np
from pydantic import ValidationError

from ._encoding import build_plan_request
from ._version import __version__
from ._exceptions import (
    APIError,
    BadRequest,
    GanplanError,
    ServerError,
    ServiceUnavailable,
    TransportError,
    Unauthorized,
)
from .models import (
    DEFAULT_JOINT_NAMES,
    CameraInfo,
    Health,
    Limits,
    ModelCard,
    MoveItErrorCode,
    PlannerName,
    PlanRequest,
    PlanResponse,
    Problem,
    SamplerName,
    SamplerStats,
)

__all__ = ["AsyncClient", "Client", "PlanResult"]

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = 30.0
DEFAULT_MAX_RETRIES = 3
DEFAULT_MAX_RETRY_WAIT = 10.0
_RETRY_STATUSES = frozenset({429, 503})
_BAD_REQUEST_STATUSES = frozenset({400, 404, 408, 413, 415, 422})
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


def _request_id_headers(request_id: str | None) -> dict[str, str]:
    """``X-Request-ID`` for one call; the service accepts 1-128 of ``A-Z a-z 0-9 . _ : -``."""
    if request_id is None:
        return {}
    if not isinstance(request_id, str) or not _REQUEST_ID.match(request_id):
        raise ValueError("request_id must be 1-128 characters of A-Z a-z 0-9 . _ : - "
                         f"(got {str(request_id)[:40]!r})")
    return {"X-Request-ID": request_id}


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class PlanResult:
    """A plan's outcome, with the path as arrays.

    positions: (N, J) float64 radians (J = len(joint_names); (0, 7) without a path).
    times: (N,) float64 seconds from start, or None when not time-parameterised.
    planning_time, timings (seconds); path_length (radians). ``response`` is the raw model.
    """

    ok: bool
    error_code: MoveItErrorCode | int
    positions: np.ndarray
    joint_names: list[str]
    times: np.ndarray | None
    planning_time: float
    path_length: float | None
    stats: SamplerStats | None
    model: str | None
    timings: dict[str, float]
    request_id: str | None
    response: PlanResponse = field(repr=False)

    @classmethod
    def from_response(cls, response: PlanResponse) -> PlanResult:
        try:
            code: MoveItErrorCode | int = MoveItErrorCode(response.error_code.val)
        except ValueError:
            code = response.error_code.val
        traj = response.trajectory
        if traj is not None and traj.points:
            names = list(traj.joint_names)
            positions = np.array([p.positions for p in traj.points], dtype=np.float64)
            stamps = [p.time_from_start for p in traj.points]
            times = None if any(t is None for t in stamps) else np.array(stamps, dtype=np.float64)
        else:
            names = list(traj.joint_names) if traj is not None else list(DEFAULT_JOINT_NAMES)
            positions = np.zeros((0, len(names)), dtype=np.float64)
            times = None
        positions.setflags(write=False)
        if times is not None:
            times.setflags(write=False)
        return cls(
            ok=code == MoveItErrorCode.SUCCESS and len(positions) > 0,
            error_code=code,
            positions=positions,
            joint_names=names,
            times=times,
            planning_time=response.planning_time,
            path_length=response.path_length,
            stats=response.stats,
            model=response.model,
            timings=dict(response.timings),
            request_id=response.request_id,
            response=response,
        )


# ----------------------------------------------------------------------- shared core


def _parse_retry_after(value: str | None) -> float | None:
    """Retry-After as seconds: delta-seconds or an HTTP-date; None if absent or unparseable."""
    if not value:
        return None
    value = value.strip()
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        if when.tzinfo is None:
            when = when.replace(tzinfo=timezone.utc)
        seconds = (when - datetime.now(timezone.utc)).total_seconds()
    if not math.isfinite(seconds):
        return None
    return max(0.0, seconds)


def _problem(response: httpx.Response) -> Problem:
    """The RFC 9457 body of an error answer, or one made up from what came back."""
    body: Any = None
    try:
        body = response.json()
    except ValueError:
        pass
    if isinstance(body, dict):
        try:
            return Problem.model_validate(body)
        except ValidationError:
            detail = body.get("detail")
            errors = detail if isinstance(detail, list) else None
            return Problem(
                title=response.reason_phrase or "Error",
                status=response.status_code,
                detail=None if errors is not None else (str(detail) if detail else None),
                errors=[e if isinstance(e, dict) else {"msg": str(e)} for e in errors]
                if errors is not None
                else None,
            )
    text = response.text.strip()[:500] if response.content else None
    return Problem(title=response.reason_phrase or "Error", status=response.status_code, detail=text)


def _api_error(response: httpx.Response) -> APIError:
    status = response.status_code
    problem = _problem(response)
    rid = response.headers.get("x-request-id")
    if status in _RETRY_STATUSES:
        retry_after = _parse_retry_after(response.headers.get("retry-after"))
        return ServiceUnavailable(status, problem, request_id=rid, retry_after=retry_after)
    if status in (401, 403):
        return Unauthorized(status, problem, request_id=rid)
    if status in _BAD_REQUEST_STATUSES or 400 <= status < 500:
        return BadRequest(status, problem, request_id=rid)
    if status >= 500:
        return ServerError(status, problem, request_id=rid)
    return APIError(status, problem, request_id=rid)


def _env_timeout() -> float:
    raw = os.environ.get("GANPLAN_TIMEOUT")
    if raw is None or raw.strip() == "":
        return DEFAULT_TIMEOUT
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"GANPLAN_TIMEOUT must be seconds (a number), got {raw!r}") from None
    return value


class _Retry:
    """The retry policy of one call, the same for ``Client`` and ``AsyncClient`` (they only do the I/O).

    After each attempt the client asks what to do: ``after_response`` returns the seconds to wait
    before the next attempt (a 503/429 answer with retries left), or None when the answer is final
    (then raises the typed ``APIError`` for a status >= 400); ``after_error`` returns the seconds to
    wait after a connection failure with retries left (nothing reached the service), else raises
    ``TransportError``. Waits: the answer's Retry-After, else 0.25 s doubling per attempt; capped at
    ``max_wait``.
    """

    def __init__(self, base_url: str, method: str, path: str, retries: int, max_wait: float) -> None:
        self.base_url, self.method, self.path = base_url, method, path
        self.retries, self.max_wait = retries, max_wait
        self.attempt = 0

    def after_response(self, response: httpx.Response) -> float | None:
        if response.status_code in _RETRY_STATUSES and self.attempt < self.retries:
            return self._next(_parse_retry_after(response.headers.get("retry-after")))
        if response.status_code >= 400:
            raise _api_error(response)
        return None

    def after_error(self, exc: httpx.HTTPError) -> float:
        if not isinstance(exc, httpx.ConnectError):
            raise TransportError(f"{self.method} {self.path} failed: {exc}") from exc
        if self.attempt >= self.retries:
            raise TransportError(f"cannot reach {self.base_url}: {exc}") from exc
        return self._next(None)

    def _next(self, retry_after: float | None) -> float:
        wait = 0.25 * (2**self.attempt) if retry_after is None else retry_after
        self.attempt += 1
        return min(wait, self.max_wait)


class _BaseClient:
    """Configuration, request building and answer parsing shared by both clients."""

    def __init__(
        self,
        base_url: str | None,
        token: str | None,
        timeout: float | None,
        max_retries: int,
        max_retry_wait: float,
    ) -> None:
        self.base_url = (base_url or os.environ.get("GANPLAN_URL") or DEFAULT_URL).rstrip("/")
        self.token = token if token is not None else (os.environ.get("GANPLAN_TOKEN") or None)
        self.timeout = float(timeout) if timeout is not None else _env_timeout()
        if not (self.timeout > 0 and math.isfinite(self.timeout)):
            raise ValueError(f"timeout must be a positive number of seconds, got {self.timeout}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if not max_retry_wait >= 0:
            raise ValueError(f"max_retry_wait must be >= 0, got {max_retry_wait}")
        self.max_retries = int(max_retries)
        self.max_retry_wait = float(max_retry_wait)

    def _headers(self) -> dict[str, str]:
        headers = {"User-Agent": f"ganplan-client/{__version__}", "Accept": "application/json"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        return headers

    def _retry(self, method: str, path: str, retry: bool) -> _Retry:
        """The retry policy of one call (``retry=False``: a single attempt)."""
        return _Retry(self.base_url, method, path, self.max_retries if retry else 0, self.max_retry_wait)

    @staticmethod
    def _parse(response: httpx.Response, model: type[Any]) -> Any:
        try:
            return model.model_validate_json(response.content)
        except ValidationError as exc:
            raise GanplanError(
                f"malformed {model.__name__} from {response.request.url}: {exc}"
            ) from exc

    def __repr__(self) -> str:
        auth = ", token=***" if self.token else ""
        return f"{type(self).__name__}(base_url={self.base_url!r}{auth})"


_PLAN_DOC = """Plan a path from ``start`` to ``goal`` in the scene seen by one RGB-D frame.

        rgb: (H, W, 3) uint8 RGB, sent as PNG.
        depth: (H, W) float32 metres (sent as npy_f32_m) or uint16 millimetres (png16_mm);
            NaN/0 = no reading. Sizes are checked by the service, never resized here.
        start, goal: 7 joint positions in radians (order right_s0 .. right_w2).
        camera: ``CameraInfo`` or dict (width, height, k row-major 3x3, pose of the optical
            frame in the robot base frame); None = the service's installed camera
            (``model().installed_camera``), and ``BadRequest`` (422 ``no_camera``) from a
            service without one.
        planner: "rrt" | "rrtstar" | "rrtconnect"; sampler: "learned" | "uniform".
        time: allowed planning time in seconds (0 < time <= 60, and at most the service's cap,
            ``limits().max_planning_time``); seed: 0 .. 2**32-1 or None.
        max_velocity_scaling_factor, max_acceleration_scaling_factor: (0, 1], MoveIt's names:
            the fraction of each joint's velocity / acceleration limit the timed path may use.
        num_planning_attempts: 1-64 (MoveIt's name): plan that many times within ``time`` and get the
            shortest path; later attempts run while time is left (more time spent, shorter paths).
        request_id: sent as ``X-Request-ID`` (1-128 of A-Z a-z 0-9 . _ : -); None: the service makes one.

        Returns a ``PlanResult`` (``.ok`` False with an ``error_code`` when no path was
        found). Raises ValueError for bad arguments, ``BadRequest`` when the service
        refuses the request, ``Unauthorized``, ``ServiceUnavailable`` after the retries,
        ``ServerError``, ``TransportError``.
        """


# --------------------------------------------------------------------------- clients


class Client(_BaseClient):
    """Blocking client. Use as a context manager or call ``close()``."""

    def __init__(
        self,
        base_url: str | None = None,
        *,
        token: str | None = None,
        timeout: float | None = None,
        max_retries: int = DEFAULT_MAX_RETRIES,
        max_retry_wait: float = DEFAULT_MAX_RETRY_WAIT,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, token, timeout, max_retries, max_retry_wait)
        self._http = httpx.Client(
            base_url=self.base_url,
            headers=self._headers(),
            timeout=self.timeout,
            transport=transport,
        )

    def _sleep(self, seconds: float) -> None:
        _time.sleep(seconds)

    def _send(self, method: str, path: str, *, retry: bool = True, **kwargs: Any) -> httpx.Response:
        policy = self._retry(method, path, retry)
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                wait = policy.after_error(exc)
            else:
                wait = policy.after_response(response)
                if wait is None:
                    return response
            self._sleep(wait)

    def plan(
        self,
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
        request_id: str | None = None,
    ) -> PlanResult:
        request = build_plan_request(
            rgb, depth, start, goal, camera=camera, planner=planner, sampler=sampler,
            time=time, seed=seed, max_velocity_scaling_factor=max_velocity_scaling_factor,
            max_acceleration_scaling_factor=max_acceleration_scaling_factor,
            num_planning_attempts=num_planning_attempts,
        )
        return self.plan_request(request, request_id=request_id)

    plan.__doc__ = _PLAN_DOC

    def plan_request(self, request: PlanRequest, *, request_id: str | None = None) -> PlanResult:
        """Send a prebuilt ``PlanRequest`` (e.g. with joint names or simplify=False)."""
        response = self._send(
            "POST", "/v1/plan", content=request.model_dump_json(exclude_none=True),
            headers={"Content-Type": "application/json", **_request_id_headers(request_id)},
        )
        return PlanResult.from_response(self._parse(response, PlanResponse))

    def model(self) -> ModelCard:
        """The served generator's model card (``GET /v1/model``)."""
        return self._parse(self._send("GET", "/v1/model"), ModelCard)

    def limits(self) -> Limits:
        """The service's limits (``GET /v1/limits``): planning-time cap, body cap, image sizes, capacity."""
        return self._parse(self._send("GET", "/v1/limits"), Limits)

    def health(self) -> Health:
        """``GET /healthz``: the process is alive. Raises on an error answer or no answer."""
        return self._parse(self._send("GET", "/healthz", retry=False), Health)

    def ready(self) -> bool:
        """``GET /readyz``: True when the model is loaded and warmed; False otherwise or unreachable."""
        try:
            self._send("GET", "/readyz", retry=False)
        except (APIError, TransportError):
            return False
        return True

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncClient(_BaseClient):
    """Async client with the same surface as ``Client`` (``await``; ``aclose()``)."""

    def __init__(
        self,
        base_url: str | None = None,
        *,
        token: str | None = None,
        timeout: float | None = None,
        max_retries: int = DEFAULT_MAX_RETRIES,
        max_retry_wait: float = DEFAULT_MAX_RETRY_WAIT,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        super().__init__(base_url, token, timeout, max_retries, max_retry_wait)
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            headers=self._headers(),
            timeout=self.timeout,
            transport=transport,
        )

    async def _sleep(self, seconds: float) -> None:
        await anyio.sleep(seconds)

    async def _send(self, method: str, path: str, *, retry: bool = True, **kwargs: Any) -> httpx.Response:
        policy = self._retry(method, path, retry)
        while True:
            try:
                response = await self._http.request(method, path, **kwargs)
            except httpx.HTTPError as exc:
                wait = policy.after_error(exc)
            else:
                wait = policy.after_response(response)
                if wait is None:
                    return response
            await self._sleep(wait)

    async def plan(
        self,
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
        request_id: str | None = None,
    ) -> PlanResult:
        request = build_plan_request(
            rgb, depth, start, goal, camera=camera, planner=planner, sampler=sampler,
            time=time, seed=seed, max_velocity_scaling_factor=max_velocity_scaling_factor,
            max_acceleration_scaling_factor=max_acceleration_scaling_factor,
            num_planning_attempts=num_planning_attempts,
        )
        return await self.plan_request(request, request_id=request_id)

    plan.__doc__ = _PLAN_DOC

    async def plan_request(self, request: PlanRequest, *, request_id: str | None = None) -> PlanResult:
        """Send a prebuilt ``PlanRequest`` (e.g. with joint names or simplify=False)."""
        response = await self._send(
            "POST", "/v1/plan", content=request.model_dump_json(exclude_none=True),
            headers={"Content-Type": "application/json", **_request_id_headers(request_id)},
        )
        return PlanResult.from_response(self._parse(response, PlanResponse))

    async def model(self) -> ModelCard:
        """The served generator's model card (``GET /v1/model``)."""
        return self._parse(await self._send("GET", "/v1/model"), ModelCard)

    async def limits(self) -> Limits:
        """The service's limits (``GET /v1/limits``): planning-time cap, body cap, image sizes, capacity."""
        return self._parse(await self._send("GET", "/v1/limits"), Limits)

    async def health(self) -> Health:
        """``GET /healthz``: the process is alive. Raises on an error answer or no answer."""
        return self._parse(await self._send("GET", "/healthz", retry=False), Health)

    async def ready(self) -> bool:
        """``GET /readyz``: True when the model is loaded and warmed; False otherwise or unreachable."""
        try:
            await self._send("GET", "/readyz", retry=False)
        except (APIError, TransportError):
            return False
        return True

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

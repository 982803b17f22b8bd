"""Exceptions -> RFC 9457 ``application/problem+json``: the one place that does it.

Body: ``{type, title, status, detail, code, request_id, errors?}``; ``type`` is
``urn:ganplan:problem:<code>`` and ``code`` the same stable snake_case reason.
``errors`` lists field errors as ``{loc, msg, type}`` (never the input).

Status rule: 400 = the body cannot be parsed (JSON, multipart); 422 = it
parses but a field is wrong (schema, NaN/inf, joints, base64, image bytes,
image sizes, pixel cap, no camera in the request and none installed); 401
token; 404/405 route; 408 the body did not arrive within the body deadline;
413 body cap; 415 content type; 503 overloaded / not ready / timed out while
queued (with Retry-After); 504 plan ran past the hard cap (its worker is
replaced); 500 a worker died or a bug (request id, no stack trace; details go
to the log).

Who is at fault is decided by exception type (:func:`caller_fault_types`), and
nothing the caller sent is echoed back beyond a short excerpt (:data:`MAX_ECHO`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Final, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_JSON: Final = "application/problem+json"

#: code -> (status, title). The table of every problem this service answers.
PROBLEMS: Final[dict[str, tuple[int, str]]] = {
    "bad_json": (400, "Malformed JSON body"),
    "bad_multipart": (400, "Malformed multipart body"),
    "bad_request": (400, "Bad request"),
    "unauthorized": (401, "Missing or invalid bearer token"),
    "not_found": (404, "Not found"),
    "method_not_allowed": (405, "Method not allowed"),
    "body_timeout": (408, "Request body not received in time"),
    "body_too_large": (413, "Request body too large"),
    "unsupported_media_type": (415, "Unsupported content type"),
    "validation_error": (422, "Request failed validation"),
    "bad_base64": (422, "Image data is not valid base64"),
    "bad_image": (422, "Image data cannot be decoded"),
    "bad_image_mode": (422, "Image has the wrong pixel format"),
    "bad_depth_format": (422, "Depth image has the wrong format"),
    "bad_encoding": (422, "Unknown image encoding"),
    "size_mismatch": (422, "Image sizes do not match"),
    "image_too_large": (422, "Image has too many pixels"),
    "invalid_robot_state": (422, "Invalid robot state"),
    "joint_out_of_limits": (422, "Joint position outside its limits"),
    "bad_frame": (422, "RGB-D frame cannot be used"),
    "bad_camera": (422, "Invalid camera"),
    "no_camera": (422, "No camera for this frame"),
    "invalid_value": (422, "Invalid value in the request"),
    "internal_error": (500, "Internal server error"),
    "worker_crashed": (500, "Planning worker died"),
    "overloaded": (503, "Service overloaded"),
    "not_ready": (503, "Service not ready"),
    "queue_timeout": (503, "Timed out waiting for a planning worker"),
    "plan_timeout": (504, "Planning exceeded the request time limit"),
}
_STATUS_CODES: Final = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 408: "body_timeout",
                        413: "body_too_large",
                        415: "unsupported_media_type", 422: "validation_error"}
_MAX_ERRORS: Final = 50
_MAX_DETAIL: Final = 1000


class ApiProblem(Exception):
    """An error answer. ``code`` is a key of :data:`PROBLEMS` (status and title come from it)."""

    def __init__(
        self,
        code: str,
        detail: str | None = None,
        *,
        errors: Sequence[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        if code not in PROBLEMS:
            raise KeyError(f"unknown problem code {code!r}")
        super().__init__(detail or PROBLEMS[code][1])
        self.code = code
        self.status, self.title = PROBLEMS[code]
        self.detail = detail
        self.errors = list(errors) if errors else None
        self.headers = dict(headers or {})


class BodyTooLarge(ApiProblem):
    def __init__(self, limit: int) -> None:
        super().__init__("body_too_large", f"request body exceeds {limit} bytes", headers={"Connection": "close"})


class BodyTimeout(ApiProblem):
    def __init__(self, seconds: float, received: int) -> None:
        super().__init__("body_timeout", f"the request body did not arrive within {seconds:g} s "
                         f"({received} bytes received)", headers={"Connection": "close"})


def request_id_of(scope_or_request: Any) -> str | None:
    scope = getattr(scope_or_request, "scope", scope_or_request)
    state = scope.get("state") if isinstance(scope, dict) else None
    return state.get("request_id") if isinstance(state, dict) else None


def _note(scope: dict, code: str) -> None:
    state = scope.setdefault("state", {})
    if isinstance(state, dict):
        state["problem_code"] = code


def problem_body(code: str, detail: str | None, request_id: str | None, errors: Sequence[dict] | None = None) -> dict:
    status, title = PROBLEMS[code]
    body: dict[str, Any] = {
        "type": f"urn:ganplan:problem:{code}",
        "title": title,
        "status": status,
        "detail": (detail or title)[:_MAX_DETAIL],
        "code": code,
        "request_id": request_id,
    }
    if errors:
        body["errors"] = list(errors)[:_MAX_ERRORS]
    return body


def problem_response(
    code: str,
    detail: str | None = None,
    *,
    request_id: str | None = None,
    errors: Sequence[dict] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = problem_body(code, detail, request_id, errors)
    hdrs = dict(headers or {})
    if request_id:
        hdrs.setdefault("X-Request-ID", request_id)
    return JSONResponse(body, status_code=body["status"], headers=hdrs, media_type=PROBLEM_JSON)


def _respond(request: Request, code: str, detail: str | None, errors=None, headers=None) -> JSONResponse:
    _note(request.scope, code)
    return problem_response(code, detail, request_id=request_id_of(request), errors=errors, headers=headers)


# ------------------------------------------------------------------ field errors


def field_errors(exc: ValidationError | RequestValidationError, prefix: Sequence[str | int] = ()) -> list[dict]:
    """Pydantic errors as ``{loc, msg, type}`` (no input, no context objects)."""
    if isinstance(exc, ValidationError):
        raw = exc.errors(include_url=False, include_input=False, include_context=False)
    else:
        raw = exc.errors()
    out = []
    for err in raw[:_MAX_ERRORS]:
        loc = [p if isinstance(p, int) else excerpt(p, 64) for p in (*prefix, *err.get("loc", ()))]
        out.append({"loc": loc, "msg": excerpt(err.get("msg", ""), 300), "type": str(err.get("type", ""))[:64]})
    return out


def validation_problem(exc: ValidationError | RequestValidationError, prefix: Sequence[str | int] = ("body",)) -> ApiProblem:
    errors = field_errors(exc, prefix if isinstance(exc, ValidationError) else ())
    parts = [f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors[:3]]
    more = f" (+{len(errors) - 3} more)" if len(errors) > 3 else ""
    detail = f"{len(errors)} invalid field(s): " + "; ".join(parts) + more
    return ApiProblem("validation_error", detail, errors=errors)


# ----------------------------------------------------- planning-worker failures


@dataclass(frozen=True)
class Failure:
    """A refused or failed plan as it crosses the worker boundary (plain, picklable)."""

    code: str
    detail: str
    loc: tuple[str | int, ...] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_problem(self) -> ApiProblem:
        errors = [{"loc": list(self.loc), "msg": self.detail, "type": self.code}] if self.loc else None
        return ApiProblem(self.code, self.detail, errors=errors)


_STATE_FIELD = re.compile(r"^\s*(start|goal)", re.IGNORECASE)
#: At most this many characters of anything the caller sent are echoed back (in ``detail``, ``loc``).
MAX_ECHO: Final = 200


def excerpt(text: object, limit: int = MAX_ECHO) -> str:
    """``text`` cut to ``limit`` characters (an ellipsis and the length say it was cut)."""
    s = str(text)
    if len(s) <= limit:
        return s
    return f"{s[:limit]}... ({len(s)} characters)"


def caller_fault_types() -> tuple[type[BaseException], ...]:
    """The exceptions that mean *the request* is wrong (4xx); everything else is the service's fault (500).

    Decided by type, never by where an exception was raised: a ``ValueError`` out of our own code
    that is not one of these (a model emitting NaN exemplars, a collision query on NaN states) is a
    bug and answers 500 with a request id.
    """
    from service.camera import CameraError  # NoCameraError, CameraSizeMismatch
    from service.codec import CodecError  # ImageTooLarge
    from service.perception import BadFrame
    from service.pipeline import PlanningTimeTooLong
    from service.robot import InvalidRobotState  # JointLimitError

    return (CodecError, InvalidRobotState, BadFrame, CameraError, PlanningTimeTooLong, ValidationError)


def classify_exception(exc: BaseException) -> Failure:
    """What a pipeline/codec exception means for the caller (runs in the worker).

    Caller faults (:func:`caller_fault_types`) -> a 4xx code with the reason (input excerpts cut to
    :data:`MAX_ECHO` characters). Anything else -> ``internal_error`` with a generic detail (the
    worker logs the traceback).
    """
    from service.camera import CameraError, CameraSizeMismatch, NoCameraError
    from service.codec import CodecError
    from service.perception import BadFrame
    from service.pipeline import PlanningTimeTooLong
    from service.robot import InvalidRobotState, JointLimitError

    if not isinstance(exc, caller_fault_types()):
        return Failure("internal_error", f"planning failed with an internal error ({type(exc).__name__})")
    msg = excerpt(exc, 2 * MAX_ECHO)
    if isinstance(exc, CodecError):
        return Failure(exc.code if exc.code in PROBLEMS else "bad_image", msg,
                       ("body", *excerpt(exc.field, 64).split(".")))
    if isinstance(exc, InvalidRobotState):
        m = _STATE_FIELD.match(str(exc))
        loc = ("body", f"{m.group(1).lower()}_state", "position") if m else ("body",)
        code = "joint_out_of_limits" if isinstance(exc, JointLimitError) else "invalid_robot_state"
        return Failure(code, msg, loc)
    if isinstance(exc, NoCameraError):
        return Failure("no_camera", str(exc)[:_MAX_DETAIL], ("body", "camera"))  # our own text, no input in it
    if isinstance(exc, CameraSizeMismatch):
        return Failure("size_mismatch", msg, ("body", "camera"))
    if isinstance(exc, CameraError):
        return Failure("bad_camera", msg, ("body", "camera"))
    if isinstance(exc, BadFrame):
        return Failure("bad_frame", msg, ("body",))
    if isinstance(exc, PlanningTimeTooLong):
        return Failure("validation_error", msg, ("body", "allowed_planning_time"))
    assert isinstance(exc, ValidationError)
    errors = field_errors(exc, ("body",))
    return Failure("validation_error", validation_problem(exc).detail or "invalid request", None, {"errors": errors})


def problem_from_failure(failure: Failure) -> ApiProblem:
    if failure.code == "validation_error" and failure.extra.get("errors"):
        return ApiProblem("validation_error", failure.detail, errors=failure.extra["errors"])
    return failure.to_problem()


# ---------------------------------------------------------------------- handlers


async def _api_problem(request: Request, exc: ApiProblem) -> JSONResponse:
    return _respond(request, exc.code, exc.detail, exc.errors, exc.headers)


async def _request_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    p = validation_problem(exc)
    return _respond(request, p.code, p.detail, p.errors)


async def _pydantic_validation(request: Request, exc: ValidationError) -> JSONResponse:
    p = validation_problem(exc)
    return _respond(request, p.code, p.detail, p.errors)


async def _http_exception(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = _STATUS_CODES.get(exc.status_code)
    headers = dict(exc.headers or {})
    if code is None:  # statuses this service never raises itself: keep the status, generic body
        body = {"type": "about:blank", "title": str(exc.detail), "status": exc.status_code,
                "detail": str(exc.detail), "request_id": request_id_of(request)}
        return JSONResponse(body, status_code=exc.status_code, headers=headers or None, media_type=PROBLEM_JSON)
    detail = str(exc.detail) if exc.detail and exc.detail != PROBLEMS[code][1] else None
    if code == "not_found":
        detail = f"no route {request.method} {request.url.path}"
    elif code == "method_not_allowed":
        detail = f"{request.method} is not allowed on {request.url.path}"
    return _respond(request, code, detail, headers=headers)


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers; uncaught exceptions are answered by ``RequestContext`` (500)."""
    app.add_exception_handler(ApiProblem, _api_problem)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _request_validation)  # type: ignore[arg-type]
    app.add_exception_handler(ValidationError, _pydantic_validation)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_exception)  # type: ignore[arg-type]

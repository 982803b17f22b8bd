"""HTTP body of ``POST /v1/plan`` -> a validated :class:`service.api.worker.PlanJob`.

Two forms (anything else is 415):
  * ``application/json``: a ``PlanRequest`` with base64 images;
  * ``multipart/form-data``: part ``request`` (the same JSON without ``rgb`` /
    ``depth``), file parts ``rgb`` (PNG or JPEG) and ``depth`` (16-bit PNG
    millimetres or .npy float32 metres), told apart by their magic bytes.

Only parsing and schema validation happen here (on the event loop, cheap);
base64 and image decoding happen in the worker.
"""

from __future__ import annotations

from typing import Any

import pydantic_core
from fastapi import Request
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from ganplan_client.models import ImageData, PlanRequest
from service import codec

from .errors import ApiProblem, excerpt, validation_problem
from .worker import PlanJob

JSON_TYPES = frozenset({"application/json"})
MULTIPART_TYPE = "multipart/form-data"
_PLACEHOLDER = "AA=="


def body_kind(content_type: str | None) -> str:
    """``"json"`` or ``"multipart"``; raises 415 for anything else."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if media in JSON_TYPES or (media.startswith("application/") and media.endswith("+json")):
        return "json"
    if media == MULTIPART_TYPE:
        return "multipart"
    raise ApiProblem(
        "unsupported_media_type",
        f"Content-Type {excerpt(media, 100) or '(none)'!r} is not accepted: send application/json or "
        "multipart/form-data",
    )


def _json(raw: bytes | str, what: str) -> Any:
    """Parse JSON (nesting is capped by pydantic-core's recursion limit: deep JSON is refused, not a crash)."""
    if not raw:
        raise ApiProblem("bad_json", f"{what} is empty")
    try:
        return pydantic_core.from_json(raw, allow_inf_nan=True)  # NaN/Infinity parse, then fail validation (422)
    except ValueError as exc:
        raise ApiProblem("bad_json", f"{what} is not valid JSON: {excerpt(exc)}") from None


def _part_json(raw: bytes, what: str) -> Any:
    """A multipart part's JSON: the body itself parsed, so a bad part is a field error (422)."""
    try:
        return _json(raw, what)
    except ApiProblem as exc:
        raise _field_problem("validation_error", exc.detail or "not JSON", "request") from None


def _validate(obj: Any, prefix: tuple[str, ...]) -> PlanRequest:
    try:
        return PlanRequest.model_validate(obj)
    except ValidationError as exc:
        raise validation_problem(exc, prefix) from None


def _field_problem(code: str, detail: str, *loc: str) -> ApiProblem:
    return ApiProblem(code, detail, errors=[{"loc": ["body", *loc], "msg": detail, "type": code}])


def _without_data(request: PlanRequest) -> PlanRequest:
    """The request without its image payloads (they travel to the worker separately)."""
    return request.model_copy(update={
        "rgb": ImageData.model_construct(encoding=request.rgb.encoding, data=""),
        "depth": ImageData.model_construct(encoding=request.depth.encoding, data=""),
    })


async def read_plan_job(request: Request, request_id: str, max_planning_time: float) -> PlanJob:
    """Parse and validate the body; ``allowed_planning_time`` above the service's cap is a 422."""
    kind = body_kind(request.headers.get("content-type"))
    if kind == "json":
        req = _validate(_json(await request.body(), "request body"), ("body",))
        job = PlanJob(_without_data(req), req.rgb.data, req.rgb.encoding, req.depth.data, req.depth.encoding,
                      request_id)
    else:
        job = await _multipart_job(request, request_id)
    limit = job.request.allowed_planning_time
    if limit > max_planning_time:
        loc = ("allowed_planning_time",) if kind == "json" else ("request", "allowed_planning_time")
        raise _field_problem("validation_error",
                             f"allowed_planning_time {limit:g} s is above this service's cap of {max_planning_time:g} s",
                             *loc)
    return job


async def _part_bytes(value: Any) -> bytes:
    if isinstance(value, UploadFile):
        return await value.read()
    return value.encode("utf-8") if isinstance(value, str) else bytes(value)


async def _multipart_job(request: Request, request_id: str) -> PlanJob:
    try:
        form = await request.form(max_files=3, max_fields=3, max_part_size=1024 * 1024)
    except StarletteHTTPException as exc:
        raise ApiProblem("bad_multipart", f"cannot parse the multipart body: {excerpt(exc.detail)}") from None
    try:
        unknown = sorted(excerpt(k, 40) for k in set(form.keys()) - {"request", "rgb", "depth"})
        if unknown:
            raise _field_problem("validation_error", f"unknown multipart parts {unknown}; expected request, rgb, depth",
                                 unknown[0])
        if "request" not in form:
            raise _field_problem("validation_error", "multipart part 'request' (the plan request JSON) is missing",
                                 "request")
        obj = _part_json(await _part_bytes(form["request"]), "multipart part 'request'")
        if not isinstance(obj, dict):
            raise _field_problem("validation_error", "part 'request' must be a JSON object", "request")
        files: dict[str, tuple[bytes, str]] = {}
        for name, sniff in (("rgb", codec.rgb_encoding_of), ("depth", codec.depth_encoding_of)):
            if name not in form:
                if name not in obj:
                    raise _field_problem("validation_error", f"file part {name!r} is missing", name)
                continue
            if name in obj:
                raise _field_problem("validation_error",
                                     f"{name!r} given both as a file part and in the request JSON", name)
            part = form[name]
            if not isinstance(part, UploadFile):
                raise _field_problem("validation_error", f"part {name!r} must be a file upload", name)
            raw = await part.read()
            encoding = sniff(raw)
            if encoding is None:
                kinds = "PNG or JPEG" if name == "rgb" else "16-bit PNG (mm) or .npy float32 (m)"
                raise _field_problem("bad_image", f"file part {name!r} is not a {kinds} file", name)
            files[name] = (raw, encoding)
            obj[name] = {"encoding": encoding, "data": _PLACEHOLDER}
    finally:
        await form.close()
    req = _validate(obj, ("body", "request"))
    rgb, rgb_enc = files.get("rgb", (req.rgb.data, req.rgb.encoding))
    depth, depth_enc = files.get("depth", (req.depth.data, req.depth.encoding))
    return PlanJob(_without_data(req), rgb, rgb_enc, depth, depth_enc, request_id)

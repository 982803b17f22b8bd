"""Pure ASGI middleware: request ids + one log line per request, and the body-size cap.

``RequestContext`` (outermost): takes ``X-Request-ID`` from the request when it
is sane (else makes one), echoes it, answers uncaught exceptions with a 500
problem+json (traceback to the log only), counts the request in the metrics
and writes one JSON log line (request_id, method, route, status, error_code,
timings, seconds).

``BodySizeLimit``: refuses a body above ``max_bytes`` with 413, early from
Content-Length and while streaming by counting ``http.request`` bytes (a
chunked upload without Content-Length is cut off as soon as it passes the cap),
and a body that has not arrived ``timeout`` seconds after its headers with 408
(slowloris: the connection is closed and nothing of it is kept). Both answers
close the connection, so the rest of a refused body is never read.

A client that goes away before its answer is logged (status 499, no answer sent),
not reported as a server error.
"""

from __future__ import annotations

import asyncio
import re
import time
import uuid
from typing import Any

from starlette.datastructures import MutableHeaders
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import BodyTimeout, BodyTooLarge, problem_response
from .logs import get_logger
from .metrics import Metrics

_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_log = get_logger("http")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


class RequestContext:
    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = _header(scope, b"x-request-id")
        rid = given if given and _REQUEST_ID.match(given) else uuid.uuid4().hex
        state: dict[str, Any] = scope.setdefault("state", {})
        state["request_id"] = rid
        t0 = time.perf_counter()
        status = {"code": 500, "started": False}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                headers = MutableHeaders(scope=message)
                headers["X-Request-ID"] = rid
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except ClientDisconnect:  # the client left while its body was being read: nobody to answer
            state["problem_code"] = "client_disconnected"
            if not status["started"]:
                status["code"] = 499
        except Exception:
            _log.exception("unhandled error", extra={"request_id": rid, "path": scope.get("path")})
            state["problem_code"] = "internal_error"
            if not status["started"]:
                await problem_response("internal_error", "internal error; quote the request id when reporting it",
                                       request_id=rid)(scope, receive, send_with_id)
        finally:
            seconds = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            code = state.get("error_code") or state.get("problem_code")
            self.metrics.observe_request(route, scope.get("method", ""), status["code"], seconds, code,
                                         state.get("planner"), state.get("sampler"))
            fields = {
                "request_id": rid,
                "method": scope.get("method"),
                "path": scope.get("path"),
                "route": route,
                "status": status["code"],
                "error_code": code,
                "seconds": round(seconds, 6),
            }
            if "timings" in state:
                fields["timings"] = state["timings"]
            if route in ("/healthz", "/readyz", "/metrics") and status["code"] < 400:
                _log.debug("request", extra=fields)
            else:
                _log.info("request", extra=fields)


class BodySizeLimit:
    def __init__(self, app: ASGIApp, max_bytes: int, timeout: float | None = None) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.timeout = timeout

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _header(scope, b"content-length")
        if length is not None:
            try:
                too_big = int(length) > self.max_bytes
            except ValueError:
                too_big = False  # the server itself refuses a malformed Content-Length
            if too_big:
                await self._refuse(scope, receive, send)
                return
        seen = 0
        started = False
        body_done = False
        loop = asyncio.get_running_loop()
        deadline = None if self.timeout is None else loop.time() + self.timeout

        async def counting_receive() -> Message:
            nonlocal seen, body_done
            if body_done or deadline is None:
                message = await receive()  # after the body: waits for the disconnect, no deadline
            else:
                try:
                    message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
                except TimeoutError:
                    raise BodyTimeout(self.timeout or 0.0, seen) from None
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
                if not message.get("more_body", False):
                    body_done = True
            return message

        async def watch_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, watch_send)
        except BodyTooLarge:
            if started:
                raise
            await self._refuse(scope, receive, send)
        except BodyTimeout as exc:
            if started:
                raise
            state = scope.setdefault("state", {})
            state["problem_code"] = exc.code
            await problem_response(exc.code, exc.detail, request_id=state.get("request_id"),
                                   headers=exc.headers)(scope, receive, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        state = scope.setdefault("state", {})
        state["problem_code"] = "body_too_large"
        response = problem_response(
            "body_too_large",
            f"request body exceeds {self.max_bytes} bytes",
            request_id=state.get("request_id"),
            headers={"Connection": "close"},
        )
        await response(scope, receive, send)

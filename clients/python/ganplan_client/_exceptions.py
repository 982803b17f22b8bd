"""Exceptions raised by the GANPlan client: one tree, so callers can catch broadly or narrowly.

    GanplanError
    ├── TransportError          the service could not be reached (connect, timeout, protocol)
    └── APIError                the service answered with an error status (.status, .problem)
        ├── BadRequest          400, 404, 408, 413, 415, 422 and other 4xx: the request is wrong
        ├── Unauthorized        401, 403: missing or bad token
        ├── ServiceUnavailable  503 (and 429) after the retries ran out (.retry_after)
        └── ServerError         other 5xx

Invalid arguments caught before anything is sent raise ``ValueError`` instead.
"""

from __future__ import annotations

from typing import Any

from .models import Problem

__all__ = [
    "APIError",
    "BadRequest",
    "GanplanError",
    "ServerError",
    "ServiceUnavailable",
    "TransportError",
    "Unauthorized",
]


class GanplanError(Exception):
    """Base of every error the client raises (except ``ValueError`` for bad arguments)."""


class TransportError(GanplanError):
    """The request did not get an HTTP answer (connection refused, timeout, broken stream)."""


class APIError(GanplanError):
    """The service answered with an error status; ``problem`` holds its RFC 9457 body."""

    def __init__(self, status: int, problem: Problem, *, request_id: str | None = None) -> None:
        self.status = status
        self.problem = problem
        self.request_id = request_id or problem.request_id
        text = f"{status} {problem.title}"
        if problem.detail:
            text += f": {problem.detail}"
        if self.request_id:
            text += f" (request_id={self.request_id})"
        super().__init__(text)

    @property
    def code(self) -> str | None:
        """The service's stable reason (``problem.code``, e.g. ``no_camera``, ``overloaded``), or None."""
        return self.problem.code

    @property
    def errors(self) -> list[dict[str, Any]]:
        """Field errors from the problem body (``[]`` when there are none)."""
        return list(self.problem.errors or [])


class BadRequest(APIError):
    """The request is malformed or out of range (400/404/408/413/415/422); do not retry it unchanged."""


class Unauthorized(APIError):
    """The token is missing or wrong (401/403)."""


class ServiceUnavailable(APIError):
    """The service is overloaded or not ready (503), and the bounded retries ran out.

    ``retry_after`` is the last Retry-After the service sent, in seconds (or None).
    """

    def __init__(
        self,
        status: int,
        problem: Problem,
        *,
        request_id: str | None = None,
        retry_after: float | None = None,
    ) -> None:
        super().__init__(status, problem, request_id=request_id)
        self.retry_after = retry_after


class ServerError(APIError):
    """The service failed (5xx other than 503)."""

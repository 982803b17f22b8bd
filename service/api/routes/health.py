"""``GET /healthz`` (the process answers) and ``GET /readyz`` (workers loaded and warmed)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ganplan_client.models import Health, Problem

from ..errors import PROBLEM_JSON, ApiProblem

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness: the process is up")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    summary="Readiness: every planning worker has loaded and warmed the model",
    responses={503: {"model": Problem, "content": {PROBLEM_JSON: {}}}},
)
async def readyz(request: Request) -> Health:
    pool = getattr(request.app.state, "pool", None)
    if pool is None or not pool.ready:
        status = pool.status() if pool is not None else {"workers_ready": 0, "errors": []}
        detail = f"{status['workers_ready']} of {getattr(pool, 'workers', '?')} planning workers ready"
        if status["errors"]:
            detail += "; " + "; ".join(status["errors"])[:500]
        raise ApiProblem("not_ready", detail, headers={"Retry-After": "2"})
    return Health(status="ready", **pool.status())

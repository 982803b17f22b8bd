"""``POST /v1/plan``: one RGB-D frame + start/goal -> a joint path (or a MoveIt error code)."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Awaitable, TypeVar

from fastapi import APIRouter, Request, Response
from starlette.requests import ClientDisconnect

from ganplan_client.models import PlanResponse, Problem

from ..deps import Authorized, MetricsDep, PoolDep, SettingsDep
from ..errors import PROBLEM_JSON, Failure, problem_from_failure, request_id_of
from ..metrics import Metrics
from ..parsing import read_plan_job

router = APIRouter(prefix="/v1", tags=["plan"], dependencies=[Authorized])
T = TypeVar("T")

_PROBLEM = {"model": Problem, "content": {PROBLEM_JSON: {}}}
_OPENAPI_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/PlanRequest"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["request", "rgb", "depth"],
                    "additionalProperties": False,
                    "properties": {
                        "request": {"type": "string", "minLength": 1, "contentMediaType": "application/json",
                                    "description": "PlanRequest JSON without rgb and depth"},
                        "rgb": {"type": "string", "format": "binary", "description": "PNG or JPEG, 8-bit RGB"},
                        "depth": {"type": "string", "format": "binary",
                                  "description": "16-bit grey PNG (mm) or .npy float32 (m), same size as rgb"},
                    },
                }
            },
        },
    }
}


@router.post(
    "/plan",
    response_model=PlanResponse,
    summary="Plan a collision-free joint path",
    description="200 for every well-formed request: the outcome is `error_code` (MoveIt values). "
    "Malformed input: 400/422 problem+json; 401, 413, 415; 408 when the body does not arrive in time; "
    "503 with Retry-After when overloaded; 504 when the plan runs past the request time limit.",
    openapi_extra=_OPENAPI_BODY,
    responses={s: _PROBLEM for s in (400, 401, 408, 413, 415, 422, 500, 503, 504)},
)
async def plan(request: Request, pool: PoolDep, metrics: MetricsDep, settings: SettingsDep) -> Response:
    rid = request_id_of(request) or ""
    # The body first (under the body deadline), then a planning slot: a slow upload never holds one.
    job = await read_plan_job(request, rid, settings.max_planning_time)
    request.state.planner, request.state.sampler = job.request.planner, job.request.sampler
    async with pool.admit() as ticket:
        outcome = await _unless_client_leaves(request, ticket.run(job))
    if isinstance(outcome, Failure):
        raise problem_from_failure(outcome)
    return plan_answer(request, outcome, metrics)


async def _unless_client_leaves(request: Request, work: Awaitable[T]) -> T:
    """``await work``, cancelled when the client disconnects (a queued job then never runs; a running
    one is bounded by its own deadline and its worker goes back to the pool when it ends)."""
    job = asyncio.ensure_future(work)
    gone = asyncio.ensure_future(_disconnected(request))
    try:
        await asyncio.wait({job, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        if not job.done():
            job.cancel()
        gone.cancel()
    if not job.done() or job.cancelled():
        with contextlib.suppress(asyncio.CancelledError, Exception):  # nobody is left to answer
            await job
        request.state.problem_code = "client_disconnected"
        raise ClientDisconnect()
    return job.result()


async def _disconnected(request: Request) -> None:
    """Returns when the client has gone away (the body is read, so ``receive`` only reports that)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


def plan_answer(request: Request, response: PlanResponse, metrics: Metrics) -> Response:
    """The 200 answer; notes outcome and timings for the request log and the metrics."""
    request.state.error_code = response.error_code.name
    request.state.timings = {k: round(v, 6) for k, v in response.timings.items()}
    stats = response.stats
    metrics.observe_plan(response.planning_time, response.timings,
                         stats.sampler if stats else None, stats.fell_back if stats else None)
    timing = ", ".join(f"{k};dur={v * 1e3:.3f}" for k, v in response.timings.items())
    headers = {"Server-Timing": timing} if timing else None
    return Response(response.model_dump_json(), media_type="application/json", headers=headers)

"""``POST /v1/plan``: one RGB-D frame + start/goal -> a joint path (or a MoveIt error code)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from ganplan_client.models import PlanResponse, Problem

from ..deps import Authorized, MetricsDep, PoolDep, SettingsDep
from ..errors import PROBLEM_JSON, Failure, problem_from_failure, request_id_of
from ..metrics import Metrics
from ..parsing import read_plan_job

router = APIRouter(prefix="/v1", tags=["plan"], dependencies=[Authorized])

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
                    "properties": {
                        "request": {"type": "string", "description": "PlanRequest JSON without rgb and depth"},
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
    "Malformed input: 400/422 problem+json; 401, 413, 415; 503 with Retry-After when overloaded; "
    "504 when the plan runs past the request time limit.",
    openapi_extra=_OPENAPI_BODY,
    responses={s: _PROBLEM for s in (400, 401, 413, 415, 422, 500, 503, 504)},
)
async def plan(request: Request, pool: PoolDep, metrics: MetricsDep, settings: SettingsDep) -> Response:
    rid = request_id_of(request) or ""
    async with pool.admit() as ticket:
        job = await read_plan_job(request, rid, settings.max_planning_time)
        outcome = await ticket.run(job)
    if isinstance(outcome, Failure):
        raise problem_from_failure(outcome)
    return plan_answer(request, outcome, metrics)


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

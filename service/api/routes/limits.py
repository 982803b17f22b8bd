"""``GET /v1/limits``: what this service accepts (budget, body, images, joints) and how much it runs at once."""

from __future__ import annotations

from fastapi import APIRouter

from ganplan_client.models import Limits, Problem

from ..deps import Authorized, SettingsDep
from ..errors import PROBLEM_JSON

router = APIRouter(prefix="/v1", tags=["model"], dependencies=[Authorized])


def limits_of(settings) -> Limits:
    from service.encoding import IMAGE_SIZE

    cam = settings.camera.camera if settings.camera is not None else None
    return Limits(
        max_planning_time=settings.max_planning_time,
        request_timeout=float(settings.request_timeout),
        body_timeout=settings.body_timeout,
        max_body_bytes=settings.max_body_bytes,
        max_image_pixels=settings.max_image_pixels,
        min_image_side=IMAGE_SIZE,
        max_camera_side=4096,
        installed_camera_size=[int(cam["width"]), int(cam["height"])] if cam else None,
        workers=settings.workers,
        queue_size=int(settings.queue_size or 0),
        capacity=settings.capacity,
    )


@router.get(
    "/limits",
    response_model=Limits,
    summary="The service's limits: planning-time cap, body cap and deadline, image sizes, workers and queue",
    responses={401: {"model": Problem, "content": {PROBLEM_JSON: {}}}},
)
async def limits(settings: SettingsDep) -> Limits:
    return limits_of(settings)

"""One module per resource; ``api_router`` collects them."""

from fastapi import APIRouter

from . import health, limits, metrics, model, plan

api_router = APIRouter()
api_router.include_router(health.router)
api_router.include_router(metrics.router)
api_router.include_router(model.router)
api_router.include_router(limits.router)
api_router.include_router(plan.router)

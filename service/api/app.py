"""The FastAPI application: ``create_app(settings) -> FastAPI``.

Start-up (lifespan): read the model card in this process and check it against
the robot (a missing, corrupt or mismatched model stops start-up with a clear
error), then start the planning pool; its workers load and warm in the
background, and /readyz answers 503 until all of them are ready. The
installed camera (``GANPLAN_CAMERA``) is validated earlier, with the settings;
``GET /v1/model`` shows it (``installed_camera``) next to the training camera.
Shut-down: the workers are stopped.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from typing import AsyncIterator

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from ganplan_client.models import ModelCard, PlanRequest

from .errors import install_error_handlers
from .logs import configure_logging, get_logger
from .metrics import Metrics
from .middleware import BodySizeLimit, RequestContext
from .pool import PlannerPool
from .routes import api_router
from .settings import Settings

_log = get_logger("app")


def load_card(settings: Settings) -> ModelCard:
    """The served model's card, checked against the robot. Raises ModelLoadError / ModelMismatch."""
    from service.inference import check_card, read_card
    from service.robot import ALL_JOINTS, load_robot

    path = settings.resolved_model_path()
    card = read_card(path)
    robot = load_robot()
    check_card(card, robot.joint_names, robot.joint_limits)
    # plus what a JointState may name and what absent joints are taken to be
    return ModelCard.model_validate({**card.to_dict(), "movable_joints": list(ALL_JOINTS),
                                     "default_joint_state": robot.default_state_dict()})


def with_installed_camera(card: ModelCard, settings: Settings) -> ModelCard:
    """The card as ``GET /v1/model`` shows it: plus the camera in force for requests without one."""
    cam = settings.camera
    return card.model_copy(update={"installed_camera": dict(cam.camera) if cam else None,
                                   "installed_camera_source": cam.describe() if cam else None})


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        configure_logging(settings.log_level)
        try:
            card = await asyncio.to_thread(load_card, settings)
        except Exception as exc:
            _log.critical("cannot serve this model", extra={"error": f"{type(exc).__name__}: {exc}",
                                                            "model_path": str(settings.resolved_model_path())})
            raise
        app.state.card = with_installed_camera(card, settings)
        if settings.camera is None:
            _log.warning("no installed camera (GANPLAN_CAMERA unset): plan requests without `camera` "
                         "are answered 422 no_camera")
        pool = PlannerPool(settings, app.state.metrics, settings.resolved_model_path())
        await pool.start()
        app.state.pool = pool
        _log.info("service starting", extra={"model": f"{app.state.card.name} {app.state.card.version}",
                                             "workers": settings.workers, "queue_size": settings.queue_size,
                                             "auth": settings.token is not None,
                                             "camera": settings.camera.describe() if settings.camera else None})
        try:
            yield
        finally:
            app.state.pool = None
            await pool.close()

    app = FastAPI(
        title="GANPlan",
        summary="Learned motion planning for Baxter's right arm: RGB-D frame + start/goal -> joint path",
        version=_version(),
        lifespan=lifespan,
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    app.state.pool = None
    install_error_handlers(app)
    app.include_router(api_router)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes, timeout=settings.body_timeout)
    app.add_middleware(RequestContext, metrics=app.state.metrics)  # outermost: ids, logs, 500s
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("ganplan")
    except Exception:  # pragma: no cover - not installed
        return "0.1.0"


def _openapi(app: FastAPI) -> dict:
    """FastAPI's schema plus ``PlanRequest`` (the body is parsed by hand: JSON or multipart)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
    body = PlanRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, sub in body.pop("$defs", {}).items():
        comps.setdefault(name, sub)
    comps["PlanRequest"] = body
    app.openapi_schema = schema
    return schema

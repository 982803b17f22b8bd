"""``Annotated`` dependencies shared by the routes: settings, pool, card, metrics, auth."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from ganplan_client.models import ModelCard

from .errors import ApiProblem
from .metrics import Metrics
from .pool import PlannerPool
from .settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_pool(request: Request) -> PlannerPool:
    pool = getattr(request.app.state, "pool", None)
    if pool is None:
        raise ApiProblem("not_ready", "the service is starting", headers={"Retry-After": "5"})
    return pool


def get_card(request: Request) -> ModelCard:
    return request.app.state.card


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


SettingsDep = Annotated[Settings, Depends(get_settings)]
PoolDep = Annotated[PlannerPool, Depends(get_pool)]
CardDep = Annotated[ModelCard, Depends(get_card)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def require_token(request: Request, settings: SettingsDep) -> None:
    """Bearer auth when ``GANPLAN_TOKEN`` is set; compared in constant time."""
    expected = settings.token_value
    if not expected:
        return
    header = request.headers.get("authorization", "")
    scheme, _, given = header.partition(" ")
    if not header:
        raise ApiProblem("unauthorized", "this service needs an Authorization: Bearer <token> header",
                         headers={"WWW-Authenticate": 'Bearer realm="ganplan"'})
    ok = scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), expected.encode())
    if not ok:
        raise ApiProblem("unauthorized", "the bearer token is not valid",
                         headers={"WWW-Authenticate": 'Bearer realm="ganplan", error="invalid_token"'})


Authorized = Depends(require_token)

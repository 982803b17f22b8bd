"""``GET /v1/model``: the served generator's model card."""

from __future__ import annotations

from fastapi import APIRouter

from ganplan_client.models import ModelCard, Problem

from ..deps import Authorized, CardDep
from ..errors import PROBLEM_JSON

router = APIRouter(prefix="/v1", tags=["model"], dependencies=[Authorized])


@router.get(
    "/model",
    response_model=ModelCard,
    summary="Model card of the served generator",
    responses={401: {"model": Problem, "content": {PROBLEM_JSON: {}}}},
)
async def model_card(card: CardDep) -> ModelCard:
    return card

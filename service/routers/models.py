"""``/v1/models``: a summary of the served export's manifest."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from uniad.service.deps import ApiKey, EngineDep
from uniad.service.schemas import ErrorPublic, ModelsPublic

router = APIRouter(prefix="/v1", tags=["models"], dependencies=ApiKey)


@router.get(
    "/models",
    response_model=ModelsPublic,
    responses={503: {"model": ErrorPublic, "description": "models still loading"}},
)
def get_models(engine: EngineDep) -> dict[str, Any]:
    """Name, version, config, graph files with sha256, classes, commands, grid, training info."""
    return engine.runtime.summary()

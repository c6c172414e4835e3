"""``/healthz`` (the process answers; always open) and ``/readyz`` (the models are loaded)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from uniad.service.deps import EngineDep, SettingsDep
from uniad.service.errors import error_body
from uniad.service.schemas import ErrorPublic, HealthPublic

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthPublic)
def healthz() -> HealthPublic:
    """Liveness: 200 while the process serves HTTP (no API key needed)."""
    return HealthPublic(status="ok")


@router.get(
    "/readyz",
    response_model=HealthPublic,
    responses={503: {"model": ErrorPublic, "description": "models not loaded (yet)"}},
)
def readyz(engine: EngineDep, settings: SettingsDep) -> HealthPublic | JSONResponse:
    """Readiness: 200 only once the models are loaded; 503 while loading or after a load error."""
    if engine.ready:
        return HealthPublic(status="ready")
    if engine.load_error:
        body = error_body("not_ready", f"the models failed to load: {engine.load_error}")
    else:
        body = error_body("not_ready", "the models are still loading")
    return JSONResponse(body, status_code=503, headers={"Retry-After": str(settings.retry_after_s)})

"""``/v1/streams``: register (calibration), status, list and delete streams."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from uniad.service.deps import ApiKey, EngineDep, SettingsDep, StreamId, await_job
from uniad.service.schemas import ErrorPublic, StreamCreate, StreamListPublic, StreamPublic

router = APIRouter(prefix="/v1/streams", tags=["streams"], dependencies=ApiKey)

_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorPublic, "description": "unknown stream"},
    503: {"model": ErrorPublic, "description": "overloaded (Retry-After)"},
}


@router.get("", response_model=StreamListPublic)
def list_streams(engine: EngineDep) -> dict[str, Any]:
    """Every registered stream's status."""
    return {"streams": engine.list_streams()}


@router.put(
    "/{stream_id}",
    response_model=StreamPublic,
    status_code=200,
    responses={201: {"model": StreamPublic, "description": "stream created"}, **_ERRORS},
)
async def put_stream(
    stream_id: StreamId,
    body: StreamCreate,
    engine: EngineDep,
    settings: SettingsDep,
    response: Response,
) -> dict[str, Any]:
    """Register a stream with its six cameras' calibration (201), or replace the calibration
    of an existing one (200; its temporal state starts afresh)."""
    status = await await_job(engine.submit_register(stream_id, body), settings)
    response.status_code = 201 if status["created"] else 200
    return status


@router.get("/{stream_id}", response_model=StreamPublic, responses=_ERRORS)
def get_stream(stream_id: StreamId, engine: EngineDep) -> dict[str, Any]:
    """Frames processed, last timestamp, live tracks, queue depth."""
    return engine.status(stream_id)


@router.delete("/{stream_id}", response_model=StreamPublic, responses=_ERRORS)
async def delete_stream(
    stream_id: StreamId, engine: EngineDep, settings: SettingsDep
) -> dict[str, Any]:
    """End a stream (after its queued frames) and free its state."""
    return await await_job(engine.submit_delete(stream_id), settings)

"""``/v1/streams/{id}/state``: snapshot (GET) and restore (PUT) of a stream's temporal state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from uniad.service.deps import ApiKey, EngineDep, SettingsDep, StreamId, await_job
from uniad.service.errors import ServiceError
from uniad.service.schemas import ErrorPublic, StateRestoredPublic

router = APIRouter(prefix="/v1/streams", tags=["state"], dependencies=ApiKey)

_OCTET = "application/octet-stream"


@router.get(
    "/{stream_id}/state",
    response_class=Response,
    responses={
        200: {"content": {_OCTET: {"schema": {"type": "string", "format": "binary"}}}},
        404: {"model": ErrorPublic, "description": "unknown stream"},
    },
)
async def get_state(stream_id: StreamId, engine: EngineDep, settings: SettingsDep) -> Response:
    """The stream's state snapshot (opaque bytes) after the frames sent before this request."""
    blob = await await_job(engine.submit_get_state(stream_id), settings)
    return Response(blob, media_type=_OCTET)


@router.put(
    "/{stream_id}/state",
    response_model=StateRestoredPublic,
    responses={
        201: {"model": StateRestoredPublic, "description": "stream created from the snapshot"},
        400: {"model": ErrorPublic, "description": "not a snapshot of this service"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {_OCTET: {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def put_state(
    stream_id: StreamId,
    request: Request,
    engine: EngineDep,
    settings: SettingsDep,
    response: Response,
) -> dict[str, Any]:
    """Restore a stream (creating it if needed) from a snapshot of ``GET .../state``."""
    blob = await request.body()
    if not blob:
        raise ServiceError(
            400, "bad_state", "empty body; send the bytes of GET /v1/streams/{id}/state unchanged"
        )
    out = await await_job(engine.submit_put_state(stream_id, blob), settings)
    response.status_code = 201 if out["created"] else 200
    return out

"""``/v1/streams/{id}/state``: snapshot (GET) and restore (PUT) of a stream's temporal state."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from uniad.service.deps import ApiKey, EngineDep, SettingsDep, StreamId, await_job
from uniad.service.errors import ServiceError
from uniad.service.schemas import ErrorPublic, StateRestoredPublic
from uniad.service.settings import Settings

router = APIRouter(prefix="/v1/streams", tags=["state"], dependencies=ApiKey)

_OCTET = "application/octet-stream"


def state_too_large(size: str, limit: int) -> ServiceError:
    """413 ``payload_too_large`` for a snapshot above ``UNIAD_MAX_STATE_BYTES`` (HTTP and zenoh)."""
    return ServiceError(
        413,
        "payload_too_large",
        f"state snapshot of {size} is larger than the {limit} bytes allowed "
        "(UNIAD_MAX_STATE_BYTES); send the bytes of GET /v1/streams/{id}/state of a service "
        "with the same model, or raise UNIAD_MAX_STATE_BYTES for a larger model",
        headers={"Connection": "close"},
    )


def _status_in(e: BaseException, status: int) -> BaseException | None:
    """The exception with ``status_code == status`` in ``e`` or its exception groups, if any."""
    if getattr(e, "status_code", None) == status:
        return e
    for sub in getattr(e, "exceptions", ()):
        found = _status_in(sub, status)
        if found is not None:
            return found
    return None


async def read_snapshot(request: Request, settings: Settings) -> bytes:
    """The body, refused with 413 as soon as it passes ``max_state_bytes`` (a declared
    Content-Length at once, a chunked body while it arrives) or the body limit of the app."""
    limit = settings.max_state_bytes
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise state_too_large(f"{int(declared)} bytes", limit)
    chunks: list[bytes] = []
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise state_too_large(f"at least {size} bytes", limit)
            chunks.append(chunk)
    except ServiceError:
        raise
    except Exception as e:  # the app's body limit (UNIAD_MAX_BODY_BYTES) raises a 413 inside
        too_large = _status_in(e, 413)
        if too_large is None:
            raise
        raise ServiceError(
            413, "payload_too_large", str(getattr(too_large, "detail", too_large)),
            headers={"Connection": "close"},
        ) from None  # fmt: skip
    return b"".join(chunks)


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
        413: {"model": ErrorPublic, "description": "snapshot above UNIAD_MAX_STATE_BYTES"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "the bytes of GET .../state, at most UNIAD_MAX_STATE_BYTES "
            "(default 8 MiB)",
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
    """Restore a stream (creating it if needed) from a snapshot of ``GET .../state``.

    The snapshot is size-limited (413 above ``UNIAD_MAX_STATE_BYTES``) and validated field by
    field before anything of it is allocated (400 ``bad_state``; the stream is untouched)."""
    blob = await read_snapshot(request, settings)
    if not blob:
        raise ServiceError(
            400, "bad_state", "empty body; send the bytes of GET /v1/streams/{id}/state unchanged"
        )
    out = await await_job(engine.submit_put_state(stream_id, blob), settings)
    response.status_code = 201 if out["created"] else 200
    return out

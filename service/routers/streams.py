"""``/v1/streams``: register (calibration), status, list and delete streams.

The calibration body is parsed by :func:`uniad.service.jsonsafe.loads` (``BoundedJSONRoute``):
bad JSON, bad UTF-8 and nesting deeper than ``jsonsafe.MAX_DEPTH`` are a 422
``validation_error``, never a 500 or FastAPI's generic 400.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.routing import APIRoute

from uniad.service import jsonsafe
from uniad.service.deps import ApiKey, EngineDep, SettingsDep, StreamId, await_job
from uniad.service.schemas import ErrorPublic, StreamCreate, StreamListPublic, StreamPublic


class _BoundedJSONRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = jsonsafe.loads(await self.body())  # JSONError: FastAPI's 422
        return self._json


class BoundedJSONRoute(APIRoute):
    """A route whose JSON body is parsed with a nesting limit (FastAPI's custom route class)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def bounded(request: Request) -> Response:
            return await handler(_BoundedJSONRequest(request.scope, request.receive))

        return bounded


router = APIRouter(
    prefix="/v1/streams", tags=["streams"], dependencies=ApiKey, route_class=BoundedJSONRoute
)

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
    responses={
        201: {"model": StreamPublic, "description": "stream created"},
        422: {
            "model": ErrorPublic,
            "description": "the body is not a JSON calibration of the six cameras (bad JSON, "
            "not UTF-8, nested too deep, or off the schema)",
        },
        503: _ERRORS[503],
    },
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

"""FastAPI dependencies (``Annotated`` aliases) shared by the routers."""

from __future__ import annotations

import asyncio
import hmac
from concurrent.futures import Future
from typing import Annotated, Any

from fastapi import Depends, Header, Path, Request

from uniad.service.engine import Engine
from uniad.service.errors import ServiceError
from uniad.service.metrics import Metrics
from uniad.service.schemas import STREAM_ID_PATTERN, STREAM_ID_RULE
from uniad.service.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_engine(request: Request) -> Engine:
    return request.app.state.engine


def get_metrics(request: Request) -> Metrics:
    return request.app.state.engine.metrics


def require_api_key(
    request: Request,
    x_api_key: Annotated[
        str | None, Header(description="required when the service runs with UNIAD_API_KEY")
    ] = None,
) -> None:
    """401 unless the request carries the configured key (no-op when no key is configured)."""
    expected = request.app.state.settings.api_key
    if expected is None:
        return
    if x_api_key is None or not hmac.compare_digest(x_api_key.encode(), expected.encode()):
        raise ServiceError(
            401,
            "unauthorized",
            "missing or wrong API key: send the header X-API-Key with the key the service was "
            "started with (UNIAD_API_KEY)",
        )


SettingsDep = Annotated[Settings, Depends(get_settings)]
EngineDep = Annotated[Engine, Depends(get_engine)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
StreamId = Annotated[
    str,
    Path(
        pattern=STREAM_ID_PATTERN,
        description=f"stream id: {STREAM_ID_RULE}; the same grammar as a zenoh key chunk",
        examples=["car-1"],
    ),
]
ApiKey = [Depends(require_api_key)]


async def await_job(fut: Future, settings: Settings) -> Any:
    """Await an engine job without blocking the event loop; 503 ``timeout`` after the limit.

    The engine future is shielded: a timed-out or disconnected request never cancels a job the
    engine accepted (the job still runs and updates the stream, in order).
    """
    try:
        return await asyncio.wait_for(
            asyncio.shield(asyncio.wrap_future(fut)), timeout=settings.request_timeout_s
        )
    except TimeoutError:
        raise ServiceError(
            503,
            "timeout",
            f"no result within {settings.request_timeout_s} s (UNIAD_REQUEST_TIMEOUT_S); the "
            "service is overloaded, retry later",
            headers={"Retry-After": str(settings.retry_after_s)},
        ) from None

"""The FastAPI application factory: settings, engine, middleware, error handlers, routers.

``create_app(settings, engine)`` is thin: every resource lives in its own router module under
``service/routers/``. When no engine is passed the app owns one (built and started in the
lifespan, closed on shutdown); ``uniad.service.server`` passes the engine it shares with zenoh.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from uniad.service.engine import Engine
from uniad.service.errors import ServiceError, error_body
from uniad.service.routers import frames, health, metrics, models, state, streams, viewer
from uniad.service.schemas import FrameMeta
from uniad.service.settings import Settings

#: Error codes of plain HTTP errors (unknown route, wrong method, ...).
_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "payload_too_large",
    415: "unsupported_media_type",
}


class BodyLimitMiddleware:
    """413 for request bodies above ``max_bytes``, before anything parses them.

    A declared ``Content-Length`` above the limit is refused at once; a streamed body is counted
    while it arrives and refused as soon as it passes the limit.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, on_reject: Any) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.on_reject = on_reject

    def _message(self, size: str) -> str:
        return (
            f"request body of {size} is larger than the {self.max_bytes} bytes allowed "
            "(UNIAD_MAX_BODY_BYTES); send smaller (e.g. JPEG) images"
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared > self.max_bytes:
                    self.on_reject()
                    resp = JSONResponse(
                        error_body("payload_too_large", self._message(f"{declared} bytes")),
                        status_code=413,
                        headers={"Connection": "close"},
                    )
                    await resp(scope, receive, send)
                    return
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise StarletteHTTPException(413, self._message(f"at least {seen} bytes"))
            return message

        await self.app(scope, limited_receive, send)


def _route_label(request: Request) -> str:
    route = request.scope.get("route")
    return getattr(route, "path", "unmatched")


def create_app(settings: Settings | None = None, engine: Engine | None = None) -> FastAPI:
    """The HTTP app. ``engine``: shared engine (the caller starts and closes it), or None."""
    settings = settings or Settings()
    owns_engine = engine is None
    engine = engine or Engine(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if owns_engine:
            engine.start()
        try:
            yield
        finally:
            if owns_engine:
                engine.close()

    app = FastAPI(
        title="UniAD inference service",
        version="1.0",
        description="Six camera frames in, tracks, forecasts, occupancy and plan out "
        '(docs/ARCHITECTURE.md, Service contract). Errors are {"error": {"code", "message"}}.',
        lifespan=lifespan,
        responses={
            401: {"description": "missing or wrong X-API-Key"},
            413: {"description": "payload too large"},
            422: {"description": "schema violation"},
            503: {"description": "overloaded or not ready (Retry-After)"},
        },
    )
    app.state.settings = settings
    app.state.engine = engine
    metrics_ = engine.metrics

    def reject_413() -> None:
        metrics_.error("http", "payload_too_large")
        metrics_.requests.labels(transport="http", route="body_limit", status="413").inc()

    @app.middleware("http")
    async def count_requests(request: Request, call_next: Any) -> Any:
        t0 = time.perf_counter()
        response = await call_next(request)
        route = _route_label(request)
        metrics_.requests.labels(
            transport="http", route=route, status=str(response.status_code)
        ).inc()
        metrics_.request_seconds.labels(transport="http", route=route).observe(
            time.perf_counter() - t0
        )
        return response

    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, on_reject=reject_413)

    def error_response(
        status: int, code: str, message: str, headers: dict | None = None
    ) -> JSONResponse:
        metrics_.error("http", code)
        return JSONResponse(error_body(code, message), status_code=status, headers=headers)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, e: ServiceError) -> JSONResponse:
        return error_response(e.status, e.code, e.message, e.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
        parts = []
        for err in e.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()))
            parts.append(f"{loc}: {err.get('msg')}")
        more = f" (+{len(e.errors()) - 5} more)" if len(e.errors()) > 5 else ""
        return error_response(
            422, "validation_error", "; ".join(parts) + more + " (see /openapi.json for the schema)"
        )

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, e: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(e.status_code, f"http_{e.status_code}")
        message = str(e.detail)
        if e.status_code == 404 and message == "Not Found":
            message = f"no such endpoint {request.method} {request.url.path}; see /docs"
        if e.status_code == 405:
            message = f"method {request.method} is not allowed on {request.url.path}; see /docs"
        return error_response(e.status_code, code, message, getattr(e, "headers", None))

    @app.exception_handler(Exception)
    async def internal_error(request: Request, e: Exception) -> JSONResponse:
        return error_response(500, "internal_error", f"{type(e).__name__}: {e}")

    for module in (health, metrics, models, streams, frames, state, viewer):
        app.include_router(module.router)

    base_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        """FastAPI's schema plus ``FrameMeta``, which the multipart frame body refers to."""
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = base_openapi()
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        meta = FrameMeta.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, definition in meta.pop("$defs", {}).items():
            comps.setdefault(name, definition)
        comps["FrameMeta"] = meta
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app

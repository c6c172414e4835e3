"""The FastAPI application factory: settings, engine, middleware, error handlers, routers.

``create_app(settings, engine)`` is thin: every resource lives in its own router module under
``service/routers/``. When no engine is passed the app owns one (built and started in the
lifespan, closed on shutdown); ``uniad.service.server`` passes the engine it shares with zenoh.

Before any route runs, ``HostOriginMiddleware`` refuses Host headers that are not the service's
names (DNS rebinding) and browsers' unsafe requests from other origins (CSRF), and
``BodyLimitMiddleware`` refuses bodies over the limit. Every error is a JSON
``{"error": {"code", "message"}}``; an unexpected exception is a JSON 500 with
``Connection: close`` (the connection is then closed properly, never reset).
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import ClientDisconnect
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from uniad.service.deps import ApiKey
from uniad.service.engine import Engine
from uniad.service.errors import ServiceError, error_body
from uniad.service.routers import frames, health, metrics, models, state, streams, viewer
from uniad.service.schemas import ErrorPublic, FrameMeta
from uniad.service.settings import Settings

#: Error codes of plain HTTP errors (unknown route, wrong method, ...).
_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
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
                    # FastAPI's HTTPException: its body parser re-raises it as it is (any other
                    # exception while reading a JSON body would become its generic 400)
                    raise HTTPException(413, self._message(f"at least {seen} bytes"))
            return message

        await self.app(scope, limited_receive, send)


#: Methods a cross-site page may send without the service's consent (no state changes).
_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: Host names of a loopback service; UNIAD_HOST is added unless it is a wildcard address.
_LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "[::1]")
_WILDCARD_BINDS = frozenset({"0.0.0.0", "::", "[::]"})
_DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}


def allowed_hosts(settings: Settings) -> list[str]:
    """``UNIAD_ALLOWED_HOSTS``, or by default the loopback names and the configured host."""
    if settings.allowed_hosts is not None:
        return list(settings.allowed_hosts)
    hosts = list(_LOOPBACK_HOSTS)
    host = settings.host.lower()
    if host not in _WILDCARD_BINDS:
        host = f"[{host}]" if ":" in host and not host.startswith("[") else host
        if host not in hosts:
            hosts.append(host)
    return hosts


def _same_origin(origin: str, scheme: str, host: str) -> bool:
    """Whether ``Origin: origin`` names the scheme, host and port this request was sent to."""
    try:
        o, h = urlsplit(origin), urlsplit(f"//{host}")
        return (
            o.scheme == scheme
            and not o.path
            and o.hostname is not None
            and o.hostname == h.hostname
            and (o.port or _DEFAULT_PORTS.get(o.scheme)) == (h.port or _DEFAULT_PORTS.get(scheme))
        )
    except ValueError:  # a malformed port
        return False


async def _discard(message: Message) -> None:
    return None


class HostOriginMiddleware:
    """400 ``bad_host`` unless the Host header is one of ``hosts`` (starlette's
    ``TrustedHostMiddleware`` matching: exact names, ``*.example.com``, ``*``), so that a page
    of another site cannot reach a loopback service through DNS rebinding; 403
    ``cross_origin`` for a POST / PUT / DELETE whose ``Origin`` header is neither the service's
    own origin nor one of ``origins``: a browser page of another site cannot submit frames,
    calibrations or snapshots (CSRF), with or without an API key. Requests without ``Origin``
    (curl, the Python clients) are not browsers' cross-site requests and pass.
    """

    def __init__(self, app: ASGIApp, hosts: list[str], origins: list[str], on_reject: Any) -> None:
        self.app = app
        self.hosts = hosts
        self.origins = {o.lower().rstrip("/") for o in origins}
        self.any_origin = "*" in self.origins
        self.on_reject = on_reject
        self._host_check = TrustedHostMiddleware(self._host_ok, hosts, www_redirect=False)

    @staticmethod
    async def _host_ok(scope: Scope, receive: Receive, send: Send) -> None:
        scope["uniad.host_ok"] = True

    def _origin_ok(self, scope: Scope, headers: Headers) -> bool:
        origin = headers.get("origin")
        if origin is None:
            return True
        origin = origin.strip().lower().rstrip("/")
        if self.any_origin or origin in self.origins:
            return True
        return _same_origin(origin, scope.get("scheme", "http"), headers.get("host", ""))

    async def _reject(
        self, scope: Scope, receive: Receive, send: Send, status: int, code: str, message: str
    ) -> None:
        self.on_reject(status, code)
        await JSONResponse(error_body(code, message), status_code=status)(scope, receive, send)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        await self._host_check(scope, receive, _discard)
        headers = Headers(scope=scope)
        if not scope.pop("uniad.host_ok", False):
            host = headers.get("host")
            await self._reject(
                scope, receive, send, 400, "bad_host",
                f"Host header {host!r} is not a name of this service (allowed: "
                f"{', '.join(self.hosts)}); reach it by one of those names, or start it with "
                "UNIAD_ALLOWED_HOSTS listing the names clients use",
            )  # fmt: skip
            return
        if scope["method"] not in _SAFE_METHODS and not self._origin_ok(scope, headers):
            await self._reject(
                scope, receive, send, 403, "cross_origin",
                f"{scope['method']} from a page of origin {headers.get('origin')!r} refused "
                "(cross-site request protection): browsers may send POST, PUT and DELETE only "
                "from the service's own pages or from an origin listed in UNIAD_ALLOWED_ORIGINS",
            )  # fmt: skip
            return
        await self.app(scope, receive, send)


#: Methods probed for a 405's ``Allow`` header.
_METHODS = ("GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS")


def _allowed_methods(request: Request) -> list[str]:
    """The methods some route serves on the request's path (a 405's ``Allow``; starlette
    names only the methods of the first route whose path matched)."""
    routes = request.app.router.routes
    path, root = request.scope["path"], request.scope.get("root_path", "")
    allowed = []
    for method in _METHODS:
        probe = {"type": "http", "path": path, "root_path": root, "method": method, "headers": []}
        if any(route.matches(probe)[0] is Match.FULL for route in routes):
            allowed.append(method)
    return allowed


def _error_content() -> dict[str, Any]:
    return {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorPublic"}}}


class RequestMetricsMiddleware:
    """Counts every request by route and status and times it (a pure ASGI middleware:
    starlette's ``BaseHTTPMiddleware`` would run the body reads in a task group, and an error
    raised while reading, such as the body limit's 413, would reach the routes wrapped in an
    ``ExceptionGroup``, which FastAPI's body parser turns into its generic 400)."""

    def __init__(self, app: ASGIApp, metrics: Any) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500  # an exception without an answer

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(transport="http", route=route, status=str(status)).inc()
            self.metrics.request_seconds.labels(transport="http", route=route).observe(
                time.perf_counter() - t0
            )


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
        # the schema and docs pages are added below, behind the API key when one is set
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
        responses={
            401: {"model": ErrorPublic, "description": "missing or wrong X-API-Key"},
            413: {"model": ErrorPublic, "description": "payload too large"},
            422: {"model": ErrorPublic, "description": "schema violation"},
            503: {"model": ErrorPublic, "description": "overloaded or not ready (Retry-After)"},
        },
    )
    app.state.settings = settings
    app.state.engine = engine
    metrics_ = engine.metrics

    def reject_413() -> None:
        metrics_.error("http", "payload_too_large")
        metrics_.requests.labels(transport="http", route="body_limit", status="413").inc()

    app.add_middleware(RequestMetricsMiddleware, metrics=metrics_)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, on_reject=reject_413)

    def reject_peer(status: int, code: str) -> None:
        metrics_.error("http", code)
        metrics_.requests.labels(transport="http", route="host_origin", status=str(status)).inc()

    app.add_middleware(
        HostOriginMiddleware,
        hosts=allowed_hosts(settings),
        origins=settings.allowed_origins,
        on_reject=reject_peer,
    )  # outermost: a foreign Host or Origin is refused before the body is read

    def error_response(
        status: int, code: str, message: str, headers: dict | None = None
    ) -> JSONResponse:
        metrics_.error("http", code)
        return JSONResponse(error_body(code, message), status_code=status, headers=headers)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, e: ServiceError) -> JSONResponse:
        headers = dict(e.headers)
        if e.status == 500:  # a bug inside a job: close as the handler below does
            headers["Connection"] = "close"
        return error_response(e.status, e.code, e.message, headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError) -> JSONResponse:
        parts = []
        for err in e.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()))
            msg = err.get("msg")
            detail = (err.get("ctx") or {}).get("error")
            if err.get("type") == "json_invalid" and detail:
                msg = f"{msg}: {detail}"
            parts.append(f"{loc}: {msg}")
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
        headers = dict(getattr(e, "headers", None) or {})
        if e.status_code == 405:
            allowed = _allowed_methods(request)
            headers["Allow"] = ", ".join(allowed)
            message = (
                f"method {request.method} is not allowed on {request.url.path}; "
                f"use {', '.join(allowed)} (see /docs)"
            )
        return error_response(e.status_code, code, message, headers or None)

    @app.exception_handler(ClientDisconnect)
    async def client_disconnect(request: Request, e: ClientDisconnect) -> Response:
        # The client went away, or the server closed a request whose body stalled (408,
        # UNIAD_BODY_TIMEOUT_S): nobody reads this answer.
        return Response(status_code=400)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, e: Exception) -> JSONResponse:
        # No input should get here (every bad input has its 4xx); uvicorn logs the traceback.
        # ``Connection: close``: the server closes this connection after the answer, and says so,
        # so that a keep-alive client reconnects instead of failing on a reset connection.
        return error_response(
            500,
            "internal_error",
            "the service failed on this request (a bug; its log has the details); "
            "retry, and report it if it persists",
            headers={"Connection": "close"},
        )

    # The schema and its documentation pages: behind the API key when one is set (with a key,
    # browse them from a key-less local instance, or fetch /openapi.json with X-API-Key).
    @app.get("/openapi.json", include_in_schema=False, dependencies=ApiKey)
    def openapi_json() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False, dependencies=ApiKey)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title=f"{app.title} - Swagger UI",
            oauth2_redirect_url="/docs/oauth2-redirect",
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False, dependencies=ApiKey)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False, dependencies=ApiKey)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url="/openapi.json", title=f"{app.title} - ReDoc")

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
        # answers of the middleware, which no route declares
        for item in schema.get("paths", {}).values():
            for method, op in item.items():
                responses = op.setdefault("responses", {})
                responses.setdefault(
                    "400",
                    {"description": "bad Host header (UNIAD_ALLOWED_HOSTS)", "content": _error_content()},
                )  # fmt: skip
                if method.upper() not in _SAFE_METHODS:
                    responses.setdefault(
                        "403",
                        {
                            "description": "a browser page of another origin "
                            "(UNIAD_ALLOWED_ORIGINS)",
                            "content": _error_content(),
                        },
                    )
                if "requestBody" in op:
                    responses.setdefault(
                        "408",
                        {
                            "description": "the body did not arrive in time "
                            "(UNIAD_BODY_TIMEOUT_S); the connection is closed",
                            "content": _error_content(),
                        },
                    )
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app

"""The service's error type and the ``{"error": {"code", "message"}}`` body shared by HTTP and zenoh.

Status codes (docs/ARCHITECTURE.md, Service contract): 400 bad or missing image or meta (and
``bad_host``: a Host header not in UNIAD_ALLOWED_HOSTS), 401 missing or wrong API key, 403
``cross_origin`` (a browser's POST/PUT/DELETE from another origin), 404 unknown stream, 405 a
method the path does not serve (with a complete ``Allow``), 408 ``request_timeout`` (the body
did not arrive within UNIAD_BODY_TIMEOUT_S), 409 a timestamp not after the stream's last one,
413 payload too large, 422 schema violation (JSON that does not parse or nests too deep
included), 503 overloaded / not ready (with Retry-After). A 500 ``internal_error`` is a bug:
it names no internals and carries ``Connection: close``.
"""

from __future__ import annotations

from typing import Any

#: HTTP status of the runtime's ``FrameError`` codes; codes not listed are 400 (bad input).
FRAME_ERROR_STATUS: dict[str, int] = {
    "non_monotonic_timestamp": 409,
    "bad_state": 400,
}


class ServiceError(Exception):
    """An answer other than a result: HTTP status, a stable code and a message that says the fix."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers or {}

    def to_json(self) -> dict[str, Any]:
        """The wire form ``{"error": {"code": str, "message": str}}``."""
        return error_body(self.code, self.message)


def error_body(code: str, message: str) -> dict[str, Any]:
    return {"error": {"code": code, "message": message}}


def unknown_stream(stream_id: str) -> ServiceError:
    return ServiceError(
        404,
        "unknown_stream",
        f"stream {stream_id!r} is not registered (or expired); register it first with "
        f"PUT /v1/streams/{stream_id} and its camera calibration",
    )


def overloaded(message: str, retry_after_s: int) -> ServiceError:
    return ServiceError(
        503,
        "overloaded",
        message + f"; retry after {retry_after_s} s",
        headers={"Retry-After": str(retry_after_s)},
    )

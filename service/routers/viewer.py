"""The web viewer: ``/viewer`` (page + script) and the images it polls.

``GET /v1/streams/{id}/bev.png`` renders the stream's latest result with ``uniad.render``
(cached per stream until the next frame); ``GET /v1/streams/{id}/cameras/{camera}`` returns
the camera image of the latest frame as it was sent, while the engine's last-frame image cache
(``UNIAD_IMAGE_CACHE_BYTES``) still holds it. The page and its script carry no data and
are open; the data endpoints need the API key when one is set (the page asks for it).
"""

from __future__ import annotations

import threading
from importlib import resources
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from fastapi.responses import HTMLResponse

from uniad.conventions import CAMERAS
from uniad.runtime.validation import image_media_type
from uniad.service.deps import ApiKey, EngineDep, StreamId
from uniad.service.errors import ServiceError
from uniad.service.schemas import ErrorPublic

page_router = APIRouter(tags=["viewer"])
data_router = APIRouter(prefix="/v1/streams", tags=["viewer"], dependencies=ApiKey)

_cache_lock = threading.Lock()


def _static(name: str) -> str:
    return resources.files("uniad.service.static").joinpath(name).read_text(encoding="utf-8")


#: The page loads only its own script, styles inline, images as blob: URLs, and data from this
#: service; it cannot be framed by another site and sends no Referer.
_PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob:; "
    "style-src 'self' 'unsafe-inline'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
}


@page_router.get("/viewer", response_class=HTMLResponse)
def viewer_page() -> HTMLResponse:
    """The viewer page: pick a stream, see its BEV and camera images update live. It takes the
    API key only from its key field (never from the URL) and sends it as ``X-API-Key``."""
    return HTMLResponse(_static("viewer.html"), headers=_PAGE_HEADERS)


@page_router.get("/viewer/viewer.js", response_class=Response, include_in_schema=False)
def viewer_script() -> Response:
    return Response(_static("viewer.js"), media_type="text/javascript", headers=_PAGE_HEADERS)


@data_router.get(
    "/{stream_id}/bev.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "BEV rendering, forward up"},
        404: {"model": ErrorPublic, "description": "unknown stream"},
    },
)
def get_bev(
    stream_id: StreamId,
    request: Request,
    engine: EngineDep,
    size: Annotated[int, Query(ge=64, le=2048, description="image side in pixels")] = 512,
) -> Response:
    """The latest result of the stream drawn as a BEV image (tracks, forecasts, occupancy, plan)."""
    from uniad.render import encode_png, render_bev

    version, result, _ = engine.latest(stream_id)
    cache: dict = request.app.state.__dict__.setdefault("bev_cache", {})
    key = (stream_id, size)
    with _cache_lock:
        hit = cache.get(key)
    if hit is not None and hit[0] == version:
        png = hit[1]
    else:
        png = encode_png(render_bev(result, size=size, title=f"stream {stream_id}"))
        with _cache_lock:
            if len(cache) >= 64:  # a bounded cache: drop the oldest rendering
                cache.pop(next(iter(cache)))
            cache[key] = (version, png)
    return Response(
        png,
        media_type="image/png",
        headers={"Cache-Control": "no-store", "X-Frame-Version": str(version)},
    )


@data_router.get(
    "/{stream_id}/cameras/{camera}",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}, "image/png": {}}},
        404: {
            "model": ErrorPublic,
            "description": "unknown stream / camera (unknown_stream, unknown_camera), or no "
            "image (no_frame): no frame yet, or the images of the latest frame were dropped "
            "from the last-frame image cache (UNIAD_IMAGE_CACHE_BYTES)",
        },
    },
)
def get_camera_image(
    stream_id: StreamId,
    camera: Annotated[str, Path(description="camera name, e.g. CAM_FRONT")],
    engine: EngineDep,
) -> Response:
    """The camera image of the stream's latest frame, exactly as it was sent.

    The service keeps the latest frame's images of the streams updated most recently, within
    ``UNIAD_IMAGE_CACHE_BYTES`` over all streams (64 MiB by default; 0 keeps none); a stream
    whose images were dropped answers 404 ``no_frame`` until its next frame."""
    if camera not in CAMERAS:
        raise ServiceError(
            404,
            "unknown_camera",
            f"unknown camera {camera!r}; expected one of {', '.join(CAMERAS)}",
        )
    version, result, images = engine.latest(stream_id)
    data = images.get(camera)
    if data is None and result is None:
        raise ServiceError(
            404, "no_frame", f"stream {stream_id!r} has no frame yet; POST one to .../frames"
        )
    if data is None:
        raise ServiceError(
            404,
            "no_frame",
            f"stream {stream_id!r}: the images of its latest frame are no longer kept (the "
            "last-frame image cache, UNIAD_IMAGE_CACHE_BYTES, keeps the streams updated most "
            "recently); they come back with the stream's next frame, or raise the setting",
        )
    return Response(
        data,
        media_type=image_media_type(data) or "application/octet-stream",
        headers={"Cache-Control": "no-store", "X-Frame-Version": str(version)},
    )


router = APIRouter()
router.include_router(page_router)
router.include_router(data_router)

"""``POST /v1/streams/{id}/frames``: one multipart frame (six images + ``meta``) -> result.

The body is parsed here rather than by FastAPI so that a missing or extra camera, a non-image
part or a malformed ``meta`` gets the documented 400 (and a ``meta`` that is JSON but breaks
the schema a 422), never a generic error. ``meta`` may be a plain form field or a file part.
The body is read whole (it is bounded by ``UNIAD_MAX_BODY_BYTES``) and split by
``uniad.service.multipart`` (0.24 ms for six 1600 x 900 JPEGs, where the streaming form parser took 11).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError

from uniad.conventions import CAMERAS
from uniad.service import jsonsafe
from uniad.service.deps import ApiKey, EngineDep, SettingsDep, StreamId, await_job
from uniad.service.errors import ServiceError
from uniad.service.multipart import MultipartError, boundary_of, parse_multipart
from uniad.service.schemas import ErrorPublic, FrameMeta, ResultPublic

router = APIRouter(prefix="/v1/streams", tags=["frames"], dependencies=ApiKey)

_BINARY = {"type": "string", "format": "binary"}
_REQUEST_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": [*CAMERAS, "meta"],
                "properties": {
                    **{c: {**_BINARY, "description": f"{c} image, JPEG or PNG"} for c in CAMERAS},
                    "meta": {"$ref": "#/components/schemas/FrameMeta"},
                },
            },
            "encoding": {
                **{c: {"contentType": "image/jpeg, image/png"} for c in CAMERAS},
                "meta": {"contentType": "application/json"},
            },
        }
    },
}


def validation_message(e: ValidationError, what: str) -> str:
    parts = []
    for err in e.errors()[:5]:
        loc = ".".join(str(x) for x in err.get("loc", ())) or what
        parts.append(
            f"{what}.{loc}: {err.get('msg')}" if loc != what else f"{what}: {err.get('msg')}"
        )
    return "; ".join(parts)


def parse_meta(raw: bytes | str) -> FrameMeta:
    """JSON ``meta`` -> FrameMeta: 400 ``bad_meta`` if not a JSON object (or nested deeper than
    ``jsonsafe.MAX_DEPTH``), 422 if off-schema."""
    try:
        obj = jsonsafe.loads(raw)
    except jsonsafe.JSONError as e:
        raise ServiceError(
            400,
            "bad_meta",
            f"part 'meta' is not valid JSON ({e}); send a JSON object with "
            "timestamp, command and ego_pose",
        ) from None
    if not isinstance(obj, dict):
        raise ServiceError(
            400, "bad_meta", f"part 'meta' must be a JSON object, got {type(obj).__name__}"
        )
    try:
        return FrameMeta.model_validate(obj)
    except ValidationError as e:
        raise ServiceError(422, "invalid_meta", validation_message(e, "meta")) from None


def _find_status(e: BaseException, status: int) -> BaseException | None:
    """The exception with ``status_code == status`` in ``e`` or its exception groups, if any."""
    if getattr(e, "status_code", None) == status:
        return e
    for sub in getattr(e, "exceptions", ()):
        found = _find_status(sub, status)
        if found is not None:
            return found
    return None


async def read_frame(request: Request) -> tuple[dict[str, bytes], FrameMeta]:
    """The multipart body -> (camera -> encoded image bytes, meta)."""
    ctype = request.headers.get("content-type", "")
    if not ctype.lower().startswith("multipart/form-data"):
        raise ServiceError(
            400,
            "bad_request",
            f"content type {ctype or 'none'!r}: send multipart/form-data with "
            f"one image part per camera ({', '.join(CAMERAS)}) and a 'meta' part",
        )
    try:
        body = await request.body()  # bounded by the body-size limit (413 while reading)
    except Exception as e:
        too_large = _find_status(e, 413)
        if too_large is not None:
            raise too_large from None
        raise
    try:
        parts = parse_multipart(body, boundary_of(ctype), max_parts=2 * (len(CAMERAS) + 2))
    except MultipartError as e:
        raise ServiceError(400, "bad_request", f"malformed multipart body: {e}") from None
    images: dict[str, bytes] = {}
    meta_raw: bytes | None = None
    for part in parts:
        if part.name == "meta":
            meta_raw = part.data
        elif part.name in CAMERAS:
            if part.name in images:
                raise ServiceError(400, "bad_image", f"camera {part.name} is sent more than once")
            if part.filename is None:
                raise ServiceError(
                    400,
                    "bad_image",
                    f"part {part.name!r} must be a file part with the encoded image "
                    f"(curl: -F {part.name}=@front.jpg), not a text field",
                )
            images[part.name] = part.data
        else:  # the engine refuses the frame's unknown parts (``unknown_part``) with the rest
            images[part.name] = part.data
    if meta_raw is None:
        raise ServiceError(
            400,
            "missing_meta",
            "part 'meta' is missing; send JSON with timestamp (us), command and ego_pose",
        )
    meta = parse_meta(meta_raw)
    return images, meta


@router.post(
    "/{stream_id}/frames",
    response_model=ResultPublic,
    openapi_extra={"requestBody": _REQUEST_BODY},
    responses={
        400: {"model": ErrorPublic, "description": "bad or missing image or meta"},
        404: {"model": ErrorPublic, "description": "unknown stream"},
        409: {"model": ErrorPublic, "description": "timestamp not after the last one"},
        413: {"model": ErrorPublic, "description": "payload too large"},
        422: {"model": ErrorPublic, "description": "meta violates the schema"},
        503: {"model": ErrorPublic, "description": "overloaded (Retry-After)"},
    },
)
async def post_frame(
    stream_id: StreamId, request: Request, engine: EngineDep, settings: SettingsDep
) -> Any:
    """Run one frame of a registered stream; frames of a stream are processed in arrival order."""
    images, meta = await read_frame(request)
    result = await await_job(engine.submit_frame(stream_id, images, meta, "http"), settings)
    body = getattr(result, "body", None)  # rendered once by the engine (RenderedResult)
    if body is not None:
        return Response(body, media_type="application/json")
    return JSONResponse(result)

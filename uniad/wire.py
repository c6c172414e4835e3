"""What travels between clients and the service: the CBOR frame encoding, zenoh keys and configs.

Frame encoding (zenoh ``{prefix}/{stream_id}/frame`` puts and ``.../infer`` query payloads;
docs/SERVICE.md) -- one CBOR (RFC 8949) map::

    {
      "format": "uniad-frame",          # text, fixed
      "version": 1,                     # int
      "timestamp": 1533151603547590,    # int, microseconds
      "command": "straight",            # "left" | "right" | "straight"
      "ego_pose": {"translation": [x, y, z], "rotation": [w, x, y, z]},
      "images": {"CAM_FRONT": h'ffd8...', ...},   # six byte strings, JPEG or PNG as encoded
      # optional, as in the HTTP meta part:
      "reset": false, "scene": "scene-0001", "cameras": {...calibration...},
      "include_map": false, "include_occupancy": true,
      "request_id": "8f14e45f..."         # client-chosen, 1-128 characters, echoed in the result
    }

Everything except ``format``, ``version`` and ``images`` is exactly the HTTP ``meta`` JSON, so
both transports validate the same ``FrameMeta``. Results, calibrations, statuses and error
objects travel as UTF-8 JSON. Error objects are ``{"error": {"code", "message"}}`` plus, over
zenoh, ``status`` (the HTTP status of the same error), ``stream_id``, ``source`` (the verb that
failed), ``timestamp`` and ``request_id`` (of the frame, if known) so that a subscriber can match
them to what it sent.

Masks (occupancy, map) use one run-length encoding (``encoding: "rle"``): the binary array is
flattened row-major (C order) over its shape (``[T, H, W]`` for occupancy, ``[H, W]`` for a map
mask) and ``data`` lists the lengths of alternating runs, **starting with a run of zeros** (which
is 0 when the first cell is occupied). The run lengths sum to the number of cells.
``rle_decode(rle_encode(m), m.shape)`` returns ``m``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cbor2
import cv2
import numpy as np

#: ``proto/host:port`` as zenoh locators spell them (IPv6 hosts in brackets).
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")
FRAME_FORMAT = "uniad-frame"
FRAME_VERSION = 1

#: Verbs under ``{prefix}/{stream_id}/``: calibration (put / get-with-payload / delete),
#: frame (put), result (published by the service), infer, state, status (queryables).
VERBS = ("calibration", "frame", "result", "infer", "state", "status")


class ClientError(Exception):
    """The service answered with an error object (or not at all).

    ``status`` is the HTTP status (over zenoh: the status the same error has over HTTP, or None),
    ``code`` and ``message`` those of ``{"error": {"code", "message"}}``.
    """

    def __init__(
        self, code: str, message: str, status: int | None = None, retry_after: float | None = None
    ):
        super().__init__(f"{code}: {message}" + (f" (HTTP {status})" if status else ""))
        self.code = code
        self.message = message
        self.status = status
        self.retry_after = retry_after


def encode_image(image: bytes | np.ndarray, quality: int = 90) -> bytes:
    """JPEG/PNG bytes pass through unchanged; an (H, W, 3) uint8 RGB array is JPEG-encoded."""
    if isinstance(image, bytes | bytearray | memoryview):
        return bytes(image)
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(
            f"an image array must be (H, W, 3) uint8 RGB, got {arr.shape} {arr.dtype}; "
            "or pass the JPEG/PNG bytes"
        )
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(arr, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError(f"could not JPEG-encode an image of shape {arr.shape}")
    return buf.tobytes()


def encode_images(images: Mapping[str, bytes | np.ndarray]) -> dict[str, bytes]:
    """camera -> JPEG/PNG bytes (arrays are encoded with :func:`encode_image`)."""
    return {str(cam): encode_image(img) for cam, img in images.items()}


def encode_frame(images: Mapping[str, bytes | np.ndarray], meta: Mapping[str, Any]) -> bytes:
    """Six camera images and the meta fields -> the CBOR frame (see the module docstring)."""
    body = {k: v for k, v in meta.items() if k not in ("format", "version", "images")}
    body = json.loads(json.dumps(body))  # plain JSON types (numpy scalars and arrays refused)
    return cbor2.dumps(
        {"format": FRAME_FORMAT, "version": FRAME_VERSION, **body, "images": encode_images(images)}
    )


def decode_frame(payload: bytes) -> tuple[dict[str, bytes], dict[str, Any]]:
    """CBOR frame -> (camera -> encoded image bytes, meta dict); ``ValueError`` says what is wrong."""
    try:
        obj = cbor2.loads(payload)
    except Exception as e:
        raise ValueError(
            f"frame payload is not CBOR ({type(e).__name__}: {e}); encode it with uniad.wire.encode_frame"
        ) from None
    if not isinstance(obj, dict):
        raise ValueError(f"frame payload must be a CBOR map, got {type(obj).__name__}")
    if obj.get("format") != FRAME_FORMAT or obj.get("version") != FRAME_VERSION:
        raise ValueError(
            f"frame payload has format {obj.get('format')!r} version {obj.get('version')!r}; "
            f"expected {FRAME_FORMAT!r} version {FRAME_VERSION}"
        )
    images = obj.get("images")
    if not isinstance(images, dict) or not all(
        isinstance(k, str) and isinstance(v, bytes) for k, v in images.items()
    ):
        raise ValueError(
            "frame payload needs 'images': a map of camera name -> JPEG/PNG byte string"
        )
    meta = {k: v for k, v in obj.items() if k not in ("format", "version", "images")}
    return dict(images), meta


def error_object(
    code: str,
    message: str,
    stream_id: str | None = None,
    source: str | None = None,
    timestamp: int | None = None,
    status: int | None = None,
    request_id: str | None = None,
) -> dict[str, Any]:
    """The zenoh error object: ``{"error": {"code", "message"}}`` with where it came from,
    ``status`` (the HTTP status the same error has) and the frame's ``request_id`` if it had one."""
    out: dict[str, Any] = {"error": {"code": code, "message": message}}
    if status is not None:
        out["status"] = status
    if stream_id is not None:
        out["stream_id"] = stream_id
    if source is not None:
        out["source"] = source
    if timestamp is not None:
        out["timestamp"] = timestamp
    if request_id is not None:
        out["request_id"] = request_id
    return out


def dumps_json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode("utf-8")


def key(prefix: str, stream_id: str, verb: str) -> str:
    """``{prefix}/{stream_id}/{verb}``."""
    if verb not in VERBS:
        raise ValueError(f"unknown verb {verb!r}; expected one of {', '.join(VERBS)}")
    return f"{prefix}/{stream_id}/{verb}"


def zenoh_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    *,
    mode: str = "peer",
    user: str | None = None,
    password: str | None = None,
    auth_file: str | Path | None = None,
    tls_root_ca: str | Path | None = None,
    tls_cert: str | Path | None = None,
    tls_key: str | Path | None = None,
    access_control: Mapping[str, Any] | str | None = None,
    max_message_bytes: int | None = None,
) -> Any:
    """A zenoh config that stays on the given endpoints: multicast and gossip scouting off.

    Network rule of this project: nothing leaves loopback unless the endpoints say so.

    Access control, all zenoh's own mechanisms (off unless given):

    - ``user`` / ``password``: this session's credentials (``transport/auth/usrpwd``), presented
      on the links it opens; ``auth_file``: the dictionary (``user:password`` lines) against which
      the links it accepts are authenticated: a peer without a matching login gets no session.
      Zenoh 1.x requires both ends to agree: a peer with credentials cannot open a link to a
      listener without a dictionary either.
    - ``tls_root_ca`` / ``tls_cert`` / ``tls_key`` (PEM files, ``transport/link/tls``) for
      ``tls/HOST:PORT`` endpoints: the certificate and key serve both the links this session
      accepts and those it opens; with all three, client certificates signed by the root CA are
      required (mTLS) and the peer's certificate common name is known to the access control.
    - ``max_message_bytes``: the largest message this session receives
      (``transport/link/rx/max_message_size``; zenoh's default is 1 GiB).
    - ``access_control``: zenoh's ``access_control`` object (``enabled``, ``default_permission``,
      ``rules``, ``subjects``, ``policies``), as a mapping or JSON5 text.
    """
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    if password is not None and not user:
        raise ValueError("a zenoh password needs a user name too (user=...)")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    if max_message_bytes is not None:  # zenoh drops larger messages while receiving them
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(int(max_message_bytes)))
    usrpwd: dict[str, str] = {}
    if user:
        usrpwd["user"] = user
        usrpwd["password"] = password or ""
    if auth_file is not None:
        usrpwd["dictionary_file"] = str(auth_file)
    if usrpwd:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    tls: dict[str, Any] = {}
    if tls_root_ca is not None:
        tls["root_ca_certificate"] = str(tls_root_ca)
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("a TLS certificate needs its private key and the other way round")
    if tls_cert is not None and tls_key is not None:
        tls.update(
            listen_certificate=str(tls_cert),
            listen_private_key=str(tls_key),
            connect_certificate=str(tls_cert),
            connect_private_key=str(tls_key),
        )
        if tls_root_ca is not None:
            tls["enable_mtls"] = True
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if access_control is not None:
        text = access_control if isinstance(access_control, str) else json.dumps(access_control)
        conf.insert_json5("access_control", text)
    return conf


def check_endpoint(value: str) -> str:
    """Return ``value`` if it is a zenoh endpoint ``proto/host:port``; raise ValueError otherwise."""
    m = _ENDPOINT_RE.match(value.strip())
    if not m:
        raise ValueError(
            f"invalid zenoh endpoint {value!r}: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447"
        )
    port = int(m.group(3))
    if not 0 <= port <= 65535:
        raise ValueError(f"invalid port {port} in zenoh endpoint {value!r}: expected 0..65535")
    return value.strip()


def rle_encode(mask: np.ndarray) -> list[int]:
    """Run lengths of a binary array, row-major, alternating, starting with zeros."""
    flat = np.asarray(mask, dtype=bool).ravel()
    if flat.size == 0:
        return []
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat[0]:
        runs = [0, *runs]
    return [int(r) for r in runs]


def rle_decode(runs: list[int], shape: tuple[int, ...] | list[int]) -> np.ndarray:
    """Inverse of :func:`rle_encode`: bool array of ``shape``; raises if the runs do not fit."""
    n = int(np.prod(shape))
    r = np.asarray(runs, dtype=np.int64)
    if np.any(r < 0) or int(r.sum()) != n:
        raise ValueError(
            f"run lengths sum to {int(r.sum())}, the shape {list(shape)} has {n} cells"
        )
    values = (np.arange(len(r)) % 2).astype(bool)
    return np.repeat(values, r).reshape(tuple(shape))

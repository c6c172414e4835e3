"""A typed HTTP client of one stream of the service (httpx), same interface as the zenoh client.

::

    with HttpClient("http://127.0.0.1:8000", "car-1") as c:
        c.register_stream(calibration)                  # {camera: {intrinsic, translation, rotation}}
        result = c.send_frame(images, meta)             # images: {camera: JPEG/PNG bytes or RGB array}
        blob = c.get_state(); c.put_state(blob)

Errors of the service raise :class:`uniad.wire.ClientError` with the HTTP status, the error
code and its message.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import httpx
import numpy as np

from uniad.wire import ClientError, encode_images


def calibration_json(calibration: Mapping[str, Any]) -> dict[str, Any]:
    """camera -> calibration (dicts, ``uniad.conventions.Camera`` or runtime CameraCalibration)
    -> the JSON body ``{"cameras": {name: {intrinsic, translation, rotation}}}``."""
    cams = (
        calibration.get("cameras", calibration) if isinstance(calibration, Mapping) else calibration
    )
    out = {}
    for name, cam in cams.items():
        if hasattr(cam, "to_json"):
            cam = cam.to_json()
        out[str(name)] = {
            k: np.asarray(cam[k], dtype=np.float64).tolist()
            for k in ("intrinsic", "translation", "rotation")
        }
    return {"cameras": out}


def _raise_for_error(r: httpx.Response) -> None:
    if r.is_success:
        return
    try:
        err = r.json()["error"]
        code, message = str(err["code"]), str(err["message"])
    except Exception:
        code, message = f"http_{r.status_code}", r.text[:500]
    retry = r.headers.get("Retry-After")
    raise ClientError(
        code, message, status=r.status_code, retry_after=float(retry) if retry else None
    )


class HttpClient:
    """One stream of the service over HTTP. ``api_key``: sent as ``X-API-Key`` when given."""

    def __init__(
        self,
        base_url: str,
        stream_id: str,
        api_key: str | None = None,
        timeout_s: float = 120.0,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.stream_id = stream_id
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)
        self._path = f"/v1/streams/{stream_id}"

    def register_stream(self, calibration: Mapping[str, Any]) -> dict[str, Any]:
        """PUT the six cameras' calibration; -> stream status (``created`` true if it is new)."""
        r = self._http.put(self._path, json=calibration_json(calibration))
        _raise_for_error(r)
        return r.json()

    def send_frame(
        self, images: Mapping[str, bytes | np.ndarray], meta: Mapping[str, Any]
    ) -> dict[str, Any]:
        """POST one frame: six images (JPEG/PNG bytes sent as they are, RGB arrays as JPEG) and
        the meta JSON (timestamp, command, ego_pose, optional reset / cameras / include_map /
        include_occupancy) -> the result dict."""
        import json

        files = []
        for cam, data in encode_images(images).items():
            png = data.startswith(b"\x89PNG")
            files.append(
                (
                    cam,
                    (f"{cam}.{'png' if png else 'jpg'}", data, f"image/{'png' if png else 'jpeg'}"),
                )
            )
        r = self._http.post(
            f"{self._path}/frames", files=files, data={"meta": json.dumps(dict(meta))}
        )
        _raise_for_error(r)
        return r.json()

    def status(self) -> dict[str, Any]:
        r = self._http.get(self._path)
        _raise_for_error(r)
        return r.json()

    def get_state(self) -> bytes:
        """The stream's state snapshot (bytes)."""
        r = self._http.get(f"{self._path}/state")
        _raise_for_error(r)
        return r.content

    def put_state(self, blob: bytes) -> dict[str, Any]:
        """Restore the stream (creating it if needed) from a snapshot."""
        r = self._http.put(
            f"{self._path}/state",
            content=blob,
            headers={"Content-Type": "application/octet-stream"},
        )
        _raise_for_error(r)
        return r.json()

    def delete_stream(self) -> dict[str, Any]:
        r = self._http.delete(self._path)
        _raise_for_error(r)
        return r.json()

    def models(self) -> dict[str, Any]:
        r = self._http.get("/v1/models")
        _raise_for_error(r)
        return r.json()

    def close(self) -> None:
        """Close the connection pool (the stream stays registered on the service)."""
        self._http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

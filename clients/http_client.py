"""A typed HTTP client of one stream of the service (httpx), same interface as the zenoh client.

::

    with HttpClient("http://127.0.0.1:8000", "car-1") as c:
        c.register_stream(calibration)                  # {camera: {intrinsic, translation, rotation}}
        result = c.send_frame(images, meta)             # images: {camera: JPEG/PNG bytes or RGB array}
        blob = c.get_state(); c.put_state(blob)

Errors of the service raise :class:`uniad.wire.ClientError` with the HTTP status, the error
code and its message.

Cluster (docs/SCALING.md): ``HttpClient([url_a, url_b, ...], "car-1", retry_s=30)`` sends to
the first worker and, when a worker cannot be reached or answers that the stream is moving
(``uniad.clients.retry``), sends the same request again -- to the next URL when the connection
failed -- for up to ``retry_s`` seconds. A retried frame keeps its timestamp and meta, so the
cluster answers it once.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import httpx
import numpy as np

from uniad.clients.retry import with_retry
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
    """One stream of the service over HTTP. ``api_key``: sent as ``X-API-Key`` when given.

    ``base_url``: one URL, or several workers of a cluster (tried in turn); ``retry_s``: how
    long to retry a request whose worker is unreachable or whose stream is moving (0: never).
    """

    def __init__(
        self,
        base_url: str | list[str],
        stream_id: str,
        api_key: str | None = None,
        timeout_s: float = 120.0,
        retry_s: float = 0.0,
    ) -> None:
        urls = [base_url] if isinstance(base_url, str) else list(base_url)
        if not urls:
            raise ValueError("HttpClient needs at least one base URL")
        self.urls = [u.rstrip("/") for u in urls]
        self._at = 0
        self.base_url = self.urls[0]
        self.stream_id = stream_id
        self.retry_s = float(retry_s)
        #: requests sent again (connection failures and retryable errors), for reports
        self.retries = 0
        headers = {"X-API-Key": api_key} if api_key else {}
        # base_url: relative paths go to the first worker; requests name the current one
        self._http = httpx.Client(base_url=self.urls[0], headers=headers, timeout=timeout_s)
        self._path = f"/v1/streams/{stream_id}"

    def _request(self, method: str, path: str, **kwargs: object) -> httpx.Response:
        """One request to the current worker, retried as the class docstring says; raises
        ``ClientError`` for an error answer (``unreachable`` when no worker answered)."""

        def once() -> httpx.Response:
            try:
                r = self._http.request(method, self.base_url + path, **kwargs)  # type: ignore[arg-type]
            except httpx.TransportError as e:
                raise ClientError(
                    "unreachable", f"{self.base_url}: {type(e).__name__}: {e}"
                ) from None
            _raise_for_error(r)
            return r

        def next_worker(e: ClientError) -> None:
            self.retries += 1
            if e.code == "unreachable" and len(self.urls) > 1:
                self._at = (self._at + 1) % len(self.urls)
                self.base_url = self.urls[self._at]

        return with_retry(once, self.retry_s, on_retry=next_worker)

    def register_stream(
        self, calibration: Mapping[str, Any], lidar: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """PUT the six cameras' calibration (and, for an official-conventions model, the
        stream's LiDAR extrinsic ``{"translation", "rotation"}``); -> stream status
        (``created`` true if it is new)."""
        body = calibration_json(calibration)
        if lidar is not None:
            body["lidar"] = {k: [float(v) for v in lidar[k]] for k in ("translation", "rotation")}
        return self._request("PUT", self._path, json=body).json()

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
        r = self._request(
            "POST", f"{self._path}/frames", files=files, data={"meta": json.dumps(dict(meta))}
        )
        return r.json()

    def status(self) -> dict[str, Any]:
        return self._request("GET", self._path).json()

    def get_state(self) -> bytes:
        """The stream's state snapshot (bytes)."""
        return self._request("GET", f"{self._path}/state").content

    def put_state(self, blob: bytes) -> dict[str, Any]:
        """Restore the stream (creating it if needed) from a snapshot."""
        r = self._request(
            "PUT",
            f"{self._path}/state",
            content=blob,
            headers={"Content-Type": "application/octet-stream"},
        )
        return r.json()

    def delete_stream(self) -> dict[str, Any]:
        return self._request("DELETE", self._path).json()

    def models(self) -> dict[str, Any]:
        return self._request("GET", "/v1/models").json()

    def close(self) -> None:
        """Close the connection pool (the stream stays registered on the service)."""
        self._http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

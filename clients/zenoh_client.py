"""A zenoh client of one stream of the service, with the interface of ``HttpClient``.

::

    with ZenohClient("tcp/127.0.0.1:7447", "car-1") as c:      # mode="infer" (queryable)
        c.register_stream(calibration)
        result = c.send_frame(images, meta)
        blob = c.get_state(); c.put_state(blob)

``mode="infer"`` sends each frame as a query to ``{prefix}/{id}/infer`` and takes the reply;
``mode="pubsub"`` puts it on ``{prefix}/{id}/frame`` and waits for the result (or error object)
with the same timestamp on ``{prefix}/{id}/result``. The session is a peer that connects to the
given endpoint(s) only: no listening, multicast and gossip scouting off. Frames use the CBOR
encoding of ``uniad.wire``.
"""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import zenoh

from uniad.clients.http_client import calibration_json
from uniad.wire import ClientError, dumps_json, encode_frame, key, zenoh_config

_JSON = zenoh.Encoding.APPLICATION_JSON
_OCTET = zenoh.Encoding.APPLICATION_OCTET_STREAM


def _error_from(payload: bytes) -> ClientError:
    try:
        obj = json.loads(payload)
        err = obj["error"]
        return ClientError(str(err["code"]), str(err["message"]), status=obj.get("status"))
    except Exception:
        return ClientError(
            "bad_reply", f"the service replied with an unreadable error: {payload[:200]!r}"
        )


class ZenohClient:
    """One stream of the service over zenoh (see the module docstring)."""

    def __init__(
        self,
        endpoint: str | list[str],
        stream_id: str,
        prefix: str = "uniad",
        mode: str = "infer",
        timeout_s: float = 120.0,
        connect_timeout_s: float = 10.0,
    ) -> None:
        if mode not in ("infer", "pubsub"):
            raise ValueError(f"mode must be 'infer' or 'pubsub', got {mode!r}")
        self.endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
        self.stream_id = stream_id
        self.prefix = prefix.strip("/")
        self.mode = mode
        self.timeout_s = timeout_s
        try:
            self.session = zenoh.open(zenoh_config(listen=[], connect=self.endpoints))
        except Exception as e:
            raise ClientError(
                "unreachable", f"cannot open a zenoh session to {self.endpoints}: {e}"
            ) from None
        self._results: queue.Queue[bytes] = queue.Queue()
        self._sub = None
        if mode == "pubsub":
            self._sub = self.session.declare_subscriber(
                key(self.prefix, stream_id, "result"),
                lambda s: self._results.put(s.payload.to_bytes()),
            )
        self._wait_for_service(connect_timeout_s)

    # --- plumbing -----------------------------------------------------------------------------
    def _key(self, verb: str) -> str:
        return key(self.prefix, self.stream_id, verb)

    def _wait_for_service(self, timeout_s: float) -> None:
        """Until a status query gets any reply: the link is up and our declarations are known."""
        deadline = time.monotonic() + timeout_s
        while True:
            for reply in self.session.get(self._key("status"), timeout=1.0):
                del reply
                return
            if time.monotonic() > deadline:
                self.close()
                raise ClientError(
                    "unreachable",
                    f"no UniAD service answers under {self.prefix}/ at {self.endpoints} within "
                    f"{timeout_s} s; is `uniad serve` running with --zenoh-listen there?",
                )
            time.sleep(0.1)

    def _query(self, verb: str, payload: bytes | None, encoding: Any = None) -> bytes:
        kwargs: dict[str, Any] = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = encoding
        for reply in self.session.get(self._key(verb), **kwargs):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise _error_from(reply.err.payload.to_bytes())
        raise ClientError(
            "timeout", f"no reply on {self._key(verb)} within {self.timeout_s} s", status=None
        )

    # --- the client interface -----------------------------------------------------------------
    def register_stream(self, calibration: Mapping[str, Any]) -> dict[str, Any]:
        """Register the calibration (a get with payload on ``.../calibration``, so it is confirmed;
        a plain put on that key works as well but answers only errors, on ``.../result``)."""
        body = dumps_json(calibration_json(calibration))
        return json.loads(self._query("calibration", body, _JSON))

    def send_frame(
        self, images: Mapping[str, bytes | np.ndarray], meta: Mapping[str, Any]
    ) -> dict[str, Any]:
        """One frame -> the result dict (``ClientError`` for an error object)."""
        payload = encode_frame(images, meta)
        if self.mode == "infer":
            return json.loads(self._query("infer", payload, _OCTET))
        ts = int(meta["timestamp"])
        # BLOCK: zenoh's default for puts (DROP) loses a frame when the transmission queue is
        # full, and a result would never come
        self.session.put(
            self._key("frame"),
            payload,
            encoding=_OCTET,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        deadline = time.monotonic() + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ClientError(
                    "timeout", f"no result for timestamp {ts} within {self.timeout_s} s"
                )
            try:
                obj = json.loads(self._results.get(timeout=left))
            except queue.Empty:
                continue
            if obj.get("timestamp") != ts:
                continue  # an older answer (e.g. of a timed-out frame)
            if "error" in obj:
                err = obj["error"]
                raise ClientError(str(err["code"]), str(err["message"]), status=obj.get("status"))
            return obj

    def status(self) -> dict[str, Any]:
        return json.loads(self._query("status", None))

    def get_state(self) -> bytes:
        return self._query("state", None)

    def put_state(self, blob: bytes) -> dict[str, Any]:
        if not blob:
            raise ValueError("put_state needs the non-empty bytes of get_state()")
        return json.loads(self._query("state", bytes(blob), _OCTET))

    def delete_stream(self) -> None:
        """End the stream (a zenoh delete on ``.../calibration``); returns once it is gone."""
        self.session.delete(self._key("calibration"))
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            try:
                self.status()
            except ClientError as e:
                if e.code == "unknown_stream":
                    return
                raise
            time.sleep(0.02)
        raise ClientError("timeout", f"stream {self.stream_id!r} still exists after delete")

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self.session is not None:
            self.session.close()
            self.session = None  # type: ignore[assignment]

    def __enter__(self) -> ZenohClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""A zenoh client of one stream of the service, with the interface of ``HttpClient``.

::

    with ZenohClient("tcp/127.0.0.1:7447", "car-1") as c:      # mode="infer" (queryable)
        c.register_stream(calibration)
        result = c.send_frame(images, meta)
        blob = c.get_state(); c.put_state(blob)

``mode="infer"`` sends each frame as a query to ``{prefix}/{id}/infer`` and takes the reply;
``mode="pubsub"`` puts it on ``{prefix}/{id}/frame`` and waits for the result (or error object)
that carries the frame's ``request_id`` on ``{prefix}/{id}/result``: every frame gets one (a
random 128-bit hex string unless the meta names one), and results of other requests -- older
ones, other clients', or forged ones another peer publishes -- are skipped. The session is a
peer (``session_mode="client"`` to go through a zenoh router) that connects to the given
endpoint(s) only: no listening, multicast and gossip scouting off. Frames use the CBOR encoding
of ``uniad.wire``.

A service with zenoh authentication (docs/SERVICE.md, "Security and limits") needs the
matching credentials: ``user`` / ``password`` (a line of its ``UNIAD_ZENOH_AUTH_FILE``) and/or,
for ``tls/`` endpoints, ``tls_root_ca`` (the CA that signed the service's certificate) with
``tls_cert`` / ``tls_key`` (a client certificate, where the service requires one).

Cluster (docs/SCALING.md): connect to the zenoh router with ``session_mode="client"``, and give
``retry_s`` > 0: a query that ends without any reply (its worker died or the stream is moving)
or with a retryable error (``uniad.clients.retry``) is sent again, unchanged -- a frame keeps
its timestamp and ``request_id`` -- for up to ``retry_s`` seconds (mode ``infer``).
"""

from __future__ import annotations

import json
import queue
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from uniad.clients.http_client import calibration_json
from uniad.clients.retry import with_retry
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
        *,
        user: str | None = None,
        password: str | None = None,
        tls_root_ca: str | Path | None = None,
        tls_cert: str | Path | None = None,
        tls_key: str | Path | None = None,
        session_mode: str = "peer",
        retry_s: float = 0.0,
    ) -> None:
        if mode not in ("infer", "pubsub"):
            raise ValueError(f"mode must be 'infer' or 'pubsub', got {mode!r}")
        if session_mode not in ("peer", "client"):
            raise ValueError(f"session_mode must be 'peer' or 'client', got {session_mode!r}")
        self.endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
        self.stream_id = stream_id
        self.prefix = prefix.strip("/")
        self.mode = mode
        self.timeout_s = timeout_s
        self.retry_s = float(retry_s)
        #: queries sent again (no reply, or a retryable error), for reports
        self.retries = 0
        self._credentials = bool(user) or tls_cert is not None
        conf = zenoh_config(
            listen=[],
            connect=self.endpoints,
            mode=session_mode,
            user=user,
            password=password,
            tls_root_ca=tls_root_ca,
            tls_cert=tls_cert,
            tls_key=tls_key,
        )
        try:
            self.session = zenoh.open(conf)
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
                linked = bool(list(self.session.info.peers_zid())) or bool(
                    list(self.session.info.routers_zid())
                )
                self.close()
                if linked:
                    why = (
                        f"a zenoh link is up but no UniAD service answers under {self.prefix}/ "
                        "(another prefix? or the service's access control denies these "
                        "credentials)"
                    )
                else:
                    why = (
                        "no zenoh link could be opened: `uniad serve` is not listening there, or "
                        "it refused the link because the credentials do not match its zenoh "
                        "authentication ("
                        + (
                            "wrong user/password or certificate"
                            if self._credentials
                            else "it may require user/password credentials or a client certificate"
                        )
                        + "; a client with credentials cannot connect to a service without "
                        "authentication either)"
                    )
                raise ClientError("unreachable", f"{self.endpoints} within {timeout_s} s: {why}")
            time.sleep(0.1)

    def _query(self, verb: str, payload: bytes | None, encoding: Any = None) -> bytes:
        kwargs: dict[str, Any] = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = encoding

        def once() -> bytes:
            t0 = time.monotonic()
            for reply in self.session.get(self._key(verb), **kwargs):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                raise _error_from(reply.err.payload.to_bytes())
            early = time.monotonic() - t0 < self.timeout_s
            raise ClientError(
                "no_reply" if self.retry_s > 0 and early else "timeout",
                f"no reply on {self._key(verb)} within {self.timeout_s} s"
                if not early
                else f"the query on {self._key(verb)} ended without a reply",
                status=None,
            )

        def count(_: ClientError) -> None:
            self.retries += 1

        return with_retry(once, self.retry_s, on_retry=count)

    # --- the client interface -----------------------------------------------------------------
    def register_stream(self, calibration: Mapping[str, Any]) -> dict[str, Any]:
        """Register the calibration (a get with payload on ``.../calibration``, so it is confirmed;
        a plain put on that key works as well but answers only errors, on ``.../result``)."""
        body = dumps_json(calibration_json(calibration))
        return json.loads(self._query("calibration", body, _JSON))

    def send_frame(
        self, images: Mapping[str, bytes | np.ndarray], meta: Mapping[str, Any]
    ) -> dict[str, Any]:
        """One frame -> the result dict (``ClientError`` for an error object). The meta's
        ``request_id`` (a fresh random one when it has none) comes back in the result."""
        rid = str(meta.get("request_id") or uuid.uuid4().hex)
        payload = encode_frame(images, {**meta, "request_id": rid})
        if self.mode == "infer":
            out = json.loads(self._query("infer", payload, _OCTET))
            if out.get("request_id") != rid:
                raise ClientError(
                    "bad_reply",
                    f"the reply carries request_id {out.get('request_id')!r}, not {rid!r}; "
                    "is the service older than this client?",
                )
            return out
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
                    "timeout", f"no result for request_id {rid} within {self.timeout_s} s"
                )
            try:
                obj = json.loads(self._results.get(timeout=left))
            except queue.Empty:
                continue
            except ValueError:
                continue  # not JSON: not the service's
            if not isinstance(obj, dict) or obj.get("request_id") != rid:
                continue  # another request's answer (older, another client's, or forged)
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

"""The zenoh side of the service: keys under ``{prefix}/{stream_id}/`` served by the shared engine.

=======================  ========================  ==============================================
key                      zenoh operation           answer
=======================  ========================  ==============================================
``.../calibration``      put (calibration JSON)    error object on ``.../result`` if it fails
``.../calibration``      get with JSON payload     reply: stream status JSON (or error object)
``.../calibration``      delete                    ends the stream
``.../frame``            put (CBOR frame)          result JSON (or error object) on ``.../result``
``.../infer``            get with CBOR payload     reply: result JSON; ``reply_err``: error object
``.../state``            get (no payload)          reply: state snapshot bytes
``.../state``            get with snapshot bytes   reply: restore status JSON (413 above
                                                   ``UNIAD_MAX_STATE_BYTES``, 400 ``bad_state``)
``.../status``           get                       reply: stream status JSON
=======================  ========================  ==============================================

The session is a peer with multicast and gossip scouting off, listening on the configured
endpoints (default ``tcp/127.0.0.1:7447``) and optionally connecting to others. Callbacks never
block: they validate, hand the work to the engine (``submit_*`` returns a future) and the reply
or publication happens in the engine's worker thread when the future completes.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import zenoh
from pydantic import ValidationError

from uniad.service import jsonsafe
from uniad.service.engine import INTERNAL_ERROR_MESSAGE, Engine
from uniad.service.errors import ServiceError
from uniad.service.routers.state import state_too_large
from uniad.service.schemas import (
    MAX_REQUEST_ID,
    STREAM_ID_RE,
    STREAM_ID_RULE,
    FrameMeta,
    StreamCreate,
)
from uniad.service.settings import Settings, is_loopback_endpoint, zenoh_usernames
from uniad.wire import decode_frame, dumps_json, error_object, key, zenoh_config

log = logging.getLogger("uniad.zenoh")
_STREAM_RE = STREAM_ID_RE  # the HTTP path grammar, anchored \A...\Z (fullmatch)
_JSON = zenoh.Encoding.APPLICATION_JSON
_OCTET = zenoh.Encoding.APPLICATION_OCTET_STREAM


def _validation_message(e: ValidationError, what: str) -> str:
    return "; ".join(
        f"{what}.{'.'.join(str(x) for x in err.get('loc', ()))}: {err.get('msg')}"
        for err in e.errors()[:5]
    )


class ZenohServer:
    """Declares the service's subscribers and queryables on one zenoh session."""

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self.prefix = settings.zenoh_prefix
        self.session: Any = None
        self._entities: list[Any] = []

    # --- life cycle ---------------------------------------------------------------------------
    def start(self) -> ZenohServer:
        conf = session_config(self.settings)
        try:
            self.session = zenoh.open(conf)
        except Exception as e:
            raise RuntimeError(
                f"could not open the zenoh session listening on {self.settings.zenoh_listen} "
                f"({e}); is the port in use (choose another with --zenoh-listen or --no-zenoh), "
                "or are the zenoh TLS / authentication files wrong?"
            ) from e
        p = self.prefix
        s = self.session
        self._entities = [
            s.declare_subscriber(f"{p}/*/calibration", self._on_calibration_sample),
            s.declare_queryable(f"{p}/*/calibration", self._on_calibration_query),
            s.declare_subscriber(f"{p}/*/frame", self._on_frame_sample),
            s.declare_queryable(f"{p}/*/infer", self._on_infer_query),
            s.declare_queryable(f"{p}/*/state", self._on_state_query),
            s.declare_queryable(f"{p}/*/status", self._on_status_query),
        ]
        cluster = self.engine.cluster
        if cluster is not None:  # requests other workers forward to this one (docs/SCALING.md)
            w = cluster.worker_prefix(cluster.worker_id)
            self._entities += [
                s.declare_queryable(f"{w}/*/calibration", self._on_calibration_query),
                s.declare_queryable(f"{w}/*/infer", self._on_infer_query),
                s.declare_queryable(f"{w}/*/state", self._on_state_query),
                s.declare_queryable(f"{w}/*/delete", self._on_delete_query),
            ]
        if self.settings.zenoh_mode == "client":
            log.info("zenoh client of %s, keys %s/*/...", self.settings.zenoh_connect, p)
        else:
            log.info("zenoh listening on %s, keys %s/*/...", self.settings.zenoh_listen, p)
        if not self.settings.zenoh_authenticated and not all(
            is_loopback_endpoint(e) for e in self.settings.zenoh_listen
        ):
            log.warning(
                "zenoh listens on %s without authentication: every zenoh peer can use every "
                "stream; set UNIAD_ZENOH_AUTH_FILE (docs/SERVICE.md, Security and limits)",
                self.settings.zenoh_listen,
            )
        return self

    def stop_accepting(self) -> None:
        """Undeclare the subscribers and queryables (the session stays open for replies)."""
        for ent in self._entities:
            try:
                ent.undeclare()
            except Exception:  # already gone with the session
                pass
        self._entities = []

    def close(self) -> None:
        self.stop_accepting()
        if self.session is not None:
            self.session.close()
            self.session = None

    # --- helpers ------------------------------------------------------------------------------
    def _stream_id(self, key_expr: Any) -> str:
        # {prefix}/{sid}/{verb}, or {prefix}/@cluster/{worker}/{sid}/{verb} (forwarded)
        parts = str(key_expr)[len(self.prefix) + 1 :].split("/")
        sid = parts[-2] if len(parts) >= 2 else ""
        if _STREAM_RE.fullmatch(sid) is None:
            raise ServiceError(
                422,
                "validation_error",
                f"stream id {sid!r} in key {str(key_expr)!r} is invalid: use {STREAM_ID_RULE}",
            )
        return sid

    def _elsewhere(self, key_expr: Any, stream_id: str) -> bool:
        """Cluster mode: a request on a public key for a stream another worker owns (that
        worker answers it; every worker receives it). Forwarded requests are always served."""
        cluster = self.engine.cluster
        if cluster is None:
            return False
        if str(key_expr).startswith(cluster.worker_prefix(cluster.worker_id) + "/"):
            return False
        return not cluster.is_owner(stream_id)

    def _count(self, verb: str, status: int, code: str | None = None) -> None:
        m = self.engine.metrics
        m.requests.labels(transport="zenoh", route=verb, status=str(status)).inc()
        if code is not None:
            m.error("zenoh", code)

    def _publish(self, stream_id: str, obj: dict[str, Any]) -> None:
        if self.session is None:
            return
        try:
            # BLOCK, not zenoh's default DROP for puts: under load a full transmission queue
            # would drop the result silently, and every accepted frame gets an answer
            self.session.put(
                key(self.prefix, stream_id, "result"),
                _body(obj),
                encoding=_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        except Exception:  # session closed during shutdown
            log.warning("could not publish on %s", key(self.prefix, stream_id, "result"))

    def _error(
        self,
        e: BaseException,
        stream_id: str | None,
        source: str,
        ts: int | None,
        rid: str | None = None,
    ) -> dict[str, Any]:
        if isinstance(e, ServiceError):
            code, message, status = e.code, e.message, e.status
        else:
            log.exception("zenoh %s failed", source, exc_info=e)
            code, message, status = "internal_error", INTERNAL_ERROR_MESSAGE, 500
        self._count(source, status, code)
        return error_object(code, message, stream_id, source, ts, status, request_id=rid)

    def _on_done(
        self, fut: Future, ok: Callable[[Any], None], err: Callable[[BaseException], None]
    ) -> None:
        def done(f: Future) -> None:
            e = f.exception()
            if e is not None:
                err(e)
            else:
                ok(f.result())

        fut.add_done_callback(done)

    def _payload(self, obj: Any, limit: int | None = None) -> bytes:
        """The payload's bytes; 413 ``payload_too_large`` above ``limit`` (default the HTTP
        body limit, ``UNIAD_MAX_BODY_BYTES``: the same frames and calibrations over both)."""
        if obj.payload is None:
            return b""
        limit = self.settings.max_body_bytes if limit is None else limit
        n = len(obj.payload)
        if n > limit:
            raise ServiceError(
                413,
                "payload_too_large",
                f"zenoh payload of {n} bytes is more than the {limit} allowed "
                "(UNIAD_MAX_BODY_BYTES); send smaller images",
            )
        return obj.payload.to_bytes()

    def _parse_frame(
        self, payload: bytes, rid: list[str | None]
    ) -> tuple[dict[str, bytes], FrameMeta]:
        """The frame's images and meta; ``rid[0]`` is set to its request id as soon as the
        CBOR decodes (so that an invalid meta's error object still carries it)."""
        try:
            images, meta = decode_frame(payload)
        except ValueError as e:
            raise ServiceError(400, "bad_frame", str(e)) from None
        raw = meta.get("request_id")
        if isinstance(raw, str) and 0 < len(raw) <= MAX_REQUEST_ID:
            rid[0] = raw
        try:
            return images, FrameMeta.model_validate(meta)
        except ValidationError as e:
            raise ServiceError(422, "invalid_meta", _validation_message(e, "meta")) from None

    @staticmethod
    def _parse_calibration(payload: bytes) -> StreamCreate:
        try:
            obj = jsonsafe.loads(payload)
        except jsonsafe.JSONError as e:  # also too deep: no RecursionError reaches zenoh
            raise ServiceError(
                400, "bad_calibration", f"calibration payload is not JSON ({e})"
            ) from None
        try:
            return StreamCreate.model_validate(obj)
        except ValidationError as e:
            raise ServiceError(
                422, "validation_error", _validation_message(e, "calibration")
            ) from None

    @staticmethod
    def _reply_json(query: Any, obj: dict[str, Any]) -> None:
        try:
            query.reply(query.key_expr, _body(obj), encoding=_JSON)
        finally:
            query.drop()

    @staticmethod
    def _reply_err(query: Any, obj: dict[str, Any]) -> None:
        try:
            query.reply_err(dumps_json(obj), encoding=_JSON)
        finally:
            query.drop()

    # --- calibration --------------------------------------------------------------------------
    def _on_calibration_sample(self, sample: Any) -> None:
        sid: str | None = None
        try:
            sid = self._stream_id(sample.key_expr)
            if self._elsewhere(sample.key_expr, sid):
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                fut = self.engine.submit_delete(sid, route=False)
                self._on_done(
                    fut,
                    lambda _: self._count("calibration", 200),
                    lambda e: self._publish(sid, self._error(e, sid, "calibration", None)),
                )
                return
            body = self._parse_calibration(self._payload(sample))
            fut = self.engine.submit_register(sid, body, route=False)
            self._on_done(
                fut,
                lambda _: self._count("calibration", 200),
                lambda e: self._publish(sid, self._error(e, sid, "calibration", None)),
            )
        except Exception as e:
            if sid is not None:
                self._publish(sid, self._error(e, sid, "calibration", None))
            else:
                self._error(e, None, "calibration", None)

    def _on_calibration_query(self, query: Any) -> None:
        sid: str | None = None
        try:
            sid = self._stream_id(query.key_expr)
            if self._elsewhere(query.key_expr, sid):
                query.drop()
                return
            body = self._parse_calibration(self._payload(query))
            fut = self.engine.submit_register(sid, body, route=False)

            def ok(status: dict[str, Any]) -> None:
                self._count("calibration", 201 if status["created"] else 200)
                self._reply_json(query, status)

            self._on_done(
                fut, ok, lambda e: self._reply_err(query, self._error(e, sid, "calibration", None))
            )
        except Exception as e:
            self._reply_err(query, self._error(e, sid, "calibration", None))

    # --- frames -------------------------------------------------------------------------------
    def _on_frame_sample(self, sample: Any) -> None:
        sid: str | None = None
        ts: int | None = None
        rid: list[str | None] = [None]
        t0 = time.perf_counter()
        try:
            sid = self._stream_id(sample.key_expr)
            if self._elsewhere(sample.key_expr, sid):
                return
            images, meta = self._parse_frame(self._payload(sample), rid)
            ts = meta.timestamp
            fut = self.engine.submit_frame(sid, images, meta, "zenoh", route=False)

            def ok(result: dict[str, Any]) -> None:
                self._count("frame", 200)
                self.engine.metrics.request_seconds.labels(
                    transport="zenoh", route="frame"
                ).observe(time.perf_counter() - t0)
                self._publish(sid, result)

            self._on_done(
                fut, ok, lambda e: self._publish(sid, self._error(e, sid, "frame", ts, rid[0]))
            )
        except Exception as e:
            if sid is not None:
                self._publish(sid, self._error(e, sid, "frame", ts, rid[0]))
            else:
                self._error(e, None, "frame", ts, rid[0])

    def _on_infer_query(self, query: Any) -> None:
        sid: str | None = None
        ts: int | None = None
        rid: list[str | None] = [None]
        t0 = time.perf_counter()
        try:
            sid = self._stream_id(query.key_expr)
            if self._elsewhere(query.key_expr, sid):
                query.drop()
                return
            images, meta = self._parse_frame(self._payload(query), rid)
            ts = meta.timestamp
            fut = self.engine.submit_frame(sid, images, meta, "zenoh", route=False)

            def ok(result: dict[str, Any]) -> None:
                self._count("infer", 200)
                self.engine.metrics.request_seconds.labels(
                    transport="zenoh", route="infer"
                ).observe(time.perf_counter() - t0)
                self._reply_json(query, result)

            self._on_done(
                fut, ok, lambda e: self._reply_err(query, self._error(e, sid, "infer", ts, rid[0]))
            )
        except Exception as e:
            self._reply_err(query, self._error(e, sid, "infer", ts, rid[0]))

    # --- state and status ---------------------------------------------------------------------
    def _on_state_query(self, query: Any) -> None:
        sid: str | None = None
        try:
            sid = self._stream_id(query.key_expr)
            if self._elsewhere(query.key_expr, sid):
                query.drop()
                return
            n = len(query.payload) if query.payload is not None else 0
            if n > self.settings.max_state_bytes:
                raise state_too_large(f"{n} bytes", self.settings.max_state_bytes)
            blob = self._payload(query, self.settings.max_state_bytes)
            if blob:
                fut = self.engine.submit_put_state(sid, blob, route=False)

                def restored(out: dict[str, Any]) -> None:
                    self._count("state", 201 if out["created"] else 200)
                    self._reply_json(query, out)

                self._on_done(
                    fut,
                    restored,
                    lambda e: self._reply_err(query, self._error(e, sid, "state", None)),
                )
            else:
                fut = self.engine.submit_get_state(sid, route=False)

                def snapshot(data: bytes) -> None:
                    self._count("state", 200)
                    try:
                        query.reply(query.key_expr, data, encoding=_OCTET)
                    finally:
                        query.drop()

                self._on_done(
                    fut,
                    snapshot,
                    lambda e: self._reply_err(query, self._error(e, sid, "state", None)),
                )
        except Exception as e:
            self._reply_err(query, self._error(e, sid, "state", None))

    def _on_status_query(self, query: Any) -> None:
        sid: str | None = None
        try:
            sid = self._stream_id(query.key_expr)
            if self._elsewhere(query.key_expr, sid):
                query.drop()
                return
            status = self.engine.status(sid)
            self._count("status", 200)
            self._reply_json(query, status)
        except Exception as e:
            self._reply_err(query, self._error(e, sid, "status", None))

    def _on_delete_query(self, query: Any) -> None:
        """A delete forwarded by another worker (cluster): reply the final status."""
        sid: str | None = None
        try:
            sid = self._stream_id(query.key_expr)
            fut = self.engine.submit_delete(sid, route=False)

            def ok(status: dict[str, Any]) -> None:
                self._count("delete", 200)
                self._reply_json(query, status)

            self._on_done(
                fut, ok, lambda e: self._reply_err(query, self._error(e, sid, "delete", None))
            )
        except Exception as e:
            self._reply_err(query, self._error(e, sid, "delete", None))


def _body(obj: dict[str, Any]) -> bytes:
    """The JSON bytes of a result or error (a result rendered by the engine carries them)."""
    body = getattr(obj, "body", None)
    return body if isinstance(body, bytes) else dumps_json(obj)


# --- access control (issue 29 part D) ---------------------------------------------------------
#: What a client may send to the service (ingress) and what the service sends it (egress), per
#: message kind; the keys are ``{prefix}/`` + these. Everything else is denied.
_CLIENT_INGRESS = {
    "put": ["*/frame", "*/calibration"],
    "delete": ["*/calibration"],
    "query": ["*/calibration", "*/infer", "*/state", "*/status"],
    "declare_subscriber": ["*/result"],
}
_SERVICE_EGRESS = {
    "put": ["*/result"],
    "reply": ["*/calibration", "*/infer", "*/state", "*/status"],
    "declare_subscriber": ["*/frame", "*/calibration"],
    "declare_queryable": ["*/calibration", "*/infer", "*/state", "*/status"],
}


def service_acl(prefix: str, usernames: list[str] | None = None) -> dict[str, Any]:
    """Zenoh's ``access_control`` object for the service session: default deny; the subjects
    (the given zenoh user names, or every peer whose link was accepted) may put frames and
    calibrations, delete calibrations, query calibration / infer / state / status and subscribe
    to results under ``prefix``; only the service publishes results and replies. Nothing else
    (other keys, results or queryables from peers) passes."""
    rules = []
    for flow, table in (("ingress", _CLIENT_INGRESS), ("egress", _SERVICE_EGRESS)):
        for message, keys in table.items():
            rules.append(
                {
                    "id": f"{flow}-{message}",
                    "permission": "allow",
                    "flows": [flow],
                    "messages": [message],
                    "key_exprs": [f"{prefix}/{k}" for k in keys],
                }
            )
    subject: dict[str, Any] = {"id": "clients"}
    if usernames:
        subject["usernames"] = list(usernames)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [subject],
        "policies": [{"rules": [r["id"] for r in rules], "subjects": ["clients"]}],
    }


def session_config(settings: Settings) -> Any:
    """The service's zenoh config: its endpoints, user/password authentication
    (``UNIAD_ZENOH_AUTH_FILE``, ``UNIAD_ZENOH_USER`` / ``_PASSWORD``), TLS
    (``UNIAD_ZENOH_TLS_*``) and access control: ``UNIAD_ZENOH_ACL_FILE`` as given, else the
    generated :func:`service_acl` whenever links are authenticated (the dictionary's users, or
    every peer with a client certificate), else none (as before: loopback by default)."""
    acl: dict[str, Any] | str | None = None
    if settings.zenoh_acl_file is not None:
        acl = settings.zenoh_acl_file.read_text(encoding="utf-8")
    elif settings.zenoh_auth_file is not None:
        names = zenoh_usernames(settings.zenoh_auth_file.read_text(encoding="utf-8"))
        acl = service_acl(settings.zenoh_prefix, names)
    elif settings.zenoh_mtls:
        acl = service_acl(settings.zenoh_prefix)
    password = settings.zenoh_password
    client = settings.zenoh_mode == "client"
    return zenoh_config(
        listen=[] if client else settings.zenoh_listen,
        connect=settings.zenoh_connect,
        mode=settings.zenoh_mode,
        user=settings.zenoh_user,
        password=password.get_secret_value() if password is not None else None,
        auth_file=settings.zenoh_auth_file,
        tls_root_ca=settings.zenoh_tls_root_ca,
        tls_cert=settings.zenoh_tls_cert,
        tls_key=settings.zenoh_tls_key,
        access_control=acl,
        # zenoh refuses larger messages itself while receiving them (its default is 1 GiB), so
        # no payload above the service's largest limit is ever held in memory
        max_message_bytes=max(settings.max_body_bytes, settings.max_state_bytes) + (1 << 16),
    )

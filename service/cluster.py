"""Several ``uniad serve`` workers as one service (docs/SCALING.md).

Membership
    Each worker declares the zenoh liveliness token ``{prefix}/@cluster/workers/{worker_id}``
    once its models are loaded and watches the others' tokens (a liveliness subscriber with
    history). ``@cluster`` is a verbatim chunk: the service's ``{prefix}/*/...`` key expressions
    never match it, and no stream id can be spelled like it.
Ownership
    The owner of a stream is the live worker with the highest rendezvous weight
    ``blake2b(worker_id / stream_id)`` (highest random weight hashing): every worker computes
    the same owner from the same live set, and a worker joining or leaving moves only the
    streams whose highest weight it has or had.
Forwarding
    A worker that gets an HTTP request for a stream it does not own hands it to the owner as a
    zenoh query on ``{prefix}/@cluster/{owner}/{stream_id}/{verb}`` (``infer``, ``calibration``,
    ``state``, ``delete``) and answers with the owner's reply; the owner's queue gives the
    order and its limits the back-pressure (503 ``overloaded`` comes back as it is). Zenoh
    requests on the public keys reach every worker; only the owner answers them.
State
    After each frame the owner writes the stream's snapshot (``StreamState.to_bytes``), the
    frame's timestamp and its result to the store (:class:`StateStore`, Redis) with a
    compare-and-set on the record's sequence number, and answers only then. Before a frame it
    checks that sequence: a worker whose copy is older (the stream moved to it, or back) loads
    the snapshot first. A frame whose timestamp already has a stored result is answered with
    that result and not run again, so a client that retries a frame whose worker died is
    answered once, by stream and timestamp. Two workers that both think they own a stream
    (a moment of disagreement on the live set) cannot both write: the second gets 503
    ``conflict`` and its client retries.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("uniad.cluster")

#: The verbatim key chunk under the prefix for everything of the cluster itself.
CLUSTER_CHUNK = "@cluster"


def rendezvous_owner(stream_id: str, workers: list[str] | set[str]) -> str:
    """The worker with the highest rendezvous weight for ``stream_id`` (ties by name).

    ``workers``: the live worker ids (non-empty). Deterministic across processes and machines.
    """
    if not workers:
        raise ValueError("rendezvous_owner needs at least one worker")

    def weight(w: str) -> tuple[int, str]:
        digest = hashlib.blake2b(f"{w}/{stream_id}".encode(), digest_size=8).digest()
        return int.from_bytes(digest, "big"), w

    return max(workers, key=weight)


# --- the store ---------------------------------------------------------------------------------
_FETCH = """
local seq = redis.call('HGET', KEYS[1], 'seq')
if not seq then return {'', '', ''} end
local res = ''
if ARGV[1] ~= '' then res = redis.call('HGET', KEYS[2], ARGV[1]) or '' end
local state = ''
if seq ~= ARGV[2] then state = redis.call('HGET', KEYS[1], 'state') end
return {seq, state, res}
"""

# ARGV: expected seq ('*': any), state, ts, result, worker, clear results ('1'),
#       keep (results), ttl ms, frames, tracks, cameras, updated (unix s)
_COMMIT = """
local seq = redis.call('HGET', KEYS[1], 'seq') or ''
if ARGV[1] ~= '*' and seq ~= ARGV[1] then return '' end
local new = tostring(redis.call('INCR', KEYS[3]))
redis.call('HSET', KEYS[1], 'seq', new, 'state', ARGV[2], 'ts', ARGV[3], 'worker', ARGV[5],
           'frames', ARGV[9], 'tracks', ARGV[10], 'cameras', ARGV[11], 'updated', ARGV[12])
if ARGV[6] == '1' then redis.call('DEL', KEYS[2]) end
if ARGV[4] ~= '' then
  redis.call('HSET', KEYS[2], ARGV[3], ARGV[4])
  local keep = tonumber(ARGV[7])
  if redis.call('HLEN', KEYS[2]) > keep then
    local ts = redis.call('HKEYS', KEYS[2])
    table.sort(ts, function(a, b) return tonumber(a) < tonumber(b) end)
    for i = 1, #ts - keep do redis.call('HDEL', KEYS[2], ts[i]) end
  end
  redis.call('PEXPIRE', KEYS[2], ARGV[8])
end
redis.call('PEXPIRE', KEYS[1], ARGV[8])
return new
"""


@dataclass
class Fetched:
    """What the store holds for a stream before a job: its sequence number, the snapshot when
    the caller's copy is older (else None) and the stored result of the asked timestamp."""

    seq: str
    state: bytes | None
    result: bytes | None


def redacted(url: str) -> str:
    """``url`` without its password (``redis://user:secret@host`` -> ``redis://user:***@host``),
    for messages and logs."""
    import re

    return re.sub(r"(//[^:/@]*:)[^@]*@", r"\1***@", url)


def _store_unavailable(url: str, e: Exception) -> Exception:
    from uniad.service.errors import ServiceError

    return ServiceError(
        503,
        "store_unavailable",
        f"the cluster store {redacted(url)} did not answer ({type(e).__name__}); nothing was "
        "changed, retry shortly",
        headers={"Retry-After": "1"},
    )


class StateStore:
    """Every stream's latest snapshot in Redis (keys ``{namespace}:stream:{id}``, a hash with
    ``seq``, ``state``, ``ts``, ``worker``, ``frames``, ``tracks``, ``cameras``, ``updated``;
    ``{namespace}:results:{id}``, timestamp -> result JSON of the last ``keep_results`` frames;
    ``{namespace}:seq``, the sequence counter). Both stream keys expire after ``ttl_s`` without
    a write. Thread-safe (redis-py's connection pool)."""

    def __init__(
        self,
        url: str,
        namespace: str = "uniad",
        ttl_s: float = 600.0,
        keep_results: int = 16,
        timeout_s: float = 5.0,
    ) -> None:
        import redis

        self.url = url
        self.namespace = namespace
        self.ttl_ms = max(1000, int(ttl_s * 1000))
        self.keep_results = int(keep_results)
        self._r = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s
        )
        self._errors = (redis.RedisError, OSError)
        self._fetch = self._r.register_script(_FETCH)
        self._commit = self._r.register_script(_COMMIT)

    def ping(self) -> None:
        """Raise ``RuntimeError`` (saying how to fix it) when the store cannot be reached."""
        try:
            self._r.ping()
        except Exception as e:
            raise RuntimeError(
                f"cannot reach the cluster store {redacted(self.url)} ({type(e).__name__}: "
                f"{redacted(str(e))}); start "
                "it (redis-server --port PORT) or fix UNIAD_CLUSTER_STORE"
            ) from None

    def _keys(self, stream_id: str) -> list[str]:
        n = self.namespace
        return [f"{n}:stream:{stream_id}", f"{n}:results:{stream_id}", f"{n}:seq"]

    def fetch(self, stream_id: str, timestamp: int | None, local_seq: str | None) -> Fetched | None:
        """None when the store has no such stream; else :class:`Fetched`. 503
        ``store_unavailable`` (``ServiceError``) when Redis does not answer."""
        try:
            seq, state, res = self._fetch(
                keys=self._keys(stream_id)[:2],
                args=["" if timestamp is None else str(int(timestamp)), local_seq or ""],
            )
        except self._errors as e:
            raise _store_unavailable(self.url, e) from None
        if not seq:
            return None
        return Fetched(seq.decode(), bytes(state) or None, bytes(res) or None)

    def commit(
        self,
        stream_id: str,
        expected_seq: str | None,
        state: bytes,
        *,
        timestamp: int | None,
        result: bytes | None,
        worker: str,
        summary: dict[str, Any],
        cameras: list[str],
        clear_results: bool,
    ) -> str | None:
        """Write the snapshot if the record's sequence is still ``expected_seq`` (None: write
        whatever is there, a registration or a restore). -> the new sequence, None on a
        conflict (another worker wrote first)."""
        try:
            new = self._commit_script(stream_id, expected_seq, state, timestamp, result, worker,
                                      summary, cameras, clear_results)  # fmt: skip
        except self._errors as e:
            raise _store_unavailable(self.url, e) from None
        return new.decode() if new else None

    def _commit_script(
        self,
        stream_id: str,
        expected_seq: str | None,
        state: bytes,
        timestamp: int | None,
        result: bytes | None,
        worker: str,
        summary: dict[str, Any],
        cameras: list[str],
        clear_results: bool,
    ) -> Any:
        return self._commit(
            keys=self._keys(stream_id),
            args=[
                "*" if expected_seq is None else expected_seq,
                state,
                "" if timestamp is None else str(int(timestamp)),
                result or b"",
                worker,
                "1" if clear_results else "0",
                str(self.keep_results),
                str(self.ttl_ms),
                str(int(summary.get("frames_processed", 0))),
                str(int(summary.get("live_tracks", 0))),
                ",".join(cameras),
                f"{time.time():.3f}",
            ],
        )

    def record(self, stream_id: str) -> dict[str, str] | None:
        """The stream's record without its snapshot (for status), or None."""
        fields = ("seq", "ts", "worker", "frames", "tracks", "cameras", "updated")
        try:
            values = self._r.hmget(self._keys(stream_id)[0], fields)
        except self._errors as e:
            raise _store_unavailable(self.url, e) from None
        if values[0] is None:
            return None
        return {
            k: (v.decode() if v is not None else "") for k, v in zip(fields, values, strict=True)
        }

    def delete(self, stream_id: str) -> None:
        try:
            self._r.delete(*self._keys(stream_id)[:2])
        except self._errors as e:
            raise _store_unavailable(self.url, e) from None

    def close(self) -> None:
        self._r.close()


# --- membership and forwarding -----------------------------------------------------------------
def _error_from_reply(payload: bytes, retry_after_s: int) -> Exception:
    from uniad.service.errors import ServiceError

    try:
        obj = json.loads(payload)
        err = obj["error"]
        status = int(obj.get("status") or 500)
        headers = {"Retry-After": str(retry_after_s)} if status == 503 else None
        return ServiceError(status, str(err["code"]), str(err["message"]), headers=headers)
    except Exception:
        return ServiceError(
            502, "bad_gateway", f"the owning worker answered an unreadable error: {payload[:200]!r}"
        )


class Cluster:
    """This worker's view of the cluster: the live set, the owner of each stream, forwarding
    to the owner, and the store. ``attach(session)`` joins (declares the liveliness token)."""

    def __init__(self, worker_id: str, prefix: str, store: StateStore, settings: Any) -> None:
        self.worker_id = worker_id
        self.prefix = prefix
        self.store = store
        self.settings = settings
        self.session: Any = None
        self._lock = threading.Lock()
        self._live: set[str] = set()
        self._token: Any = None
        self._sub: Any = None
        #: called with (joined, left) worker ids whenever the live set changes
        self.on_change: Callable[[set[str], set[str]], None] | None = None

    # keys
    @property
    def workers_key(self) -> str:
        return f"{self.prefix}/{CLUSTER_CHUNK}/workers"

    def worker_prefix(self, worker_id: str) -> str:
        """Key prefix of the requests forwarded to ``worker_id``."""
        return f"{self.prefix}/{CLUSTER_CHUNK}/{worker_id}"

    # membership
    def attach(self, session: Any) -> None:
        """Watch the other workers' tokens and declare this worker's (it then owns streams)."""
        self.session = session
        lv = session.liveliness()
        self._sub = lv.declare_subscriber(f"{self.workers_key}/*", self._on_token, history=True)
        self._token = lv.declare_token(f"{self.workers_key}/{self.worker_id}")
        with self._lock:
            self._live.add(self.worker_id)
        log.info(
            "worker %s joined the cluster (store %s)", self.worker_id, redacted(self.store.url)
        )

    def leave(self) -> None:
        """Undeclare the token (the others take this worker's streams over) and stop watching."""
        for ent in (self._token, self._sub):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # the session is already closed
                    pass
        self._token = self._sub = None

    def _on_token(self, sample: Any) -> None:
        import zenoh

        wid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            before = set(self._live)
            if sample.kind == zenoh.SampleKind.DELETE:
                if wid != self.worker_id:
                    self._live.discard(wid)
            else:
                self._live.add(wid)
            after = set(self._live)
        joined, left = after - before, before - after
        if joined or left:
            log.info(
                "cluster: %s%s; live %s",
                f"{', '.join(sorted(joined))} joined" if joined else "",
                f"{', '.join(sorted(left))} left" if left else "",
                sorted(after),
            )
            if self.on_change is not None:
                self.on_change(joined, left)

    @property
    def live(self) -> list[str]:
        with self._lock:
            return sorted(self._live | {self.worker_id})

    def owner(self, stream_id: str) -> str:
        """The live worker that owns ``stream_id`` (this worker's view)."""
        return rendezvous_owner(stream_id, self.live)

    def is_owner(self, stream_id: str) -> bool:
        return self.owner(stream_id) == self.worker_id

    # forwarding
    def forward(
        self, stream_id: str, verb: str, payload: bytes | None, encoding: Any = None
    ) -> Future:
        """Send the request to the stream's owner -> Future of the reply's bytes, or a
        ``ServiceError``: the owner's error, or 503 ``owner_unreachable`` when it did not answer
        (it died or left meanwhile; the client retries)."""
        import zenoh

        from uniad.service.errors import ServiceError

        owner = self.owner(stream_id)
        fut: Future = Future()
        got: list[tuple[bool, bytes]] = []
        retry = int(self.settings.retry_after_s)

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                got.append((True, reply.ok.payload.to_bytes()))
            else:
                got.append((False, reply.err.payload.to_bytes()))

        def on_done() -> None:
            if fut.done():
                return
            if not got:
                fut.set_exception(
                    ServiceError(
                        503,
                        "owner_unreachable",
                        f"worker {owner!r}, which owns stream {stream_id!r}, did not answer "
                        "(it left or died just now); retry the request, the stream moves to "
                        "another worker",
                        headers={"Retry-After": str(retry)},
                    )
                )
            elif got[0][0]:
                fut.set_result(got[0][1])
            else:
                fut.set_exception(_error_from_reply(got[0][1], retry))

        kwargs: dict[str, Any] = {"timeout": float(self.settings.request_timeout_s)}
        if payload is not None:
            kwargs["payload"] = payload
            if encoding is not None:
                kwargs["encoding"] = (
                    zenoh.Encoding(encoding) if isinstance(encoding, str) else encoding
                )
        try:
            self.session.get(
                f"{self.worker_prefix(owner)}/{stream_id}/{verb}",
                handler=zenoh.handlers.Callback(on_reply, on_done),
                **kwargs,
            )
        except Exception as e:
            fut.set_exception(
                ServiceError(503, "owner_unreachable", f"cannot forward to {owner!r}: {e}")
            )
        return fut


def open_cluster(settings: Any) -> Cluster:
    """The :class:`Cluster` of ``settings`` (``cluster_store`` set); checks the store."""
    store = StateStore(
        settings.cluster_store,
        namespace=settings.zenoh_prefix.replace("/", ":"),
        ttl_s=settings.stream_idle_s,
        keep_results=max(16, 2 * settings.max_queue_per_stream),
    )
    store.ping()
    return Cluster(settings.cluster_worker_id, settings.zenoh_prefix, store, settings)


# --- uniad router ------------------------------------------------------------------------------
def run_router(
    listen: list[str],
    connect: list[str],
    stop: threading.Event | None = None,
    *,
    auth_file: str | None = None,
    acl_file: str | None = None,
    user: str | None = None,
    password: str | None = None,
    tls_root_ca: str | None = None,
    tls_cert: str | None = None,
    tls_key: str | None = None,
) -> None:
    """A zenoh router session on ``listen`` (and linked to the routers at ``connect``) until
    SIGINT / SIGTERM or ``stop``: the meeting point of workers and clients.

    ``auth_file``: a zenoh user/password dictionary (``user:password`` lines): links without
    one of its logins are refused (workers: ``UNIAD_ZENOH_USER`` / ``_PASSWORD``; clients:
    ``user=`` / ``password=``). ``acl_file``: zenoh's ``access_control`` object (JSON5), as
    ``UNIAD_ZENOH_ACL_FILE``. ``user`` / ``password``: this router's login on the links it
    opens (``connect``). ``tls_*``: PEM files for ``tls/`` endpoints (all three: mTLS)."""
    import signal

    import zenoh

    from uniad.wire import zenoh_config

    stop = stop or threading.Event()
    acl = Path(acl_file).read_text(encoding="utf-8") if acl_file else None
    conf = zenoh_config(
        listen=listen,
        connect=connect,
        mode="router",
        user=user,
        password=password,
        auth_file=auth_file,
        tls_root_ca=tls_root_ca,
        tls_cert=tls_cert,
        tls_key=tls_key,
        access_control=acl,
    )
    session = zenoh.open(conf)
    log.info("zenoh router on %s%s", listen, f", linked to {connect}" if connect else "")
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()

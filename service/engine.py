"""The engine: every stream's state and queue, shared by the HTTP app and the zenoh server.

Ordering and concurrency
    Every operation on a stream (register, frame, snapshot, restore, delete) is a *job* in that
    stream's FIFO queue; one job of a stream runs at a time, in arrival order. A stream with work
    is scheduled on a thread pool of ``max_concurrent_streams`` workers, one job per turn, so
    different streams run concurrently (onnxruntime and cv2 release the GIL) and a busy stream
    cannot starve the others.
Back-pressure
    A stream holds at most ``max_queue_per_stream`` jobs and all streams together at most
    ``max_queue_total``; beyond that ``submit`` raises 503 ``overloaded`` (with Retry-After)
    instead of growing memory. Every accepted job ends in a result or a ``ServiceError`` on its
    future, also at shutdown.
State safety
    A job works on the stream's current ``StreamState`` and only replaces it when the runtime
    returns a new one, so a rejected frame leaves the state exactly as it was.
Expiry
    A reaper thread removes streams idle for longer than ``stream_idle_s``.
Image cache
    The last frame's encoded images of each stream (the viewer's camera endpoint) are kept
    within ``image_cache_bytes`` over all streams together (``uniad.service.image_cache``).

Nothing here blocks a caller: ``submit_*`` return ``concurrent.futures.Future`` objects, which
the HTTP routes await and the zenoh callbacks chain replies onto.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uniad.conventions import CAMERAS
from uniad.frame import Frame
from uniad.runtime.providers import describe_graph_precision
from uniad.runtime.validation import FrameError, check_camera_names, decode_encoded_image
from uniad.service.errors import FRAME_ERROR_STATUS, ServiceError, overloaded, unknown_stream
from uniad.service.image_cache import ImageCache
from uniad.service.metrics import Metrics
from uniad.service.schemas import FrameMeta, StreamCreate
from uniad.service.settings import Settings

log = logging.getLogger("uniad.service")
#: What a bug answers: nothing of the internals (the log has the traceback).
INTERNAL_ERROR_MESSAGE = (
    "the service failed on this request (a bug; its log has the details); retry, and report it "
    "if it persists"
)


class RenderedResult(dict):
    """A result dict with its JSON body (``body``: compact UTF-8, NaN / inf rejected with
    ``ValueError``), rendered once in the worker thread and sent as is by HTTP and zenoh."""

    def __init__(self, result: dict[str, Any], body: bytes | None = None) -> None:
        super().__init__(result)
        self.body: bytes = (
            body
            if body is not None
            else json.dumps(result, allow_nan=False, separators=(",", ":")).encode()
        )

    @classmethod
    def of_body(cls, body: bytes) -> RenderedResult:
        """A result that arrived rendered (from the store or another worker), sent unchanged."""
        return cls(json.loads(body), bytes(body))


_JSON = "application/json"
_OCTET = "application/octet-stream"


def _mapped(fut: Future, fn: Callable[[Any], Any]) -> Future:
    """A future of ``fn(fut.result())`` (or of ``fut``'s exception)."""
    out: Future = Future()

    def done(f: Future) -> None:
        e = f.exception()
        if e is not None:
            out.set_exception(e)
            return
        try:
            out.set_result(fn(f.result()))
        except Exception as err:  # an unreadable reply of the other worker
            out.set_exception(
                ServiceError(502, "bad_gateway", f"unreadable answer of the owning worker: {err}")
            )

    fut.add_done_callback(done)
    return out


def _resolve(fut: Future, value: Any = None, error: BaseException | None = None) -> None:
    if fut.done():  # cancelled by a caller that stopped waiting
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result(value)


@dataclass
class _Job:
    run: Callable[[_Stream], Any]
    future: Future
    is_frame: bool
    enqueued: float = field(default_factory=time.perf_counter)


@dataclass
class _Stream:
    stream_id: str
    state: Any = None  # runtime StreamState; None until the registering job ran
    calibration: dict[str, Any] | None = None
    frames_processed: int = 0
    last_timestamp: int | None = None
    live_tracks: int = 0
    last_result: dict[str, Any] | None = None
    last_used: float = field(default_factory=time.monotonic)
    pending: deque[_Job] = field(default_factory=deque)
    running: bool = False
    version: int = 0  # bumped on every change, so viewers can cache renderings
    deleted: bool = False
    seq: str | None = None  # cluster: the store record's sequence this copy of the state is at


class Engine:
    """Owns the runtime, the streams and the worker pool; thread-safe.

    ``runtime`` may be given (tests share one); otherwise ``start()`` loads
    ``Runtime(settings.models_dir, settings.threads, provider=..., precision=...)`` in a
    background thread and ``ready``
    turns true once it is loaded.
    """

    def __init__(
        self, settings: Settings, runtime: Any | None = None, metrics: Metrics | None = None
    ):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self._runtime = runtime
        self._load_error: str | None = None
        self._lock = threading.Lock()
        self._streams: dict[str, _Stream] = {}
        self._queued = 0
        #: the last frame's encoded images of each stream, for the viewer (under ``_lock``)
        self._images = ImageCache(settings.image_cache_bytes)
        self._pool = ThreadPoolExecutor(
            max_workers=settings.max_concurrent_streams, thread_name_prefix="uniad-stream"
        )
        n_dec = settings.decode_threads or min(len(CAMERAS), os.cpu_count() or 1)
        # cv2.imdecode releases the GIL: the six images of a frame decode side by side
        self._decode_pool = (
            ThreadPoolExecutor(max_workers=n_dec, thread_name_prefix="uniad-decode")
            if n_dec > 1
            else None
        )
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False
        #: Called with the message when loading the models fails (``uniad serve`` exits then).
        self.on_load_error: Callable[[str], None] | None = None
        #: cluster mode (``uniad.service.cluster.Cluster``, docs/SCALING.md): requests for
        #: streams owned by another worker are forwarded, and every state change is written to
        #: the store before it is answered
        self.cluster: Any = None
        self.metrics.bind_gauges(lambda: float(len(self._streams)), lambda: float(self._queued))

    # --- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Load the runtime (in the background unless given) and start the idle-stream reaper."""
        if self._runtime is None:
            t = threading.Thread(target=self._load, name="uniad-load", daemon=True)
            t.start()
            self._threads.append(t)
        reaper = threading.Thread(target=self._reap_loop, name="uniad-reaper", daemon=True)
        reaper.start()
        self._threads.append(reaper)

    def _load(self) -> None:
        try:
            from uniad.runtime.backend import freeze_heap
            from uniad.runtime.orchestrator import Runtime

            self._runtime = Runtime(
                models_dir=self.settings.models_dir,
                threads=self.settings.threads,
                provider=self.settings.provider,
                precision=self.settings.precision,
            )
            backend = self._runtime.backend
            frozen = freeze_heap()  # no 20 ms full-collection pauses in the frames (runtime.py)
            log.info(
                "models loaded from %s (onnxruntime %s provider, %s: %s); %d objects frozen",
                self.settings.models_dir or "the bundled model",
                getattr(backend, "provider", "?"),
                getattr(backend, "precision", "?"),
                describe_graph_precision(getattr(backend, "graph_precision", None)),
                frozen,
            )
        except Exception as e:  # surfaced by /readyz and every request
            self._load_error = f"{type(e).__name__}: {e}"
            log.error("could not load the models: %s", self._load_error)
            if self.on_load_error is not None:
                self.on_load_error(self._load_error)

    @property
    def ready(self) -> bool:
        return self._runtime is not None and not self._closed

    @property
    def load_error(self) -> str | None:
        return self._load_error

    @property
    def runtime(self) -> Any:
        if self._runtime is None:
            if self._load_error:
                raise ServiceError(
                    503, "not_ready", f"the models failed to load: {self._load_error}"
                )
            raise ServiceError(
                503,
                "not_ready",
                "the models are still loading; retry shortly (see /readyz)",
                headers={"Retry-After": str(self.settings.retry_after_s)},
            )
        return self._runtime

    def close(self) -> None:
        """Fail queued jobs with 503, wait for running ones, stop the threads."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for s in self._streams.values():
                while s.pending:
                    job = s.pending.popleft()
                    self._queued -= 1
                    _resolve(
                        job.future,
                        error=ServiceError(503, "shutting_down", "the service is shutting down"),
                    )
        self._stop.set()
        self._pool.shutdown(wait=True)
        if self._decode_pool is not None:
            self._decode_pool.shutdown(wait=True)
        for t in self._threads:
            t.join(timeout=5)

    # --- queueing -----------------------------------------------------------------------------
    def _submit(
        self, stream_id: str, run: Callable[[_Stream], Any], *, is_frame: bool, create: bool = False
    ) -> Future:
        fut: Future = Future()
        s = self.settings
        with self._lock:
            if self._closed:
                raise ServiceError(503, "shutting_down", "the service is shutting down")
            stream = self._streams.get(stream_id)
            if stream is None:
                if not create:
                    raise unknown_stream(stream_id)
                if len(self._streams) >= s.max_streams:
                    raise overloaded(
                        f"{len(self._streams)} streams are registered, the limit "
                        f"(UNIAD_MAX_STREAMS={s.max_streams}); delete unused streams",
                        s.retry_after_s,
                    )
                stream = _Stream(stream_id)
                self._streams[stream_id] = stream
            if len(stream.pending) + int(stream.running) >= s.max_queue_per_stream:
                raise overloaded(
                    f"stream {stream_id!r} has {len(stream.pending) + int(stream.running)} frames "
                    f"queued, the per-stream limit (UNIAD_MAX_QUEUE_PER_STREAM="
                    f"{s.max_queue_per_stream}); wait for results before sending more",
                    s.retry_after_s,
                )
            if self._queued >= s.max_queue_total:
                raise overloaded(
                    f"{self._queued} jobs are queued over all streams, the limit "
                    f"(UNIAD_MAX_QUEUE_TOTAL={s.max_queue_total})",
                    s.retry_after_s,
                )
            stream.pending.append(_Job(run, fut, is_frame))
            stream.last_used = time.monotonic()
            self._queued += 1
            if not stream.running:
                stream.running = True
                self._pool.submit(self._turn, stream)
        return fut

    def _turn(self, stream: _Stream) -> None:
        """Run one job of ``stream``, then reschedule it behind the other streams if it has more."""
        with self._lock:
            if not stream.pending:
                stream.running = False
                return
            job = stream.pending.popleft()
        try:
            if stream.deleted:
                raise unknown_stream(stream.stream_id)
            value = job.run(stream)
        except ServiceError as e:
            _resolve(job.future, error=e)
        except Exception:  # never leave a future without an answer
            log.exception("job of stream %s failed", stream.stream_id)
            _resolve(job.future, error=ServiceError(500, "internal_error", INTERNAL_ERROR_MESSAGE))
        else:
            _resolve(job.future, value=value)
        with self._lock:
            self._queued -= 1
            stream.last_used = time.monotonic()
            if stream.pending and not self._closed:
                self._pool.submit(self._turn, stream)
            else:
                stream.running = False
                for job in list(stream.pending):  # closed meanwhile
                    _resolve(
                        job.future,
                        error=ServiceError(503, "shutting_down", "the service is shutting down"),
                    )
                    self._queued -= 1
                stream.pending.clear()

    # --- operations ---------------------------------------------------------------------------
    def _forwarded(self, stream_id: str, route: bool) -> bool:
        """Whether a request must go to the stream's owner (cluster mode, another worker)."""
        return self.cluster is not None and route and not self.cluster.is_owner(stream_id)

    def _forward_json(self, stream_id: str, verb: str, payload: bytes | None, enc: Any) -> Future:
        return _mapped(self.cluster.forward(stream_id, verb, payload, enc), json.loads)

    def submit_register(self, stream_id: str, body: StreamCreate, route: bool = True) -> Future:
        """Register or replace a stream's calibration (fresh temporal state). -> status dict.

        ``route``: in cluster mode, forward to the stream's owner when it is another worker
        (the zenoh server passes False: it answers only what this worker owns or was sent)."""
        if self._forwarded(stream_id, route):
            payload = json.dumps(body.model_dump(mode="json")).encode()
            return self._forward_json(stream_id, "calibration", payload, _JSON)
        rt = self.runtime
        created = self._is_new(stream_id)

        def run(stream: _Stream) -> dict[str, Any]:
            calibration = body.to_calibration()
            lidar = body.lidar.model_dump() if body.lidar is not None else None
            try:
                state = rt.new_state(calibration, lidar)
            except Exception as e:
                self._drop_if_empty(stream)
                raise self._frame_error(e, default_code="invalid_calibration") from None
            if self.cluster is not None:
                stream.seq = self._commit(stream, None, state, None, None, clear=True)
            self._adopt(stream, state, calibration)
            return self._status(stream, created=created)

        return self._submit(stream_id, run, is_frame=False, create=True)

    def submit_frame(
        self,
        stream_id: str,
        images: dict[str, bytes],
        meta: FrameMeta,
        transport: str = "http",
        route: bool = True,
    ) -> Future:
        """Queue one frame (encoded images as received). -> result dict (with ``stream_id``).

        Cluster mode: forwarded to the owner (``route``, see :meth:`submit_register`); on the
        owner the stream's state is brought up to the store's first, a frame whose timestamp
        already has a stored result is answered with it (not run twice), and the new state
        is written to the store before the result is returned."""
        if self._forwarded(stream_id, route):
            from uniad.wire import encode_frame

            payload = encode_frame(images, meta.model_dump(mode="json", exclude_unset=True))
            return _mapped(
                self.cluster.forward(stream_id, "infer", payload, _OCTET), RenderedResult.of_body
            )
        rt = self.runtime
        try:  # once per request, before it is queued: the frame's parts are the six cameras
            check_camera_names(
                images, "frame", missing_code="missing_image", unknown_code="unknown_part"
            )
        except FrameError as err:
            raise ServiceError(400, err.code, err.message) from None

        def run(stream: _Stream) -> dict[str, Any]:
            if self.cluster is not None:
                cached = self._sync(stream, meta.timestamp)
                if cached is not None:
                    return RenderedResult.of_body(cached)
            if stream.state is None:
                raise unknown_stream(stream_id)
            queue_ms = (time.perf_counter() - t_enq) * 1000.0
            t0 = time.perf_counter()
            # an official model's images are decoded in full and resized as the official
            # pipeline does (a DCT-scaled decode is another image)
            fast = self.settings.fast_decode and not getattr(rt, "official", False)
            min_hw = (rt.sym["Hi"], rt.sym["Wi"]) if fast else None
            try:
                pairs = self._decode_all(images, min_hw)
            except FrameError as err:
                raise ServiceError(400, err.code, err.message) from None
            decoded = {c: p[0] for c, p in pairs.items()}
            decode_ms = (time.perf_counter() - t0) * 1000.0
            calibration = meta.cameras.to_calibration() if meta.cameras else None
            frame = Frame(
                images=decoded,
                timestamp_us=meta.timestamp,
                command=meta.command,
                ego_translation=np.asarray(meta.ego_pose.translation, dtype=np.float64),
                ego_rotation=np.asarray(meta.ego_pose.rotation, dtype=np.float64),
                scene=meta.scene,
                reset=meta.reset,
                calibration=calibration,
                image_sizes={c: p[1] for c, p in pairs.items()},
                can_signals=meta.can_bus.model_dump() if meta.can_bus else None,
            )
            try:
                new_state, result = rt.step(
                    stream.state,
                    frame,
                    include_map=meta.include_map,
                    include_occupancy=meta.include_occupancy,
                    stages_ms={"decode": decode_ms},
                    queue_ms=queue_ms,
                )
            except Exception as e:
                raise self._frame_error(e) from None
            timing = result["timing_ms"]
            try:  # serialised once, here; a result must be valid JSON (no NaN / inf)
                out = RenderedResult(
                    {"stream_id": stream_id, "request_id": meta.request_id, **result}
                )
            except ValueError:
                raise ServiceError(
                    422,
                    "non_finite_result",
                    "the model produced non-finite numbers for this frame; check that the "
                    "calibration and the ego pose are in metres and of plausible magnitude",
                ) from None
            if self.cluster is not None:  # stored before it is answered (or refused: conflict)
                stream.seq = self._commit(
                    stream,
                    stream.seq,
                    new_state,
                    meta.timestamp,
                    out.body,
                    clear=bool(result.get("reset")),
                    calibration=calibration,
                )
            cams = calibration if calibration is not None else stream.calibration
            self._adopt(stream, new_state, cams, result=out, images=images)
            self.metrics.observe_stages(timing)
            self.metrics.frames.labels(transport=transport).inc()
            return out

        t_enq = time.perf_counter()
        return self._submit(stream_id, run, is_frame=True, create=self.cluster is not None)

    def _decode_all(
        self, images: dict[str, bytes], min_hw: tuple[int, int] | None
    ) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
        """The six cameras' images decoded (in parallel on the decode pool); the first bad
        camera in camera order raises, as a sequential decode would."""
        limit = self.settings.max_image_pixels
        if self._decode_pool is None:
            return {c: decode_encoded_image(c, images[c], limit, min_hw) for c in CAMERAS}
        futs = {
            c: self._decode_pool.submit(decode_encoded_image, c, images[c], limit, min_hw)
            for c in CAMERAS
        }
        return {c: f.result() for c, f in futs.items()}

    def submit_get_state(self, stream_id: str, route: bool = True) -> Future:
        """-> the stream's state snapshot (bytes), after the frames queued before it."""
        if self._forwarded(stream_id, route):
            return self.cluster.forward(stream_id, "state", None)

        def run(stream: _Stream) -> bytes:
            if self.cluster is not None:
                self._sync(stream, None)
            if stream.state is None:
                raise unknown_stream(stream_id)
            return bytes(stream.state.to_bytes())

        return self._submit(stream_id, run, is_frame=False, create=self.cluster is not None)

    def submit_put_state(self, stream_id: str, blob: bytes, route: bool = True) -> Future:
        """Restore (or create) a stream from a snapshot. -> status dict."""
        if self._forwarded(stream_id, route):
            return self._forward_json(stream_id, "state", bytes(blob), _OCTET)
        rt = self.runtime
        created = self._is_new(stream_id)

        def run(stream: _Stream) -> dict[str, Any]:
            try:
                state = rt.load_state(blob)
            except Exception as e:
                self._drop_if_empty(stream)
                raise ServiceError(
                    400,
                    "bad_state",
                    f"the body is not a state snapshot of this service ({type(e).__name__}: {e}); "
                    f"send the bytes of GET /v1/streams/{{id}}/state unchanged",
                ) from None
            if self.cluster is not None:
                stream.seq = self._commit(stream, None, state, None, None, clear=True)
            self._adopt(stream, state, state.calibration)
            return {"stream_id": stream_id, "restored_bytes": len(blob), "created": created}

        return self._submit(stream_id, run, is_frame=False, create=True)

    def submit_delete(self, stream_id: str, route: bool = True) -> Future:
        """End a stream after its queued jobs and free its state. -> status dict."""
        if self._forwarded(stream_id, route):
            return self._forward_json(stream_id, "delete", None, None)

        def run(stream: _Stream) -> dict[str, Any]:
            if self.cluster is not None:
                self._sync(stream, None)
                if stream.state is None:
                    raise unknown_stream(stream_id)
                self.cluster.store.delete(stream_id)
            status = self._status(stream, created=False)
            self._remove(stream)
            return status

        return self._submit(stream_id, run, is_frame=False, create=self.cluster is not None)

    # --- reads (no queueing) -------------------------------------------------------------------
    def status(self, stream_id: str) -> dict[str, Any]:
        if self.cluster is not None:
            return self._cluster_status(stream_id)
        with self._lock:
            stream = self._streams.get(stream_id)
            if stream is None or (stream.state is None and not stream.pending):
                raise unknown_stream(stream_id)
            stream.last_used = time.monotonic()
            return self._status(stream, created=False)

    def list_streams(self) -> list[dict[str, Any]]:
        """Every stream this process holds (in cluster mode: those it owns now)."""
        cluster = self.cluster
        with self._lock:
            return [
                self._status(s, created=False)
                for s in sorted(self._streams.values(), key=lambda s: s.stream_id)
                if s.state is not None and (cluster is None or cluster.is_owner(s.stream_id))
            ]

    def latest(self, stream_id: str) -> tuple[int, dict[str, Any] | None, dict[str, bytes]]:
        """(version, last result, last encoded images) of a stream, for the viewer."""
        with self._lock:
            stream = self._streams.get(stream_id)
            if stream is None or stream.state is None:
                raise unknown_stream(stream_id)
            return stream.version, stream.last_result, self._images.get(stream_id, stream)

    @property
    def image_cache_bytes(self) -> int:
        """Bytes of encoded images the viewer's image cache holds now (all streams)."""
        return self._images.bytes

    @property
    def queue_depth(self) -> int:
        return self._queued

    @property
    def live_streams(self) -> int:
        return len(self._streams)

    # --- cluster (docs/SCALING.md) --------------------------------------------------------------
    def _is_new(self, stream_id: str) -> bool:
        """No such stream yet (in cluster mode: in the store, whichever worker wrote it)."""
        if self.cluster is not None:
            return self.cluster.store.record(stream_id) is None
        with self._lock:
            return stream_id not in self._streams

    def _sync(self, stream: _Stream, timestamp: int | None) -> bytes | None:
        """Bring ``stream`` to the store's latest snapshot (loaded when this copy is older);
        -> the stored result of ``timestamp`` if that frame was already processed, else None.
        A stream the store does not have is dropped here (``unknown_stream`` follows)."""
        try:
            rec = self.cluster.store.fetch(stream.stream_id, timestamp, stream.seq)
        except ServiceError:
            self._drop_if_empty(stream)  # a stream created for this job only
            raise
        if rec is None:
            stream.state, stream.seq = None, None
            self._drop_if_empty(stream)
            raise unknown_stream(stream.stream_id)
        if rec.state is not None:
            state = self.runtime.load_state(rec.state)
            stream.seq = rec.seq
            self._adopt(stream, state, state.calibration)
            log.info("stream %s loaded from the store (seq %s)", stream.stream_id, rec.seq)
        return rec.result

    def _commit(
        self,
        stream: _Stream,
        expected: str | None,
        state: Any,
        timestamp: int | None,
        body: bytes | None,
        *,
        clear: bool,
        calibration: dict[str, Any] | None = None,
    ) -> str:
        """Write ``state`` to the store (compare-and-set on ``expected``; None: overwrite).
        -> the new sequence; 503 ``conflict`` when another worker wrote first."""
        cams = calibration or getattr(state, "calibration", None) or stream.calibration or {}
        seq = self.cluster.store.commit(
            stream.stream_id,
            expected,
            bytes(state.to_bytes()),
            timestamp=timestamp,
            result=body,
            worker=self.cluster.worker_id,
            summary=state.summary(),
            cameras=list(cams),
            clear_results=clear,
        )
        if seq is None:
            stream.seq = None  # reload before the next job
            raise ServiceError(
                503,
                "conflict",
                f"stream {stream.stream_id!r} was changed by another worker meanwhile (its "
                "owner moved); retry the request",
                headers={"Retry-After": str(self.settings.retry_after_s)},
            )
        return seq

    def _cluster_status(self, stream_id: str) -> dict[str, Any]:
        rec = self.cluster.store.record(stream_id)
        if rec is None:
            raise unknown_stream(stream_id)
        with self._lock:
            local = self._streams.get(stream_id)
            depth = len(local.pending) if local is not None else 0
            if local is not None:
                local.last_used = time.monotonic()
        updated = float(rec["updated"] or time.time())
        return {
            "stream_id": stream_id,
            "created": False,
            "frames_processed": int(rec["frames"] or 0),
            "last_timestamp": int(rec["ts"]) if rec["ts"] else None,
            "live_tracks": int(rec["tracks"] or 0),
            "queue_depth": depth,
            "idle_s": round(max(0.0, time.time() - updated), 3),
            "cameras": [c for c in rec["cameras"].split(",") if c],
        }

    # --- helpers ------------------------------------------------------------------------------
    def _status(self, stream: _Stream, created: bool) -> dict[str, Any]:
        return {
            "stream_id": stream.stream_id,
            "created": created,
            "frames_processed": stream.frames_processed,
            "last_timestamp": stream.last_timestamp,
            "live_tracks": stream.live_tracks,
            "queue_depth": len(stream.pending),
            "idle_s": round(time.monotonic() - stream.last_used, 3),
            "cameras": list(stream.calibration or {}),
        }

    def _adopt(
        self,
        stream: _Stream,
        state: Any,
        calibration: dict[str, Any] | None,
        result: dict[str, Any] | None = None,
        images: dict[str, bytes] | None = None,
    ) -> None:
        """Make ``state`` the stream's, after a job succeeded: its calibration, the summary
        the status reports, ``result`` (None for a registered or restored state) and the
        viewer's images (``images``: this frame's; None drops the stream's cached ones)."""
        stream.state = state
        stream.calibration = calibration
        summary = state.summary()
        stream.frames_processed = int(summary["frames_processed"])
        stream.last_timestamp = summary["last_timestamp"]
        stream.live_tracks = int(summary["live_tracks"])
        stream.last_result = result
        with self._lock:
            if images is not None and not stream.deleted:
                self._images.put(stream.stream_id, stream, images)
            else:
                self._images.drop(stream.stream_id, stream)
        stream.version += 1

    def _remove(self, stream: _Stream) -> None:
        with self._lock:
            stream.deleted = True
            self._images.drop(stream.stream_id, stream)
            if self._streams.get(stream.stream_id) is stream:
                del self._streams[stream.stream_id]

    def _drop_if_empty(self, stream: _Stream) -> None:
        """A failed registration of a new stream leaves no stream behind."""
        if stream.state is None:
            self._remove(stream)

    @staticmethod
    def _frame_error(e: Exception, default_code: str = "bad_frame") -> ServiceError:
        code = getattr(e, "code", None)
        message = getattr(e, "message", None) or str(e)
        if code is None:
            if not isinstance(e, ValueError | TypeError | KeyError):
                raise e
            code = default_code
        status = FRAME_ERROR_STATUS.get(
            str(code), 422 if default_code == "invalid_calibration" else 400
        )
        return ServiceError(status, str(code), str(message))

    def _reap_loop(self) -> None:
        idle = self.settings.stream_idle_s
        period = max(0.05, min(idle / 4.0, 5.0))
        while not self._stop.wait(period):
            self.reap()

    def reap(self) -> list[str]:
        """Remove streams idle for longer than ``stream_idle_s``; returns their ids."""
        now = time.monotonic()
        gone = []
        with self._lock:
            for sid, s in list(self._streams.items()):
                if (
                    not s.pending
                    and not s.running
                    and now - s.last_used > self.settings.stream_idle_s
                ):
                    s.deleted = True
                    self._images.drop(sid, s)
                    del self._streams[sid]
                    gone.append(sid)
        for sid in gone:
            log.info("stream %s expired after %.0f s idle", sid, self.settings.stream_idle_s)
        return gone

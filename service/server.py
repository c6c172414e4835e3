"""One process, one engine: the uvicorn HTTP server and the zenoh session side by side.

``Service(settings).run()`` is ``uniad serve`` (blocks until SIGINT/SIGTERM);
``Service(settings, runtime=rt).start()`` runs it in background threads and returns once both
transports accept connections (tests use this with port 0), ``stop()`` ends everything.

uvicorn times out only idle keep-alive connections; :class:`TimedH11Protocol` (its h11
protocol with read deadlines) also closes connections whose request head does not arrive within
``UNIAD_HEADER_TIMEOUT_S`` and answers 408 to bodies that do not arrive within
``UNIAD_BODY_TIMEOUT_S`` (slowloris and slow-body clients cannot hold connections open).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from uniad.service.app import create_app
from uniad.service.engine import Engine
from uniad.service.errors import error_body
from uniad.service.settings import Settings
from uniad.service.zenoh_server import ZenohServer

log = logging.getLogger("uniad.service")


class _Server(uvicorn.Server):
    """uvicorn without its own signal capture: ``Service.run`` handles SIGINT / SIGTERM so that
    zenoh and the engine are closed and the process exits 0 (uvicorn would re-raise the
    signal after its shutdown and kill the process before that)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


class TimedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with read deadlines (uvicorn has none but keep-alive's).

    Head: the request line and headers must be complete ``header_timeout_s`` after the
    connection opens, or after the first byte of a later request on a kept-alive connection
    (the wait between requests is uvicorn's ``timeout_keep_alive``); otherwise the connection
    is closed. Body: it must be complete ``body_timeout_s`` after the head; otherwise a JSON 408
    ``request_timeout`` (when no answer has started) and the connection is closed. Use
    :func:`timed_protocol` to set the two limits.
    """

    header_timeout_s: float = 10.0
    body_timeout_s: float = 60.0

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        self._read_timer: asyncio.TimerHandle | None = None
        self._read_phase: tuple[str, int] | None = None
        super().connection_made(transport)
        self._update_read_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._update_read_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._update_read_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_read_timer()
        super().connection_lost(exc)

    def _cancel_read_timer(self) -> None:
        if self._read_timer is not None:
            self._read_timer.cancel()
            self._read_timer = None

    def _phase(self) -> tuple[str, int] | None:
        """What the server waits to read: ("head" | "body", id of the request cycle) or None."""
        state = self.conn.their_state
        if state is h11.IDLE:
            # a fresh connection, or a later request of which some bytes arrived
            if self.cycle is None or self.conn.trailing_data[0]:
                return ("head", id(self.cycle))
            return None  # between requests: uvicorn's keep-alive timeout
        if state is h11.SEND_BODY:
            return ("body", id(self.cycle))
        return None

    def _update_read_timer(self) -> None:
        if self.transport is None or self.transport.is_closing():
            self._cancel_read_timer()
            return
        phase = self._phase()
        if phase == self._read_phase:
            return  # still waiting for the same thing: the deadline stands
        self._cancel_read_timer()
        self._read_phase = phase
        if phase is not None:
            timeout = self.header_timeout_s if phase[0] == "head" else self.body_timeout_s
            self._read_timer = self.loop.call_later(timeout, self._read_timed_out, phase)

    def _read_timed_out(self, phase: tuple[str, int]) -> None:
        self._read_timer = None
        if self.transport.is_closing() or phase != self._phase():
            return
        cycle = self.cycle
        if phase[0] == "body" and cycle is not None and not cycle.response_started:
            cycle.disconnected = True  # the app's receive() now answers http.disconnect
            cycle.message_event.set()
            self._send_408()
        try:
            self.conn.send(h11.ConnectionClosed())
        except h11.LocalProtocolError:
            pass
        self.transport.close()

    def _send_408(self) -> None:
        body = json.dumps(
            error_body(
                "request_timeout",
                f"the request body did not arrive within {self.body_timeout_s:g} s of its "
                "headers (UNIAD_BODY_TIMEOUT_S); send it at once, or raise the limit",
            )
        ).encode()
        head = h11.Response(
            status_code=408,
            reason=b"Request Timeout",
            headers=[
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        )
        try:
            out = self.conn.send(head) + self.conn.send(h11.Data(data=body))
            self.transport.write(out + self.conn.send(h11.EndOfMessage()))
        except h11.LocalProtocolError:
            pass


def timed_protocol(header_timeout_s: float, body_timeout_s: float) -> type[TimedH11Protocol]:
    """:class:`TimedH11Protocol` with these limits (uvicorn instantiates the class it is given)."""
    return type(
        "TimedH11Protocol",
        (TimedH11Protocol,),
        {"header_timeout_s": header_timeout_s, "body_timeout_s": body_timeout_s},
    )


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket (port 0 = any free port), so the port is known before serving."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise RuntimeError(
            f"cannot listen on {host}:{port} ({e.strerror}); is another server running there? "
            "choose another --port"
        ) from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


class Service:
    """The engine, the FastAPI app on uvicorn and the zenoh server, sharing one ``Engine``."""

    def __init__(self, settings: Settings, runtime: Any | None = None) -> None:
        self.settings = settings
        self.engine = Engine(settings, runtime=runtime)
        self.app = create_app(settings, self.engine)
        self.zenoh: ZenohServer | None = None
        self._sock: socket.socket | None = None
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        if self._sock is None:
            raise RuntimeError("the service is not started")
        return int(self._sock.getsockname()[1])

    @property
    def url(self) -> str:
        host = self.settings.host
        return f"http://{'[' + host + ']' if ':' in host else host}:{self.port}"

    def _open(self) -> _Server:
        if self.settings.cluster_store is not None:
            from uniad.service.cluster import open_cluster

            self.engine.cluster = open_cluster(self.settings)
        self.engine.start()
        if self.settings.zenoh_enabled:
            self.zenoh = ZenohServer(self.engine, self.settings).start()
        if self.engine.cluster is not None:
            t = threading.Thread(target=self._join_cluster, name="uniad-join", daemon=True)
            t.start()
        self._sock = bind_socket(self.settings.host, self.settings.port)
        config = uvicorn.Config(
            self.app,
            log_level=self.settings.log_level,
            access_log=self.settings.log_level in ("debug", "trace"),
            timeout_graceful_shutdown=5,
            http=timed_protocol(self.settings.header_timeout_s, self.settings.body_timeout_s),
        )
        self._server = _Server(config)
        return self._server

    def _join_cluster(self) -> None:
        """Declare this worker's liveliness token once the models are loaded (a worker owns
        streams only when it can run them)."""
        while not self.engine.ready:
            if self.engine.load_error or self.engine._closed:
                return
            time.sleep(0.05)
        if self.zenoh is not None and self.zenoh.session is not None:
            self.engine.cluster.attach(self.zenoh.session)

    def run(self) -> None:
        """Serve until SIGINT / SIGTERM, then close everything. Raises ``RuntimeError`` when the
        models cannot be loaded (after closing what was opened)."""
        server = self._open()
        assert self._sock is not None
        fatal: list[str] = []

        def load_failed(message: str) -> None:
            fatal.append(message)
            server.should_exit = True

        self.engine.on_load_error = load_failed
        if self.engine.load_error:  # failed before the callback was attached
            load_failed(self.engine.load_error)
        log.info(
            "HTTP on %s, zenoh %s", self.url, self.settings.zenoh_listen if self.zenoh else "off"
        )

        def stop(signum: int, frame: Any) -> None:
            log.info("signal %d: shutting down", signum)
            server.should_exit = True

        previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            server.run(sockets=[self._sock])
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            self._close()
        if fatal:
            raise RuntimeError(f"could not load the models: {fatal[0]}")

    def start(self, timeout: float = 30.0) -> Service:
        """Serve in a background thread; returns when HTTP accepts requests."""
        server = self._open()
        self._thread = threading.Thread(
            target=server.run, kwargs={"sockets": [self._sock]}, name="uniad-http", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("the HTTP server did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Stop HTTP, close zenoh, fail what is still queued, join the threads."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=15)
            self._thread = None
        self._close()

    def _close(self) -> None:
        # Leave the cluster (the others take the streams over), stop taking zenoh work, let the
        # engine answer what it accepted, then close zenoh.
        if self.engine.cluster is not None:
            self.engine.cluster.leave()
        if self.zenoh is not None:
            self.zenoh.stop_accepting()
        self.engine.close()
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
        if self._sock is not None:
            self._sock.close()

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

"""A cluster on this machine (docs/SCALING.md): a Redis store, a zenoh router and N
``uniad serve`` workers, each a real process on 127.0.0.1 ephemeral ports. Used by the tests
and by ``uniad bench --cluster``; stopped on exit (workers, router, store).

::

    with LocalCluster(3, workdir) as cl:
        cl.workers["w0"].url          # HTTP of one worker
        cl.router                     # zenoh endpoint for clients (session_mode="client")
        cl.kill("w1")                 # SIGKILL
        cl.add_worker("w3")
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def free_port() -> int:
    """An unused TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def redis_server_binary() -> str | None:
    """The ``redis-server`` executable (Debian's ``redis-server`` package), or None."""
    return shutil.which("redis-server")


@dataclass
class Worker:
    """One ``uniad serve`` process of the cluster."""

    worker_id: str
    port: int
    proc: subprocess.Popen
    log_path: Path
    started: float = field(default_factory=time.monotonic)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""


class LocalCluster:
    """Redis + ``uniad router`` + ``n`` workers (ids ``w0``.. unless named) in ``workdir``."""

    def __init__(
        self,
        n: int,
        workdir: Path,
        *,
        models_dir: Path | None = None,
        threads: int | None = None,
        max_concurrent_streams: int = 2,
        prefix: str = "uniad",
        env: dict[str, str] | None = None,
        log_level: str = "warning",
    ) -> None:
        self.n = n
        self.workdir = Path(workdir)
        self.models_dir = models_dir
        self.threads = threads
        self.max_concurrent_streams = max_concurrent_streams
        self.prefix = prefix
        self.env = dict(env or {})
        self.log_level = log_level
        self.redis_port = free_port()
        self.router_port = free_port()
        self.workers: dict[str, Worker] = {}
        self._redis: subprocess.Popen | None = None
        self._router: subprocess.Popen | None = None

    @property
    def store_url(self) -> str:
        return f"redis://127.0.0.1:{self.redis_port}/0"

    @property
    def router(self) -> str:
        """The zenoh endpoint of the router (clients: ``session_mode="client"``)."""
        return f"tcp/127.0.0.1:{self.router_port}"

    # --- life cycle ---------------------------------------------------------------------------
    def start(self, timeout_s: float = 180.0) -> LocalCluster:
        self.workdir.mkdir(parents=True, exist_ok=True)
        binary = redis_server_binary()
        if binary is None:
            raise RuntimeError(
                "redis-server is not installed: apt-get install redis-server (docs/SCALING.md)"
            )
        self._redis = subprocess.Popen(
            [
                binary,
                "--port",
                str(self.redis_port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(self.workdir),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self._router = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uniad.cli",
                "router",
                "--listen",
                self.router,
                "--log-level",
                "warning",
            ],
            stdout=subprocess.DEVNULL,
            stderr=open(self.workdir / "router.log", "wb"),  # noqa: SIM115
        )
        self._wait_port(self.redis_port, 20.0, "redis-server")
        self._wait_port(self.router_port, 30.0, "uniad router")
        for i in range(self.n):
            self.add_worker(f"w{i}", wait=False)
        self.wait_ready(timeout_s)
        return self

    def add_worker(self, worker_id: str, wait: bool = True, timeout_s: float = 180.0) -> Worker:
        """Start one more worker; with ``wait``, return once every worker sees it."""
        port = free_port()
        cmd = [
            sys.executable, "-m", "uniad.cli", "serve", "--port", str(port),
            "--zenoh-mode", "client", "--zenoh-connect", self.router,
            "--zenoh-prefix", self.prefix, "--cluster-store", self.store_url,
            "--worker-id", worker_id,
            "--max-concurrent-streams", str(self.max_concurrent_streams),
            "--log-level", self.log_level,
        ]  # fmt: skip
        if self.models_dir is not None:
            cmd += ["--models", str(self.models_dir)]
        if self.threads is not None:
            cmd += ["--threads", str(self.threads)]
        log_path = self.workdir / f"{worker_id}.log"
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.DEVNULL,
            stderr=open(log_path, "wb"),  # noqa: SIM115
            env={**os.environ, **self.env},
        )
        w = Worker(worker_id, port, proc, log_path)
        self.workers[worker_id] = w
        if wait:
            self.wait_ready(timeout_s)
        return w

    def wait_ready(self, timeout_s: float = 180.0) -> None:
        """Until every started worker answers /readyz and the router sees all their tokens."""
        import httpx

        deadline = time.monotonic() + timeout_s
        pending = {wid for wid, w in self.workers.items() if w.alive()}
        while pending:
            for wid in sorted(pending):
                w = self.workers[wid]
                if not w.alive():
                    raise RuntimeError(f"worker {wid} exited:\n{w.log_tail()}")
                try:
                    if httpx.get(w.url + "/readyz", timeout=2).status_code == 200:
                        pending.discard(wid)
                except httpx.HTTPError:
                    pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"workers {sorted(pending)} not ready within {timeout_s} s")
            time.sleep(0.1)
        want = {wid for wid, w in self.workers.items() if w.alive()}
        while set(self.live()) != want:
            if time.monotonic() > deadline:
                raise RuntimeError(f"live set {self.live()} is not {sorted(want)}")
            time.sleep(0.1)
        time.sleep(0.3)  # the workers' own subscribers get the same events

    def live(self) -> list[str]:
        """Worker ids whose liveliness tokens the router holds now."""
        import zenoh

        from uniad.wire import zenoh_config

        s = zenoh.open(zenoh_config(listen=[], connect=[self.router], mode="client"))
        try:
            key = f"{self.prefix}/@cluster/workers/*"
            return sorted(
                str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in s.liveliness().get(key, timeout=2.0)
                if r.ok is not None
            )
        finally:
            s.close()

    def kill(self, worker_id: str) -> float:
        """SIGKILL a worker (no clean-up at all); -> the time.monotonic() of the kill."""
        w = self.workers[worker_id]
        t = time.monotonic()
        w.proc.send_signal(signal.SIGKILL)
        w.proc.wait(timeout=10)
        return t

    def store(self) -> Any:
        """A redis client of the store (tests read the records)."""
        import redis

        return redis.Redis.from_url(self.store_url)

    def stop(self) -> None:
        for w in self.workers.values():
            if w.alive():
                w.proc.terminate()
        for w in self.workers.values():
            try:
                w.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait(timeout=10)
        for p in (self._router, self._redis):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)

    @staticmethod
    def _wait_port(port: int, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError(f"{what} did not listen on 127.0.0.1:{port} within {timeout_s} s")

    def __enter__(self) -> LocalCluster:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()

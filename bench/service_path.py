"""The service path of ``uniad bench``: the real server (``uniad serve``) in a subprocess on
127.0.0.1, HTTP multipart and zenoh clients at several concurrent stream counts.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from uniad.bench.report import percentiles


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- service path ----------------------------------------------------------------------------
class _Server:
    """``uniad serve`` in a subprocess on loopback, stopped on exit."""

    def __init__(
        self,
        models_dir: Path,
        threads: int,
        streams: int,
        provider: str = "auto",
        precision: str = "fp32",
    ) -> None:
        self.port, self.zport = _free_port(), _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.zenoh = f"tcp/127.0.0.1:{self.zport}"
        cmd = [
            sys.executable,
            "-m",
            "uniad.cli",
            "serve",
            "--models",
            str(models_dir),
            "--port",
            str(self.port),
            "--zenoh-listen",
            self.zenoh,
            "--threads",
            str(threads),
            "--provider",
            provider,
            "--precision",
            precision,
            "--max-concurrent-streams",
            str(streams),
            "--log-level",
            "warning",
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def __enter__(self) -> _Server:
        import httpx

        deadline = time.time() + 120
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"uniad serve exited: {self.proc.stderr.read().decode()[-2000:]}"
                )
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise RuntimeError("uniad serve did not become ready within 120 s")

    def __exit__(self, *exc: object) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _service_run(
    server: _Server,
    transport: str,
    streams: int,
    frames: list[Any],
    cal: dict[str, Any],
    label: str,
) -> dict[str, Any]:
    """``streams`` clients, each sending ``frames`` in order on its own stream (closed loop).

    Frames per second counts the frames alone: every client is connected (a zenoh session
    opens and waits for the service's declarations, an HTTP client does not) and its stream
    registered before the clock starts, so that the transports are compared on frames."""
    from uniad.clients.http_client import HttpClient
    from uniad.clients.zenoh_client import ZenohClient

    lat: list[float] = []
    decode: list[float] = []
    overhead: list[float] = []
    lost = [0]
    lock = threading.Lock()

    ready = threading.Barrier(streams + 1)

    def client(k: int) -> None:
        sid = f"bench-{transport}-{label}-{streams}-{k}"
        c: Any = None
        try:
            c = (
                HttpClient(server.url, sid)
                if transport == "http"
                else ZenohClient(server.zenoh, sid)
            )
            c.register_stream(cal)
        except Exception:  # noqa: BLE001 - the stream's frames are counted lost
            with lock:
                lost[0] += len(frames)
            if c is not None:
                c.close()
            return
        finally:
            ready.wait()
        try:
            for fr in frames:
                t0 = time.perf_counter()
                try:
                    res = c.send_frame(fr.images, fr.meta)
                except Exception:  # noqa: BLE001 - a lost frame is counted, not fatal
                    with lock:
                        lost[0] += 1
                    continue
                ms = (time.perf_counter() - t0) * 1000.0
                tm = res.get("timing_ms") or {}
                compute = float(tm.get("total", 0.0)) - float(tm.get("decode", 0.0))
                with lock:
                    lat.append(ms)
                    decode.append(float(tm.get("decode", 0.0)))
                    overhead.append(ms - compute - float(tm.get("queue", 0.0)))
        finally:
            c.close()

    threads = [threading.Thread(target=client, args=(k,)) for k in range(streams)]
    for t in threads:
        t.start()
    ready.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {
        "transport": transport,
        "image_size": label,
        "streams": streams,
        "frames": streams * len(frames),
        "lost": lost[0],
        "latency_ms": percentiles(lat),
        "throughput_fps": round(len(lat) / wall, 3) if wall > 0 else None,
        "decode_ms_p50": percentiles(decode)["p50"],
        "overhead_ms_p50": percentiles(overhead)["p50"],
        "overhead_note": "client latency - (server total - decode) - queue: decode + transport + HTTP/zenoh + JSON",
    }


def service_bench(
    models_dir: Path,
    scenes: dict[str, tuple[Any, str]],
    streams: list[int],
    n: int,
    threads: int,
    provider: str = "auto",
    precision: str = "fp32",
) -> dict[str, Any]:
    from uniad.clients.replay import replay_frames

    runs = []
    with _Server(models_dir, threads, max(streams), provider, precision) as server:
        for label, (ds, name) in scenes.items():
            cal, it, _ = replay_frames(ds.dataroot, name, max_frames=n)
            frames = list(it)
            for transport in ("http", "zenoh"):
                for k in streams:
                    runs.append(_service_run(server, transport, k, frames, cal, label))
                    r = runs[-1]
                    print(
                        f"  {transport:5s} {label:9s} streams={k}: p50 {r['latency_ms']['p50']} ms, "
                        f"{r['throughput_fps']} fps, lost {r['lost']}"
                    )
    return {"runs": runs, "frames_per_stream": n}

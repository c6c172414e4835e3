"""``uniad bench --cluster N``: the service spread over 1..N local workers (docs/SCALING.md).

For each worker count k = 1..N a fresh :class:`uniad.service.cluster_local.LocalCluster`
(Redis, ``uniad router``, k ``uniad serve`` workers) serves ``--streams`` (the largest count)
concurrent streams of ``--service-frames`` frames each, closed loop, every client sending over
HTTP to the workers in turn (most frames are forwarded to their owner, as a load balancer in
front of the workers would have them) or over zenoh through the router; frames per second is
counted over the frames alone (the clients are connected and the streams registered first).
With N >= 2 the failover pause follows: one stream over HTTP and one over zenoh on the same
worker, that worker killed with SIGKILL while a frame of each is in flight; the pause is the
time from the kill to that frame's answer (the client retries it on another worker).
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from uniad.bench.report import percentiles


def _throughput(
    cl: Any, transport: str, streams: int, frames: list[Any], cal: dict, tag: str
) -> dict[str, Any]:
    from uniad.clients.http_client import HttpClient
    from uniad.clients.zenoh_client import ZenohClient

    urls = [w.url for w in cl.workers.values()]
    clients = []
    for k in range(streams):
        sid = f"bench-{tag}-{transport}-{k}"
        if transport == "http":
            c: Any = HttpClient(urls[k % len(urls)], sid, retry_s=30)
        else:
            c = ZenohClient(cl.router, sid, session_mode="client", retry_s=30)
        c.register_stream(cal)
        clients.append(c)
    lat: list[float] = []
    lost = [0]
    lock = threading.Lock()
    start = threading.Barrier(streams + 1)

    def run(c: Any) -> None:
        start.wait()
        for fr in frames:
            t0 = time.perf_counter()
            try:
                c.send_frame(fr.images, fr.meta)
            except Exception:  # noqa: BLE001 - counted
                with lock:
                    lost[0] += 1
                continue
            with lock:
                lat.append((time.perf_counter() - t0) * 1000.0)

    threads = [threading.Thread(target=run, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in clients:
        try:
            c.delete_stream()
        finally:
            c.close()
    return {
        "transport": transport,
        "workers": len(cl.workers),
        "streams": streams,
        "frames": len(lat),
        "lost": lost[0],
        "throughput_fps": round(len(lat) / wall, 3) if wall > 0 else None,
        "latency_ms": percentiles(lat),
    }


def _failover(cl: Any, frames: list[Any], cal: dict) -> dict[str, Any]:
    from uniad.clients.http_client import HttpClient
    from uniad.clients.zenoh_client import ZenohClient
    from uniad.service.cluster import rendezvous_owner

    live = sorted(cl.workers)
    victim = rendezvous_owner("bench-failover-0", live)
    sids = [
        s
        for s in (f"bench-failover-{i}" for i in range(500))
        if rendezvous_owner(s, live) == victim
    ][:2]
    urls = [cl.workers[victim].url] + [cl.workers[w].url for w in live if w != victim]
    h = HttpClient(urls, sids[0], retry_s=60)
    z = ZenohClient(cl.router, sids[1], session_mode="client", retry_s=60)
    half = max(1, len(frames) // 2)
    answered: dict[str, float] = {}
    try:
        for c in (h, z):
            c.register_stream(cal)
            for fr in frames[:half]:
                c.send_frame(fr.images, fr.meta)

        def one(c: Any, name: str) -> None:
            c.send_frame(frames[half].images, frames[half].meta)
            answered[name] = time.monotonic()

        threads = [
            threading.Thread(target=one, args=(h, "http")),
            threading.Thread(target=one, args=(z, "zenoh")),
        ]
        for t in threads:
            t.start()
        time.sleep(0.05)
        killed = cl.kill(victim)
        for t in threads:
            t.join(timeout=120)
        for c in (h, z):
            for fr in frames[half + 1 :]:
                c.send_frame(fr.images, fr.meta)
        return {
            "killed": victim,
            "pause_s": {k: round(v - killed, 3) for k, v in answered.items()},
            "retries": {"http": h.retries, "zenoh": z.retries},
            "frames_per_stream": len(frames),
        }
    finally:
        h.close()
        z.close()


def cluster_bench(args: Any) -> int:
    """Run the cluster benchmark of ``args`` (``uniad bench`` flags); writes
    ``bench_cluster.json`` and ``bench_cluster.md`` under ``--out``."""
    from uniad.bench.machine import cpu_info
    from uniad.clients.replay import replay_frames
    from uniad.service.cluster_local import LocalCluster
    from uniad.world.generate import open_scene

    n_max = int(args.cluster)
    streams = max(int(x) for x in str(args.streams).split(",") if x.strip())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="uniad_bench_cluster_") as tmp:
        ds, name = open_scene(
            args.data, args.scene, args.service_frames, (224, 128), args.seed, Path(tmp)
        )
        cal, it, _ = replay_frames(ds.dataroot, name, max_frames=args.service_frames)
        frames = list(it)
        models = Path(args.models) if args.models else None
        runs = []
        failover = None
        for k in range(1, n_max + 1):
            print(f"cluster of {k} worker(s): {streams} streams x {len(frames)} frames ...")
            with LocalCluster(
                k, Path(tmp) / f"cluster{k}", models_dir=models, threads=args.threads
            ) as cl:
                for transport in ("http", "zenoh"):
                    r = _throughput(cl, transport, streams, frames, cal, f"{k}")
                    runs.append(r)
                    print(
                        f"  {transport:5s} workers={k}: {r['throughput_fps']} frames/s, p50 "
                        f"{r['latency_ms']['p50']} ms, lost {r['lost']}"
                    )
                if k == n_max and k >= 2:
                    failover = _failover(cl, frames, cal)
                    print(f"  failover: {failover}")
    base = {r["transport"]: r["throughput_fps"] for r in runs if r["workers"] == 1}
    for r in runs:
        b = base.get(r["transport"])
        r["over_one_worker"] = round(r["throughput_fps"] / b, 3) if b else None
    report = {
        "machine": cpu_info(),
        "cpus": os.cpu_count(),
        "image_size": "224x128",
        "streams": streams,
        "frames_per_stream": len(frames),
        "threads_per_worker": args.threads,
        "runs": runs,
        "failover": failover,
    }
    (out / "bench_cluster.json").write_text(json.dumps(report, indent=2))
    lines = [
        "| transport | workers | frames/s | over 1 worker | p50 ms | lost |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['transport']} | {r['workers']} | {r['throughput_fps']} | "
            f"{r['over_one_worker']} | {r['latency_ms']['p50']} | {r['lost']} |"
        )
    if failover:
        lines.append("")
        lines.append(
            f"failover (kill -9 of {failover['killed']}, a frame in flight): pause "
            + ", ".join(f"{k} {v} s" for k, v in failover["pause_s"].items())
        )
    md = "\n".join(lines) + "\n"
    (out / "bench_cluster.md").write_text(md)
    print(md)
    print(f"wrote {out / 'bench_cluster.json'}, {out / 'bench_cluster.md'}")
    return 0

"""The cluster (docs/SCALING.md) through real processes on 127.0.0.1: a Redis store, a zenoh
router (`uniad router`) and `uniad serve` workers; clients over HTTP (any worker) and zenoh
(the router). Results are compared with the runtime called directly on the same frames."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.fixtures.service import run_direct, strip_timing
from uniad.clients.http_client import HttpClient
from uniad.clients.zenoh_client import ZenohClient
from uniad.service.cluster import StateStore, rendezvous_owner
from uniad.service.cluster_local import LocalCluster, free_port, redis_server_binary

pytestmark = pytest.mark.skipif(
    redis_server_binary() is None,
    reason="redis-server is not installed (apt-get install redis-server; .ci/run installs it)",
)

FRAMES = 30  # the 12 streams x 30 frames
STREAMS = 12


# --- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene30(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, list]:
    """(calibration, frames) of one synthetic scene of 30 keyframes at 224 x 128."""
    from uniad.clients.replay import replay_frames
    from uniad.dataset import NuScenesDataset
    from uniad.world.generate import generate_world

    root = generate_world(
        tmp_path_factory.mktemp("cluster_world"),
        scenes=1,
        seed=3,
        image_size_wh=(224, 128),
        frames=FRAMES,
        workers=1,
        val_fraction=0.0,
        progress=False,
    )
    scene = NuScenesDataset(root).scene_names()[0]
    calibration, frames, _ = replay_frames(root, scene, FRAMES)
    frames = list(frames)
    assert len(frames) == FRAMES
    return calibration, frames


@pytest.fixture(scope="module")
def reference30(scene30: tuple[dict, list]) -> list[dict[str, Any]]:
    """The single-process run of the same frames: the bundled model the workers serve, its
    runtime called directly (one intra-op thread, as the workers run)."""
    from uniad.runtime.orchestrator import Runtime

    calibration, frames = scene30
    return [strip_timing(r) for r in run_direct(Runtime(None, threads=1), calibration, frames)]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Any:
    with LocalCluster(3, tmp_path_factory.mktemp("cluster"), threads=1) as cl:
        yield cl


@pytest.fixture()
def redis_url(tmp_path: Path) -> Any:
    port = free_port()
    proc = subprocess.Popen(
        [redis_server_binary(), "--port", str(port), "--bind", "127.0.0.1", "--save", "",
         "--appendonly", "no", "--dir", str(tmp_path)],
        stdout=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            time.sleep(0.05)
    try:
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _record(cl: LocalCluster, sid: str) -> dict[str, str]:
    raw = cl.store().hgetall(f"uniad:stream:{sid}")
    return {k.decode(): v.decode() for k, v in raw.items() if k != b"state"}


def _alive(cl: LocalCluster) -> list[str]:
    return sorted(w for w, x in cl.workers.items() if x.alive())


# --- no processes: hashing and the store ------------------------------------------------------
def test_rendezvous_moves_only_the_streams_of_the_worker_that_comes_or_goes() -> None:
    sids = [f"car-{i}" for i in range(400)]
    three = ["w0", "w1", "w2"]
    before = {s: rendezvous_owner(s, three) for s in sids}
    assert before == {s: rendezvous_owner(s, list(reversed(three))) for s in sids}
    assert set(before.values()) == set(three)  # spread over all of them
    joined = {s: rendezvous_owner(s, [*three, "w3"]) for s in sids}
    moved = {s for s in sids if joined[s] != before[s]}
    assert moved and all(joined[s] == "w3" for s in moved)  # only to the newcomer
    left = {s: rendezvous_owner(s, ["w0", "w2"]) for s in sids}
    assert all(left[s] == before[s] for s in sids if before[s] != "w1")  # only w1's move


def test_store_compare_and_set_and_results_by_timestamp(redis_url: str) -> None:
    st = StateStore(redis_url, namespace="t", ttl_s=60, keep_results=3)
    st.ping()
    assert st.fetch("s", 1, None) is None
    common = {"worker": "w0", "summary": {"frames_processed": 0}, "cameras": ["CAM_FRONT"]}
    seq0 = st.commit("s", None, b"S0", timestamp=None, result=None, clear_results=True, **common)
    got = st.fetch("s", 10, None)
    assert got.seq == seq0 and got.state == b"S0" and got.result is None
    assert st.fetch("s", 10, seq0).state is None  # up to date: no snapshot sent
    seq1 = st.commit("s", seq0, b"S1", timestamp=10, result=b"R10", clear_results=False, **common)
    assert seq1 != seq0
    # a second writer from the old sequence is refused
    stale = st.commit("s", seq0, b"X", timestamp=11, result=b"X", clear_results=False, **common)
    assert stale is None
    got = st.fetch("s", 10, seq0)
    assert got.state == b"S1" and got.result == b"R10"  # frame 10 is answered from the store
    seq = seq1
    for ts in (20, 30, 40):
        seq = st.commit("s", seq, b"S", timestamp=ts, result=b"R", clear_results=False, **common)
    assert st.fetch("s", 10, seq).result is None  # only the last 3 results are kept
    assert st.fetch("s", 20, seq).result == b"R"
    assert st.record("s")["ts"] == "40"
    st.delete("s")
    assert st.fetch("s", 40, None) is None


def test_a_store_that_does_not_answer_is_a_503_not_a_bug() -> None:
    from uniad.service.errors import ServiceError

    st = StateStore(f"redis://user:hunter2@127.0.0.1:{free_port()}/0", timeout_s=1.0)
    with pytest.raises(RuntimeError, match="cannot reach the cluster store") as down:
        st.ping()
    with pytest.raises(ServiceError) as e:
        st.fetch("s", 1, None)
    assert (e.value.status, e.value.code) == (503, "store_unavailable")
    assert "hunter2" not in str(down.value) + e.value.message  # the password is never shown


def test_router_with_logins_refuses_peers_without_one(tmp_path: Path) -> None:
    """`uniad router --auth-file`: a worker and a client with logins reach each other through
    it; a session without a login gets nothing."""
    import zenoh

    from uniad.service.cluster import run_router
    from uniad.wire import zenoh_config

    auth = tmp_path / "logins.txt"
    auth.write_text("worker:wpass\ncar:cpass\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    t = threading.Thread(target=run_router, args=([ep], []), kwargs={"stop": stop,
                         "auth_file": str(auth)}, daemon=True)  # fmt: skip
    t.start()

    def session(user: str | None, password: str | None) -> Any:
        deadline = time.monotonic() + 10
        while True:
            try:
                return zenoh.open(
                    zenoh_config(connect=[ep], mode="client", user=user, password=password)
                )
            except Exception:
                if user is None or time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    try:
        w = session("worker", "wpass")
        w.declare_queryable("uniad/s/status", lambda q: (q.reply(q.key_expr, b"ok"), q.drop()))
        c = session("car", "cpass")
        time.sleep(0.3)
        assert [r.ok.payload.to_bytes() for r in c.get("uniad/s/status", timeout=5)] == [b"ok"]
        try:
            anon = session(None, None)
        except Exception:
            anon = None  # refused at once: no session at all
        if anon is not None:
            assert list(anon.get("uniad/s/status", timeout=1)) == []
            anon.close()
        c.close()
        w.close()
    finally:
        stop.set()
        t.join(timeout=10)


def test_cluster_settings_are_validated() -> None:
    from pydantic import ValidationError

    from uniad.service.settings import Settings

    ok = Settings(
        zenoh_mode="client",
        zenoh_connect=["tcp/127.0.0.1:7447"],
        cluster_store="redis://127.0.0.1:6379/0",
        worker_id="w-1",
    )
    assert ok.cluster_worker_id == "w-1"
    assert Settings().cluster_store is None and Settings().zenoh_mode == "peer"
    for bad, why in (
        ({"zenoh_mode": "client"}, "needs UNIAD_ZENOH_CONNECT"),
        ({"cluster_store": "http://x"}, "Redis URL"),
        ({"cluster_store": "redis://127.0.0.1:6379/0", "zenoh_enabled": False}, "needs zenoh"),
        ({"worker_id": "a/b"}, "invalid worker id"),
        ({"zenoh_mode": "router"}, "peer or client"),
    ):
        with pytest.raises(ValidationError, match=why):
            Settings(**bad)


# --- through real processes -------------------------------------------------------------------
@pytest.mark.slow
def test_three_workers_twelve_streams_http_and_zenoh_answer_every_frame_once_in_order(
    cluster: LocalCluster, scene30: tuple[dict, list], reference30: list[dict]
) -> None:
    """12 streams x 30 frames at once, each frame alternately over HTTP (to a worker that
    mostly does not own the stream: forwarded) and over zenoh (the router): every frame
    answered once, in order, equal to the single-process run."""
    calibration, frames = scene30
    workers = _alive(cluster)
    results: dict[str, list[dict]] = {}
    errors: list[BaseException] = []

    def stream(k: int) -> None:
        sid = f"fleet-{k}"
        try:
            url = cluster.workers[workers[k % len(workers)]].url
            with (
                HttpClient(url, sid) as h,
                ZenohClient(cluster.router, sid, session_mode="client") as z,
            ):
                assert h.register_stream(calibration)["created"] is True
                out = []
                for i, fr in enumerate(frames):
                    c = h if i % 2 == 0 else z
                    out.append(c.send_frame(fr.images, fr.meta))
                assert h.status()["frames_processed"] == FRAMES
                h.delete_stream()
            results[sid] = out
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=stream, args=(k,)) for k in range(STREAMS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(results) == STREAMS
    for sid, out in results.items():
        assert [r["frame_index"] for r in out] == list(range(FRAMES)), sid
        assert [r["stream_id"] for r in out] == [sid] * FRAMES
        for i, (got, want) in enumerate(zip(out, reference30, strict=True)):
            assert strip_timing(got) == want, f"{sid} frame {i} differs from one process"
    owners = {rendezvous_owner(sid, workers) for sid in results}
    assert len(owners) >= 2, owners  # the streams were spread


def test_a_joining_worker_takes_only_the_streams_that_hash_to_it_with_their_state(
    cluster: LocalCluster, scene30: tuple[dict, list], reference30: list[dict]
) -> None:
    calibration, frames = scene30
    before_workers = _alive(cluster)
    sids = [f"join-{k}" for k in range(STREAMS)]
    clients = {
        sid: HttpClient([cluster.workers[w].url for w in before_workers], sid, retry_s=30)
        for sid in sids
    }
    out: dict[str, list[dict]] = {sid: [] for sid in sids}
    for sid, c in clients.items():
        c.register_stream(calibration)
        for fr in frames[:3]:
            out[sid].append(c.send_frame(fr.images, fr.meta))
    owner_before = {sid: _record(cluster, sid)["worker"] for sid in sids}
    assert owner_before == {sid: rendezvous_owner(sid, before_workers) for sid in sids}

    new = f"w{len(cluster.workers)}"
    cluster.add_worker(new)
    after_workers = _alive(cluster)
    for sid, c in clients.items():
        for fr in frames[3:6]:
            out[sid].append(c.send_frame(fr.images, fr.meta))
    owner_after = {sid: _record(cluster, sid)["worker"] for sid in sids}
    moved = {sid for sid in sids if owner_after[sid] != owner_before[sid]}
    expected = {sid for sid in sids if rendezvous_owner(sid, after_workers) == new}
    assert expected, "no test stream hashes to the new worker: pick other stream ids"
    assert moved == expected
    assert all(owner_after[sid] == new for sid in moved)
    for sid in sids:  # the moved streams went on from their state: same results as one process
        assert [strip_timing(r) for r in out[sid]] == reference30[:6], sid
        clients[sid].delete_stream()
        clients[sid].close()


def test_kill_9_of_the_owner_mid_stream_loses_no_frame_and_answers_none_twice(
    cluster: LocalCluster, scene30: tuple[dict, list], reference30: list[dict]
) -> None:
    """Two streams (one over HTTP, one over zenoh) owned by one worker; that worker is killed
    with SIGKILL while a frame of each is in flight. Both streams go on on other workers, every
    frame answered once, results (track ids included) equal to an uninterrupted run."""
    calibration, frames = scene30
    live = _alive(cluster)
    assert len(live) >= 2
    victim = rendezvous_owner("failover-0", live)
    sids = [s for s in (f"failover-{i}" for i in range(200)) if rendezvous_owner(s, live) == victim]
    sid_http, sid_zenoh = sids[:2]
    urls = [cluster.workers[victim].url] + [cluster.workers[w].url for w in live if w != victim]
    h = HttpClient(urls, sid_http, retry_s=60)
    z = ZenohClient(cluster.router, sid_zenoh, session_mode="client", retry_s=60)
    n, kill_at = 16, 8
    out: dict[str, list[dict]] = {sid_http: [], sid_zenoh: []}
    answered_at: dict[str, float] = {}
    try:
        for c in (h, z):
            c.register_stream(calibration)
        for fr in frames[:kill_at]:
            out[sid_http].append(h.send_frame(fr.images, fr.meta))
            out[sid_zenoh].append(z.send_frame(fr.images, fr.meta))
        assert _record(cluster, sid_http)["worker"] == victim

        def in_flight(c: Any, sid: str) -> None:
            fr = frames[kill_at]
            out[sid].append(c.send_frame(fr.images, fr.meta))
            answered_at[sid] = time.monotonic()

        threads = [
            threading.Thread(target=in_flight, args=(h, sid_http)),
            threading.Thread(target=in_flight, args=(z, sid_zenoh)),
        ]
        for t in threads:
            t.start()
        time.sleep(0.05)
        killed = cluster.kill(victim)
        for t in threads:
            t.join(timeout=120)
        pauses = {sid: round(t - killed, 3) for sid, t in answered_at.items()}
        print(f"failover pause (kill -9 to the in-flight frame's answer): {pauses} s")
        for fr in frames[kill_at + 1 : n]:
            out[sid_http].append(h.send_frame(fr.images, fr.meta))
            out[sid_zenoh].append(z.send_frame(fr.images, fr.meta))
        survivors = _alive(cluster)
        for sid in (sid_http, sid_zenoh):
            rec = _record(cluster, sid)
            assert rec["worker"] in survivors and rec["worker"] != victim
            assert rec["frames"] == str(n)  # processed once each: no frame lost or run twice
            got = out[sid]
            assert [r["frame_index"] for r in got] == list(range(n)), sid
            for i, (r, want) in enumerate(zip(got, reference30[:n], strict=True)):
                assert strip_timing(r) == want, f"{sid} frame {i} differs after the failover"
        assert h.retries + z.retries >= 1  # the in-flight frames were sent again
    finally:
        h.close()
        z.close()


def test_a_frame_sent_again_is_answered_from_the_store_not_run_twice(
    cluster: LocalCluster, scene30: tuple[dict, list], reference30: list[dict]
) -> None:
    """The same frame (stream, timestamp) sent again -- what a client does when the worker
    that had it died -- over HTTP or zenoh gets the stored answer; the stream is not stepped
    again (a single process would answer 409 non_monotonic_timestamp)."""
    calibration, frames = scene30
    live = _alive(cluster)
    sid = "again-0"
    other = next(w for w in live if w != rendezvous_owner(sid, live))
    with (
        HttpClient(cluster.workers[other].url, sid) as h,
        ZenohClient(cluster.router, sid, session_mode="client") as z,
    ):
        h.register_stream(calibration)
        meta = {**frames[0].meta, "request_id": "frame-0"}
        first = h.send_frame(frames[0].images, meta)
        assert z.send_frame(frames[0].images, meta) == first
        assert h.send_frame(frames[0].images, meta) == first
        assert h.status()["frames_processed"] == 1
        second = z.send_frame(frames[1].images, frames[1].meta)
        assert [strip_timing(first), strip_timing(second)] == reference30[:2]
        assert h.status()["frames_processed"] == 2
        h.delete_stream()


def test_back_pressure_of_the_owner_reaches_the_http_client_of_another_worker(
    cluster: LocalCluster, scene30: tuple[dict, list]
) -> None:
    """More frames of one stream at once than the owner queues (UNIAD_MAX_QUEUE_PER_STREAM=8),
    all sent to a worker that does not own it: the excess gets the owner's 503 `overloaded`
    with Retry-After through the hop, and nothing else fails but by the stream's own rules."""
    import httpx

    calibration, frames = scene30
    live = _alive(cluster)
    sid = next(s for s in (f"bp-{i}" for i in range(100)) if rendezvous_owner(s, live) != live[0])
    url = cluster.workers[live[0]].url
    HttpClient(url, sid).register_stream(calibration)
    fr = frames[0]
    files = [(c, (f"{c}.jpg", b, "image/jpeg")) for c, b in fr.images.items()]
    answers: list[httpx.Response] = []
    lock = threading.Lock()

    def post(i: int) -> None:
        meta = {**fr.meta, "timestamp": fr.meta["timestamp"] + i}
        r = httpx.post(
            f"{url}/v1/streams/{sid}/frames",
            files=files,
            data={"meta": json.dumps(meta)},
            timeout=120,
        )
        with lock:
            answers.append(r)

    threads = [threading.Thread(target=post, args=(i,)) for i in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    codes = sorted(r.status_code for r in answers)
    busy = [r for r in answers if r.status_code == 503]
    assert busy, codes
    assert all(r.json()["error"]["code"] == "overloaded" for r in busy)
    assert all(r.headers.get("retry-after") for r in busy)
    assert set(codes) <= {200, 409, 503}, codes  # 409: a later timestamp arrived first
    assert any(c == 200 for c in codes)
    HttpClient(url, sid).delete_stream()

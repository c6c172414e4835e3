"""The service over real HTTP (uvicorn on 127.0.0.1, ephemeral port): results equal the runtime
called directly, streams are independent, state snapshots restore exactly."""

from __future__ import annotations

import threading

import httpx
import pytest

from tests.fixtures.service import SCENE_FRAMES, SHORT, strip_timing
from uniad.clients.http_client import HttpClient, calibration_json


def _replay(url: str, stream_id: str, calibration: dict, frames: list) -> list[dict]:
    with HttpClient(url, stream_id) as c:
        status = c.register_stream(calibration)
        assert status["created"] is True and status["frames_processed"] == 0
        return [c.send_frame(fr.images, fr.meta) for fr in frames]


@pytest.fixture(scope="module")
def http_replay(live_service, service_scene) -> list[dict]:
    """The 10-frame scene replayed once over HTTP (shared by the tests below)."""
    calibration, frames = service_scene
    return _replay(live_service.url, "http-replay", calibration, frames)


def test_replay_over_http_equals_the_runtime_called_directly(
    live_service, service_scene, reference_results, http_replay
) -> None:
    _, frames = service_scene
    results = http_replay
    assert len(results) == len(frames) == len(reference_results) == SCENE_FRAMES
    for i, (got, want) in enumerate(zip(results, reference_results, strict=True)):
        assert got["stream_id"] == "http-replay"
        assert got["frame_index"] == i and got["timestamp"] == frames[i].meta["timestamp"]
        assert strip_timing(got) == strip_timing(want), f"frame {i} differs"
        assert {"decode", "total", "queue"} <= set(got["timing_ms"])
        assert got["timing_ms"]["total"] >= got["timing_ms"]["decode"] > 0
    with HttpClient(live_service.url, "http-replay") as c:
        st = c.status()
    assert st["frames_processed"] == len(frames)
    assert st["last_timestamp"] == frames[-1].meta["timestamp"]


def test_track_ids_persist_across_frames(http_replay, reference_results) -> None:
    """The stream's temporal state is carried: the ids the service reports are the ones the
    runtime assigns with state, and an id, once born, is reported on later frames too."""
    ids = [[t["id"] for t in r["tracks"]] for r in http_replay]
    assert ids == [[t["id"] for t in r["tracks"]] for r in reference_results]
    assert any(ids), "no track was reported in 10 frames; the fixture model cannot test ids"
    carried = [set(a) & set(b) for a, b in zip(ids, ids[1:], strict=False)]
    assert any(carried), f"no track id was carried from one frame to the next: {ids}"
    for frame_ids in ids:  # ids are unique within a frame
        assert len(frame_ids) == len(set(frame_ids))


def test_four_streams_concurrently_equal_each_alone(
    live_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    frames = frames[:SHORT]  # 4 x 3 frames: concurrency, not length, is under test
    out: dict[str, list[dict]] = {}
    errors: list[BaseException] = []

    def worker(sid: str) -> None:
        try:
            out[sid] = _replay(live_service.url, sid, calibration, frames)
        except BaseException as e:  # surfaced below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(f"conc-{k}",)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    assert sorted(out) == [f"conc-{k}" for k in range(4)]
    want = [strip_timing(r) for r in reference_results[:SHORT]]
    for sid, results in out.items():
        assert [strip_timing(r) for r in results] == want, sid
        assert all(r["stream_id"] == sid for r in results)


def test_restored_snapshot_continues_exactly(
    live_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    with HttpClient(live_service.url, "snap-a") as a, HttpClient(live_service.url, "snap-b") as b:
        a.register_stream(calibration)
        for fr in frames[:3]:
            a.send_frame(fr.images, fr.meta)
        blob = a.get_state()
        assert isinstance(blob, bytes) and len(blob) > 0
        restored = b.put_state(blob)
        assert restored == {"stream_id": "snap-b", "restored_bytes": len(blob), "created": True}
        assert b.status()["frames_processed"] == 3
        assert b.get_state() == blob
        cont_a = [a.send_frame(fr.images, fr.meta) for fr in frames[3:5]]
        cont_b = [b.send_frame(fr.images, fr.meta) for fr in frames[3:5]]
    want = [strip_timing(r) for r in reference_results[3:5]]
    assert [strip_timing(r) for r in cont_a] == want
    assert [strip_timing(r) for r in cont_b] == want


def test_status_list_delete_and_models(live_service, service_scene) -> None:
    calibration, frames = service_scene
    url = live_service.url
    with HttpClient(url, "life") as c:
        c.register_stream(calibration)
        again = c.register_stream(calibration)  # replacing the calibration: 200, not created
        assert again["created"] is False
        c.send_frame(frames[0].images, frames[0].meta)
        listed = httpx.get(f"{url}/v1/streams").json()["streams"]
        assert "life" in [s["stream_id"] for s in listed]
        gone = c.delete_stream()
        assert gone["stream_id"] == "life" and gone["frames_processed"] == 1
    r = httpx.get(f"{url}/v1/streams/life")
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_stream"
    models = httpx.get(f"{url}/v1/models").json()
    assert models["name"] == live_service.engine.runtime.model_name
    assert set(models["graphs"]) == {
        "bev_encoder", "track", "track_update", "map", "motion", "occ", "planner"
    }  # fmt: skip
    assert all(len(g["sha256"]) == 64 for g in models["graphs"].values())
    rt = live_service.engine.runtime
    assert models["runtime"] == {
        "provider": rt.backend.provider,
        "precision": "auto",  # the default: each graph as its export names it, where it applies
        "graph_precision": rt.backend.graph_precision,
        "overlap": rt.overlap,
    }


def test_health_ready_and_metrics(live_service, service_scene) -> None:
    url = live_service.url
    assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
    assert httpx.get(f"{url}/readyz").json() == {"status": "ready"}
    calibration, frames = service_scene
    with HttpClient(url, "metrics") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        r = httpx.post(f"{url}/v1/streams/metrics/frames", files={"meta": (None, "{")})
        assert r.status_code == 400
    text = httpx.get(f"{url}/metrics").text
    assert 'uniad_stage_duration_seconds_bucket{le="0.001",stage="decode"}' in text
    assert 'stage="bev_encoder"' in text and 'stage="total"' in text
    assert (
        'uniad_requests_total{route="/v1/streams/{stream_id}/frames",status="200",transport="http"}'
        in text
    )
    assert 'uniad_errors_total{code="bad_meta",transport="http"}' in text
    assert "uniad_live_streams " in text and "uniad_queue_depth " in text


@pytest.mark.parametrize("path", ["/v1/streams/x/frames", "/v1/nope"])
def test_unknown_routes_and_methods_use_the_error_shape(live_service, path: str) -> None:
    r = httpx.get(live_service.url + path)
    assert r.status_code in (404, 405)
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}


def test_frame_options_reset_and_inline_calibration(
    live_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    with HttpClient(live_service.url, "options") as c:
        c.register_stream(calibration)
        r0 = c.send_frame(
            frames[0].images, {**frames[0].meta, "include_map": True, "include_occupancy": False}
        )
        assert r0["occupancy"] is None and isinstance(r0["map"], dict)
        assert strip_timing({**r0, "map": None, "occupancy": None}) == strip_timing(
            {**reference_results[0], "map": None, "occupancy": None}
        )
        inline = calibration_json(calibration)["cameras"]
        r1 = c.send_frame(frames[1].images, {**frames[1].meta, "cameras": inline})
        assert strip_timing(r1) == strip_timing(reference_results[1])  # same rig, inline
        # an earlier timestamp is fine with reset: the stream starts over (no 409)
        r = c.send_frame(frames[0].images, {**frames[0].meta, "reset": True})
        assert r["timestamp"] == frames[0].meta["timestamp"]
        assert c.status()["last_timestamp"] == frames[0].meta["timestamp"]

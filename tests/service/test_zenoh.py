"""The service over real zenoh peers on 127.0.0.1 (multicast scouting off): put/sub and the
queryable give the results of the runtime called directly; errors come back as error objects."""

from __future__ import annotations

import json
import queue
import time
from typing import Any

import cbor2
import pytest
import zenoh

from tests.fixtures.service import SCENE_FRAMES, strip_timing
from uniad.clients.http_client import HttpClient, calibration_json
from uniad.clients.zenoh_client import ZenohClient
from uniad.wire import ClientError, encode_frame, zenoh_config


def _endpoint(svc: Any) -> str:
    return svc.settings.zenoh_listen[0]


@pytest.fixture()
def raw_session(live_service) -> Any:
    """A bare zenoh peer connected to the service (for the plain put / sub parts of the contract)."""
    s = zenoh.open(zenoh_config(connect=[_endpoint(live_service)]))
    try:
        yield s
    finally:
        s.close()


def _results_of(session: Any, stream_id: str) -> tuple[Any, queue.Queue]:
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(
        f"uniad/{stream_id}/result", lambda s: q.put(json.loads(s.payload.to_bytes()))
    )
    return sub, q


def _wait_registered(session: Any, stream_id: str, timeout: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.get(f"uniad/{stream_id}/status", timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        time.sleep(0.05)
    raise AssertionError(f"stream {stream_id} was not registered over zenoh")


@pytest.mark.parametrize("mode", ["infer", "pubsub"])
def test_replay_over_zenoh_equals_the_runtime_called_directly(
    live_service, service_scene, reference_results, mode: str
) -> None:
    calibration, frames = service_scene
    assert len(frames) == SCENE_FRAMES
    sid = f"zenoh-{mode}"
    with ZenohClient(_endpoint(live_service), sid, mode=mode) as c:
        status = c.register_stream(calibration)
        assert status["stream_id"] == sid and status["created"] is True
        results = [c.send_frame(fr.images, fr.meta) for fr in frames]
        assert c.status()["frames_processed"] == len(frames)
    for i, (got, want) in enumerate(zip(results, reference_results, strict=True)):
        assert got["stream_id"] == sid and got["frame_index"] == i
        assert strip_timing(got) == strip_timing(want), f"{mode} frame {i} differs"
    ids = [[t["id"] for t in r["tracks"]] for r in results]
    assert any(set(a) & set(b) for a, b in zip(ids, ids[1:], strict=False)), ids


def test_zenoh_and_http_answer_the_same_json(live_service, service_scene) -> None:
    calibration, frames = service_scene
    with (
        ZenohClient(_endpoint(live_service), "same") as z,
        HttpClient(live_service.url, "same-h") as h,
    ):
        z.register_stream(calibration)
        h.register_stream(calibration)
        for fr in frames[:2]:
            rz, rh = z.send_frame(fr.images, fr.meta), h.send_frame(fr.images, fr.meta)
            assert set(rz) == set(rh)
            assert strip_timing(rz) == strip_timing(rh)


def test_plain_calibration_put_and_frame_put_publish_results(
    live_service, raw_session, service_scene, reference_results
) -> None:
    """The contract's keys used with bare zenoh: put calibration JSON, put CBOR frames,
    subscribe to results."""
    calibration, frames = service_scene
    sub, q = _results_of(raw_session, "raw")
    _wait_registered_query = raw_session.get("uniad/raw/status", timeout=5.0)
    assert list(_wait_registered_query)  # the service answers (unknown_stream): links are up
    raw_session.put("uniad/raw/calibration", json.dumps(calibration_json(calibration)))
    assert _wait_registered(raw_session, "raw")["frames_processed"] == 0
    for fr in frames[:3]:
        # as docs/SERVICE.md asks of clients: BLOCK, not zenoh's default DROP for puts
        raw_session.put(
            "uniad/raw/frame",
            encode_frame(fr.images, fr.meta),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
    got = [q.get(timeout=60) for _ in range(3)]
    sub.undeclare()
    assert [strip_timing(r) for r in got] == [strip_timing(r) for r in reference_results[:3]]


def test_zenoh_errors_are_error_objects_and_leave_the_stream_untouched(
    live_service, raw_session, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    sub, q = _results_of(raw_session, "zerr")
    with ZenohClient(_endpoint(live_service), "zerr") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()

        raw_session.put("uniad/zerr/frame", b"\xff not cbor")
        err = q.get(timeout=30)
        assert err["error"]["code"] == "bad_frame" and err["status"] == 400
        assert err["stream_id"] == "zerr" and err["source"] == "frame"

        raw_session.put("uniad/zerr/frame", encode_frame(frames[1].images, frames[0].meta))
        err = q.get(timeout=30)
        assert err["error"]["code"] == "non_monotonic_timestamp" and err["status"] == 409
        assert err["timestamp"] == frames[0].meta["timestamp"]

        no_front = {k: v for k, v in frames[1].images.items() if k != "CAM_FRONT"}
        for images, meta, code in (
            (no_front, frames[1].meta, "missing_image"),
            ({**frames[1].images, "CAM_FRONT": b"nope"}, frames[1].meta, "bad_image"),
            (frames[1].images, {**frames[1].meta, "command": "up"}, "invalid_meta"),
        ):
            with pytest.raises(ClientError) as e:
                c.send_frame(images, meta)
            assert e.value.code == code
        payload = cbor2.dumps({"format": "uniad-frame", "version": 99, "images": {}})
        replies = list(raw_session.get("uniad/zerr/infer", payload=payload, timeout=30))
        assert len(replies) == 1 and replies[0].err is not None
        assert json.loads(replies[0].err.payload.to_bytes())["error"]["code"] == "bad_frame"

        raw_session.put("uniad/zerr/calibration", b"{not json")
        err = q.get(timeout=30)
        assert err["error"]["code"] == "bad_calibration" and err["source"] == "calibration"
        raw_session.put(
            "uniad/zerr/calibration", b'{"cameras": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
        )
        err = q.get(timeout=30)  # nested beyond the parser: a 400 error object, not a crash
        assert err["error"]["code"] == "bad_calibration" and err["status"] == 400
        with pytest.raises(ClientError) as e:
            c.register_stream({k: v for k, v in calibration.items() if k != "CAM_BACK"})
        assert e.value.code == "validation_error" and e.value.status == 422

        assert c.get_state() == before
        rest = [c.send_frame(fr.images, fr.meta) for fr in frames[1:3]]
    sub.undeclare()
    assert [strip_timing(r) for r in rest] == [strip_timing(r) for r in reference_results[1:3]]


def test_unknown_stream_over_zenoh(live_service, service_scene) -> None:
    _, frames = service_scene
    with ZenohClient(_endpoint(live_service), "nobody") as c:
        with pytest.raises(ClientError) as e:
            c.send_frame(frames[0].images, frames[0].meta)
        assert e.value.code == "unknown_stream" and e.value.status == 404
        with pytest.raises(ClientError) as e:
            c.get_state()
        assert e.value.code == "unknown_stream"


def test_zenoh_snapshot_restore_and_delete(live_service, service_scene, reference_results) -> None:
    calibration, frames = service_scene
    ep = _endpoint(live_service)
    with ZenohClient(ep, "zsnap-a") as a, ZenohClient(ep, "zsnap-b", mode="pubsub") as b:
        a.register_stream(calibration)
        for fr in frames[:4]:
            a.send_frame(fr.images, fr.meta)
        blob = a.get_state()
        assert b.put_state(blob) == {
            "stream_id": "zsnap-b",
            "restored_bytes": len(blob),
            "created": True,
        }
        cont = [b.send_frame(fr.images, fr.meta) for fr in frames[4:]]
        assert [strip_timing(r) for r in cont] == [strip_timing(r) for r in reference_results[4:]]
        a.delete_stream()
        with pytest.raises(ClientError) as e:
            a.status()
        assert e.value.code == "unknown_stream"
    metrics = HttpClient(live_service.url, "x")._http.get("/metrics").text
    assert 'uniad_frames_total{transport="zenoh"}' in metrics
    assert 'route="infer",status="200",transport="zenoh"' in metrics


def test_zenoh_client_reports_an_absent_service() -> None:
    from tests.fixtures.service import free_port

    with pytest.raises(ClientError) as e:
        ZenohClient(f"tcp/127.0.0.1:{free_port()}", "s", connect_timeout_s=1.0)
    assert e.value.code == "unreachable"


def test_zenoh_frames_over_the_body_limit_are_413(nano_runtime, service_scene) -> None:
    """The same payload limit as HTTP (``UNIAD_MAX_BODY_BYTES``): a larger frame is an error
    object with status 413, and the stream goes on with the next frame."""
    from tests.fixtures.service import free_port
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    calibration, frames = service_scene
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(
        port=0, zenoh_listen=[endpoint], max_body_bytes=200_000, log_level="warning"
    )
    svc = Service(settings, runtime=nano_runtime).start()
    try:
        with ZenohClient(endpoint, "zbig") as c:
            c.register_stream(calibration)
            big = {**frames[0].images, "CAM_FRONT": frames[0].images["CAM_FRONT"] * 60}
            assert len(encode_frame(big, frames[0].meta)) > 200_000
            with pytest.raises(ClientError) as e:
                c.send_frame(big, frames[0].meta)
            assert e.value.code == "payload_too_large" and e.value.status == 413
            assert c.send_frame(frames[0].images, frames[0].meta)["frame_index"] == 0
    finally:
        svc.stop()

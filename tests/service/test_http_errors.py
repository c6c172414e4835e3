"""Every documented HTTP error: its status and code, the stream's state left exactly as it was,
and the stream continuing with the results the runtime gives without the bad requests."""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.fixtures.service import strip_timing
from uniad.clients.http_client import HttpClient, calibration_json


def _files(images: dict[str, bytes], meta: Any, extra: list | None = None) -> list:
    files = [(c, (f"{c}.jpg", b, "image/jpeg")) for c, b in images.items()]
    if meta is not None:
        files.append(("meta", (None, meta if isinstance(meta, str) else json.dumps(meta))))
    return files + (extra or [])


def _bad_frames(frames: list) -> list[tuple[str, Any, str | None, Any]]:
    """(name, status(es), code (None: any), multipart files) of every bad frame of the contract."""
    fr = frames[2]
    imgs, meta = fr.images, fr.meta
    no_back = {c: b for c, b in imgs.items() if c != "CAM_BACK"}
    corrupt = {**imgs, "CAM_FRONT": imgs["CAM_FRONT"][:20]}
    not_image = {**imgs, "CAM_FRONT_LEFT": b"hello, not an image"}
    as_text = [
        (c, (None, "text")) if c == "CAM_BACK" else (c, (f"{c}.jpg", b, "image/jpeg"))
        for c, b in imgs.items()
    ]
    return [
        ("missing camera", 400, "missing_image", _files(no_back, meta)),
        ("unknown part", 400, "unknown_part", _files(imgs, meta, [("CAM_TOP", ("t.jpg", imgs["CAM_FRONT"], "image/jpeg"))])),
        ("corrupt jpeg", 400, "bad_image", _files(corrupt, meta)),
        ("not an image", 400, "bad_image", _files(not_image, meta)),
        ("image as text field", 400, "bad_image", [*as_text, ("meta", (None, json.dumps(meta)))]),
        ("missing meta", 400, "missing_meta", _files(imgs, None)),
        ("meta not json", 400, "bad_meta", _files(imgs, "{timestamp: 1")),
        ("meta not an object", 400, "bad_meta", _files(imgs, "[1, 2]")),
        ("unknown command", 422, "invalid_meta", _files(imgs, {**meta, "command": "up"})),
        ("short quaternion", 422, "invalid_meta", _files(imgs, {**meta, "ego_pose": {"translation": [0, 0, 0], "rotation": [1, 0, 0]}})),
        ("zero quaternion", 422, "invalid_meta", _files(imgs, {**meta, "ego_pose": {"translation": [0, 0, 0], "rotation": [0, 0, 0, 0]}})),
        ("non-finite pose", 422, "invalid_meta", _files(imgs, json.dumps({**meta, "ego_pose": {"translation": [math.nan, 0, 0], "rotation": [1, 0, 0, 0]}}))),
        ("negative timestamp", 422, "invalid_meta", _files(imgs, {**meta, "timestamp": -5})),
        ("unknown meta key", 422, "invalid_meta", _files(imgs, {**meta, "speed": 3})),
        ("inline calibration lacks a camera", 422, "invalid_meta", _files(imgs, {**meta, "cameras": {"CAM_FRONT": {"intrinsic": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}}})),
        ("absurd ego position", 400, "bad_pose", _files(imgs, {**meta, "ego_pose": {"translation": [1e300, 0, 0], "rotation": [1, 0, 0, 0]}})),
        ("timestamp not after the last", 409, "non_monotonic_timestamp", _files(imgs, frames[1].meta)),
        ("equal timestamp", 409, "non_monotonic_timestamp", _files(imgs, {**meta, "timestamp": frames[1].meta["timestamp"]})),
    ]  # fmt: skip


def test_every_bad_frame_gets_its_code_and_leaves_the_stream_untouched(
    live_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    url = live_service.url
    with HttpClient(url, "errors") as c:
        c.register_stream(calibration)
        for fr in frames[:2]:
            c.send_frame(fr.images, fr.meta)
        before = c.get_state()
        for name, status, code, files in _bad_frames(frames):
            r = httpx.post(f"{url}/v1/streams/errors/frames", files=files)
            assert r.status_code in (status if isinstance(status, tuple) else (status,)), (
                name,
                r.text,
            )
            body = r.json()
            assert code is None or body["error"]["code"] == code, (name, body)
            assert len(body["error"]["message"]) > 10
            assert c.get_state() == before, f"{name} changed the state"
        assert c.status()["frames_processed"] == 2
        rest = [c.send_frame(fr.images, fr.meta) for fr in frames[2:4]]
    assert [strip_timing(r) for r in rest] == [strip_timing(r) for r in reference_results[2:4]]


def test_unknown_stream_is_404(live_service, service_scene) -> None:
    _, frames = service_scene
    url = live_service.url
    r = httpx.post(
        f"{url}/v1/streams/never-registered/frames", files=_files(frames[0].images, frames[0].meta)
    )
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_stream"
    for method in ("GET", "DELETE"):
        r = httpx.request(method, f"{url}/v1/streams/never-registered")
        assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_stream"
    assert httpx.get(f"{url}/v1/streams/never-registered/state").status_code == 404


def test_bad_calibration_and_state_are_rejected_without_touching_the_stream(
    live_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    url = live_service.url
    good = calibration_json(calibration)
    k = good["cameras"]["CAM_FRONT"]
    bad_bodies = {
        "missing camera": {"cameras": {c: v for c, v in good["cameras"].items() if c != "CAM_BACK"}},
        "unknown camera": {"cameras": {**good["cameras"], "CAM_TOP": k}},
        "2x3 intrinsic": {"cameras": {**good["cameras"], "CAM_FRONT": {**k, "intrinsic": k["intrinsic"][:2]}}},
        "zero focal length": {"cameras": {**good["cameras"], "CAM_FRONT": {**k, "intrinsic": [[0, 0, 1], [0, 0, 1], [0, 0, 1]]}}},
        "string translation": {"cameras": {**good["cameras"], "CAM_FRONT": {**k, "translation": "up"}}},
        "no cameras": {},
    }  # fmt: skip
    with HttpClient(url, "calib") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()
        for name, body in bad_bodies.items():
            r = httpx.put(f"{url}/v1/streams/calib", json=body)
            assert r.status_code == 422, (name, r.text)
            assert r.json()["error"]["code"] == "validation_error", name
        r = httpx.put(
            f"{url}/v1/streams/calib",
            content=b"{not json",
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 422 and r.json()["error"]["code"] == "validation_error"
        for blob in (b"garbage", before[: len(before) // 2]):
            r = httpx.put(f"{url}/v1/streams/calib/state", content=blob)
            assert r.status_code == 400 and r.json()["error"]["code"] == "bad_state"
        r = httpx.put(f"{url}/v1/streams/calib/state", content=b"")
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_state"
        assert c.get_state() == before
        rest = [c.send_frame(fr.images, fr.meta) for fr in frames[1:3]]
    assert [strip_timing(r) for r in rest] == [strip_timing(r) for r in reference_results[1:3]]
    # a failed registration or restore of a new stream leaves no stream behind
    assert httpx.put(f"{url}/v1/streams/calib-new", json={}).status_code == 422
    assert httpx.put(f"{url}/v1/streams/calib-new/state", content=b"garbage").status_code == 400
    assert httpx.get(f"{url}/v1/streams/calib-new").status_code == 404


def test_invalid_stream_id_is_422(live_service) -> None:
    r = httpx.get(f"{live_service.url}/v1/streams/" + "x" * 200)
    assert r.status_code == 422 and r.json()["error"]["code"] == "validation_error"


class GatedRuntime:
    """The nano runtime with ``step`` held at a gate, to fill the queues deterministically."""

    def __init__(self, runtime: Any) -> None:
        self._rt = runtime
        self.gate = threading.Event()
        self.entered = threading.Semaphore(0)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._rt, name)

    def step(self, *args: Any, **kwargs: Any) -> Any:
        self.entered.release()
        assert self.gate.wait(timeout=120), "test gate never opened"
        return self._rt.step(*args, **kwargs)


@pytest.fixture()
def tight_service(nano_runtime) -> Iterator[Any]:
    """A second service (HTTP only) with tiny limits and a gated runtime."""
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    settings = Settings(
        port=0, zenoh_enabled=False, max_concurrent_streams=1, max_queue_per_stream=1,
        max_queue_total=2, max_body_bytes=200_000, retry_after_s=2, log_level="warning",
    )  # fmt: skip
    rt = GatedRuntime(nano_runtime)
    svc = Service(settings, runtime=rt).start()
    svc.gated = rt
    try:
        yield svc
    finally:
        rt.gate.set()
        svc.stop()


def test_payload_too_large_is_413_before_parsing(
    tight_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    url = tight_service.url
    tight_service.gated.gate.set()
    with HttpClient(url, "big") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()
        junk = [("CAM_TOP", ("big.bin", b"\0" * 300_000, "application/octet-stream"))]
        r = httpx.post(
            f"{url}/v1/streams/big/frames", files=_files(frames[1].images, frames[1].meta, junk)
        )
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted while it arrives
            yield (
                b'--zzz\r\nContent-Disposition: form-data; name="CAM_FRONT"; '
                b'filename="a.jpg"\r\nContent-Type: image/jpeg\r\n\r\n'
            )
            for _ in range(40):
                yield b"x" * 10_000

        r = httpx.post(
            f"{url}/v1/streams/big/frames",
            content=chunks(),
            headers={"content-type": "multipart/form-data; boundary=zzz"},
        )
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
        assert c.get_state() == before
        nxt = c.send_frame(frames[1].images, frames[1].meta)
    assert strip_timing(nxt) == strip_timing(reference_results[1])


def test_overload_is_503_with_retry_after_and_every_accepted_frame_answers(
    tight_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    url = tight_service.url
    gated = tight_service.gated
    gated.gate.set()
    HttpClient(url, "busy").register_stream(calibration)
    HttpClient(url, "other").register_stream(calibration)
    gated.gate.clear()
    answers: dict[str, Any] = {}

    def post(name: str, sid: str, fr: Any) -> None:
        answers[name] = httpx.post(
            f"{url}/v1/streams/{sid}/frames", files=_files(fr.images, fr.meta), timeout=60
        )

    first = threading.Thread(target=post, args=("first", "busy", frames[0]))
    first.start()
    assert gated.entered.acquire(timeout=30)  # frame 0 of "busy" is inside the runtime
    # per-stream limit (1): a second frame of the same stream is refused at once
    r = httpx.post(f"{url}/v1/streams/busy/frames", files=_files(frames[1].images, frames[1].meta))
    assert r.status_code == 503 and r.json()["error"]["code"] == "overloaded"
    assert r.headers["Retry-After"] == "2"
    # another stream queues behind the single worker (global limit 2), a third job is refused
    second = threading.Thread(target=post, args=("other", "other", frames[0]))
    second.start()
    for _ in range(200):
        if tight_service.engine.queue_depth == 2:
            break
        threading.Event().wait(0.01)
    assert tight_service.engine.queue_depth == 2
    r = httpx.put(f"{url}/v1/streams/third", json=calibration_json(calibration))
    assert r.status_code == 503 and r.json()["error"]["code"] == "overloaded"
    gated.gate.set()
    first.join(timeout=60)
    second.join(timeout=60)
    assert answers["first"].status_code == 200 and answers["other"].status_code == 200
    assert strip_timing(answers["first"].json()) == strip_timing(reference_results[0])
    assert strip_timing(answers["other"].json()) == strip_timing(reference_results[0])
    with HttpClient(url, "busy") as c:  # the refused frame did not count: frame 1 continues
        assert strip_timing(c.send_frame(frames[1].images, frames[1].meta)) == strip_timing(
            reference_results[1]
        )
    metrics = httpx.get(f"{url}/metrics").text
    assert 'uniad_errors_total{code="overloaded",transport="http"} 2.0' in metrics


def test_api_key_guards_everything_but_health(nano_runtime, service_scene) -> None:
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    calibration, frames = service_scene
    settings = Settings(port=0, zenoh_enabled=False, api_key="s3cret", log_level="warning")
    with Service(settings, runtime=nano_runtime) as svc:
        url = svc.url
        assert httpx.get(f"{url}/healthz").status_code == 200
        for path in ("/v1/streams", "/v1/models", "/metrics", "/v1/streams/k"):
            r = httpx.get(url + path)
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", path
        assert httpx.get(f"{url}/v1/streams", headers={"X-API-Key": "wrong"}).status_code == 401
        with HttpClient(url, "k", api_key="s3cret") as c:
            c.register_stream(calibration)
            assert c.send_frame(frames[0].images, frames[0].meta)["frame_index"] == 0
        assert httpx.get(f"{url}/viewer").status_code == 200  # the page itself carries no data


def test_idle_streams_expire(nano_runtime, service_scene) -> None:
    import time

    from uniad.service.server import Service
    from uniad.service.settings import Settings

    calibration, _ = service_scene
    settings = Settings(port=0, zenoh_enabled=False, stream_idle_s=0.3, log_level="warning")
    with Service(settings, runtime=nano_runtime) as svc:
        with HttpClient(svc.url, "idle") as c:
            c.register_stream(calibration)
            assert c.status()["stream_id"] == "idle"
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and svc.engine.live_streams:
                time.sleep(0.05)
            r = httpx.get(f"{svc.url}/v1/streams/idle")
            assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_stream"


def test_settings_validate(tmp_path) -> None:
    from pydantic import ValidationError

    from uniad.service.settings import Settings

    s = Settings()
    assert s.host == "127.0.0.1" and s.zenoh_listen == ["tcp/127.0.0.1:7447"] and s.api_key is None
    for bad in (
        {"zenoh_listen": ["127.0.0.1:7447"]},
        {"zenoh_connect": ["tcp/127.0.0.1"]},
        {"zenoh_prefix": "a/*/b"},
        {"max_concurrent_streams": 0},
        {"max_queue_per_stream": -1},
        {"max_body_bytes": 10},
        {"stream_idle_s": 0},
        {"port": 70000},
    ):
        with pytest.raises(ValidationError):
            Settings(**bad)


def test_settings_from_environment(monkeypatch) -> None:
    from uniad.service.settings import Settings

    monkeypatch.setenv("UNIAD_API_KEY", "k1")
    monkeypatch.setenv("UNIAD_ZENOH_LISTEN", "tcp/127.0.0.1:7001,tcp/127.0.0.1:7002")
    monkeypatch.setenv("UNIAD_MAX_CONCURRENT_STREAMS", "3")
    s = Settings()
    assert s.api_key == "k1" and s.max_concurrent_streams == 3
    assert s.zenoh_listen == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]


def test_two_bad_images_name_the_first_camera_in_camera_order(live_service, service_scene) -> None:
    # the six images decode in parallel; the error is still the one a sequential decode gives
    calibration, frames = service_scene
    imgs = {**frames[0].images, "CAM_BACK_RIGHT": b"not an image", "CAM_FRONT_LEFT": b"\xff\xd8x"}
    with HttpClient(live_service.url, "two-bad") as c:
        c.register_stream(calibration)
        r = httpx.post(
            f"{live_service.url}/v1/streams/two-bad/frames", files=_files(imgs, frames[0].meta)
        )
    assert r.status_code == 400, r.text
    err = r.json()["error"]
    assert err["code"] == "bad_image" and "CAM_FRONT_LEFT" in err["message"], err

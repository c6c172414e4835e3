"""Issue 29, part B, through a real server (uvicorn and zenoh on 127.0.0.1): images are refused
on their header before any decode (finding 3), the viewer's last-frame image cache stays within
its byte bound (finding 8), and implausible calibrations are refused at registration (finding 7).
"""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Iterator
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from uniad.clients.http_client import HttpClient, calibration_json
from uniad.clients.zenoh_client import ZenohClient
from uniad.wire import ClientError

# --- images (finding 3) ----------------------------------------------------------------------


def _peak_rss_mib() -> float:
    """Peak resident set size of this process (the server runs in it) since the last reset."""
    with open("/proc/self/status") as f:
        return int(re.search(r"VmHWM:\s+(\d+)", f.read()).group(1)) / 1024.0


def _reset_peak_rss() -> None:
    with open("/proc/self/clear_refs", "w") as f:  # "5": reset the peak RSS to the current one
        f.write("5")


def _huge_jpeg(h: int, w: int, junk_before_sof: bool) -> bytes:
    """A tiny real JPEG whose frame header (SOF0) declares h x w; libjpeg decodes it to h x w
    (the missing scan data is filled in). With ``junk_before_sof`` one stray byte stands before
    the SOF marker: libjpeg skips it (a warning), a strict marker walk stops there."""
    ok, buf = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))
    assert ok
    b = bytearray(buf.tobytes())
    i = b.find(b"\xff\xc0")
    assert i > 0
    b[i + 5 : i + 7] = h.to_bytes(2, "big")
    b[i + 7 : i + 9] = w.to_bytes(2, "big")
    return bytes(b[:i]) + (b"\x00" if junk_before_sof else b"") + bytes(b[i:])


def _post(url: str, sid: str, images: dict[str, bytes], meta: dict) -> httpx.Response:
    files = [(c, (f"{c}.jpg", b, "image/jpeg")) for c, b in images.items()]
    files.append(("meta", (None, json.dumps(meta))))
    return httpx.post(f"{url}/v1/streams/{sid}/frames", files=files, timeout=120)


@pytest.mark.parametrize(
    ("side", "junk"),
    [(16000, True), (16000, False), (5000, True)],
    ids=["16000-junk-byte-before-sof", "16000-plain-header", "5000-junk-byte-before-sof"],
)
def test_huge_jpeg_header_is_refused_before_decoding(
    live_service, service_scene, side: int, junk: bool
) -> None:
    """Six JPEGs declaring side x side pixels (16000: 256 Mpx, 768 MB decoded, beyond Pillow's
    decompression-bomb limit; 5000: 25 Mpx, over UNIAD_MAX_IMAGE_PIXELS only): 400 ``bad_image``
    and the server's peak RSS grows by less than 100 MiB; the stream's state is untouched."""
    calibration, frames = service_scene
    sid = f"huge-jpeg-{side}-{int(junk)}"
    bomb = _huge_jpeg(side, side, junk_before_sof=junk)
    assert cv2.imdecode(np.frombuffer(bomb, np.uint8), cv2.IMREAD_REDUCED_COLOR_8) is not None
    with HttpClient(live_service.url, sid) as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()
        _reset_peak_rss()
        start = _peak_rss_mib()
        r = _post(live_service.url, sid, {cam: bomb for cam in frames[1].images}, frames[1].meta)
        grown = _peak_rss_mib() - start
        assert r.status_code == 400, r.text
        err = r.json()["error"]
        assert err["code"] == "bad_image" and "CAM_FRONT" in err["message"], err
        if side == 5000:
            assert "5000x5000" in err["message"], err
        assert "UNIAD_MAX_IMAGE_PIXELS" in err["message"]
        assert grown < 100, f"peak RSS grew by {grown:.0f} MiB on a refused image"
        assert c.get_state() == before
        assert c.send_frame(frames[1].images, frames[1].meta)["frame_index"] == 1


def test_jpeg_whose_header_does_not_parse_is_refused(live_service, service_scene) -> None:
    """A JPEG without a readable frame header is refused (no decode is tried on it)."""
    calibration, frames = service_scene
    ok, buf = cv2.imencode(".jpg", np.full((16, 16, 3), 128, np.uint8))
    data = buf.tobytes()
    sof = data.find(b"\xff\xc0")
    no_sof = data[:sof] + data[sof + 2 + int.from_bytes(data[sof + 2 : sof + 4], "big") :]
    with HttpClient(live_service.url, "no-header") as c:
        c.register_stream(calibration)
        before = c.get_state()
        r = _post(
            live_service.url, "no-header", {**frames[0].images, "CAM_BACK": no_sof}, frames[0].meta
        )
        assert r.status_code == 400, r.text
        err = r.json()["error"]
        assert err["code"] == "bad_image" and "CAM_BACK" in err["message"], err
        assert c.get_state() == before


# --- the last-frame image cache (finding 8) --------------------------------------------------


def _frame_bytes(frame: Any) -> int:
    return sum(len(b) for b in frame.images.values())


def _cache_bound(frames: list, n: int) -> int:
    """Room for the images of ``n`` of the scene's first two frames (whichever is larger)."""
    return n * max(_frame_bytes(frames[0]), _frame_bytes(frames[1]))


@pytest.fixture()
def cache_service(
    nano_runtime: Any, service_scene: tuple, request: pytest.FixtureRequest
) -> Iterator[Any]:
    """A service (HTTP only) whose image cache holds ``request.param`` frames' images."""
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    settings = Settings(
        port=0,
        zenoh_enabled=False,
        log_level="warning",
        image_cache_bytes=_cache_bound(service_scene[1], request.param),
    )
    svc = Service(settings, runtime=nano_runtime).start()
    try:
        yield svc
    finally:
        svc.stop()


@pytest.mark.parametrize("cache_service", [2], indirect=True, ids=["two-frames"])
def test_image_cache_stays_within_its_byte_bound(cache_service, service_scene) -> None:
    """With room for two frames' images, five streams: the two streams updated last keep their
    camera images, the others answer 404 ``no_frame``, and the cache never holds more."""
    calibration, frames = service_scene
    bound = _cache_bound(frames, 2)
    assert 3 * min(_frame_bytes(frames[0]), _frame_bytes(frames[1])) > bound
    url = cache_service.url
    sids = [f"cache-{i}" for i in range(5)]
    for sid in sids:
        with HttpClient(url, sid) as c:
            c.register_stream(calibration)
            c.send_frame(frames[0].images, frames[0].meta)
            assert cache_service.engine.image_cache_bytes <= bound
    # the oldest stream sends another frame: it is the most recently updated now
    with HttpClient(url, sids[0]) as c:
        c.send_frame(frames[1].images, frames[1].meta)
    assert cache_service.engine.image_cache_bytes <= bound
    kept = {sids[0], sids[4]}
    for sid in sids:
        r = httpx.get(f"{url}/v1/streams/{sid}/cameras/CAM_FRONT")
        if sid in kept:
            assert r.status_code == 200, (sid, r.text)
            want = frames[1 if sid == sids[0] else 0].images["CAM_FRONT"]
            assert r.content == want
        else:
            assert r.status_code == 404, (sid, r.text)
            err = r.json()["error"]
            assert err["code"] == "no_frame" and "UNIAD_IMAGE_CACHE_BYTES" in err["message"], err
        # the result and the BEV rendering stay available
        assert httpx.get(f"{url}/v1/streams/{sid}/bev.png?size=64").status_code == 200
    # deleting a stream frees its share
    assert httpx.delete(f"{url}/v1/streams/{sids[4]}").status_code == 200
    assert cache_service.engine.image_cache_bytes == _frame_bytes(frames[1])


@pytest.mark.parametrize("cache_service", [0], indirect=True, ids=["off"])
def test_image_cache_off(cache_service, service_scene) -> None:
    calibration, frames = service_scene
    with HttpClient(cache_service.url, "nocache") as c:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
    r = httpx.get(f"{cache_service.url}/v1/streams/nocache/cameras/CAM_FRONT")
    assert r.status_code == 404 and r.json()["error"]["code"] == "no_frame"
    assert cache_service.engine.image_cache_bytes == 0


# --- calibration (finding 7) -----------------------------------------------------------------


def _bad_rigs(good: dict) -> dict[str, tuple[str, dict]]:
    """name -> (camera the message must name, a calibration body that must be refused)."""
    out: dict[str, tuple[str, dict]] = {}

    def variant(name: str, cam: str, field: str, value: Any) -> None:
        body = copy.deepcopy(good)
        body["cameras"][cam][field] = value
        out[name] = (cam, body)

    variant("singular intrinsic", "CAM_BACK", "intrinsic", [[1, 0, 0], [0, 1, 0], [0, 0, 0]])
    variant("rank-1 intrinsic", "CAM_FRONT", "intrinsic", [[1, 1, 1], [1, 1, 1], [0, 0, 1]])
    variant(
        "tiny focal", "CAM_FRONT_LEFT", "intrinsic", [[1e-300, 0, 8], [0, 1e-300, 4], [0, 0, 1]]
    )
    variant("huge focal", "CAM_FRONT_LEFT", "intrinsic", [[1e30, 0, 8], [0, 1e30, 4], [0, 0, 1]])
    variant("zero focal", "CAM_BACK_LEFT", "intrinsic", [[0, 0, 8], [0, 0, 4], [0, 0, 1]])
    variant("bad last row", "CAM_BACK_RIGHT", "intrinsic", [[50, 0, 8], [0, 50, 4], [0, 1, 1]])
    variant("ill-conditioned", "CAM_FRONT", "intrinsic", [[1, 0, 9e5], [0, 1, 9e5], [0, 0, 1]])
    variant("far translation", "CAM_FRONT_RIGHT", "translation", [1e30, 0, 1.5])
    variant("zero quaternion", "CAM_BACK", "rotation", [0, 0, 0, 0])
    variant("tiny quaternion", "CAM_BACK", "rotation", [1e-300, 0, 0, 0])
    variant("huge quaternion", "CAM_BACK", "rotation", [1e200, 0, 0, 1e200])
    return out


def test_implausible_calibrations_are_refused_at_registration(live_service, service_scene) -> None:
    """PUT /v1/streams/{id}, inline ``cameras`` in a frame's meta and the zenoh calibration
    query: 422 naming the camera; the registered stream is untouched."""
    calibration, frames = service_scene
    url = live_service.url
    good = calibration_json(calibration)
    endpoint = live_service.settings.zenoh_listen[0]
    with HttpClient(url, "calib-bad") as c, ZenohClient(endpoint, "calib-bad-z") as z:
        c.register_stream(calibration)
        c.send_frame(frames[0].images, frames[0].meta)
        before = c.get_state()
        for name, (cam, body) in _bad_rigs(good).items():
            r = httpx.put(f"{url}/v1/streams/calib-bad", json=body)
            assert r.status_code == 422, (name, r.text)
            err = r.json()["error"]
            assert err["code"] == "validation_error" and cam in err["message"], (name, err)
            r = httpx.put(f"{url}/v1/streams/calib-new", json=body)
            assert r.status_code == 422, (name, r.text)
            r = _post(url, "calib-bad", frames[1].images, {**frames[1].meta, **body})
            assert r.status_code == 422, (name, r.text)
            assert cam in r.json()["error"]["message"], (name, r.text)
            with pytest.raises(ClientError) as e:
                z.register_stream(body)
            assert e.value.status == 422 and cam in e.value.message, (name, e.value)
        assert c.get_state() == before
        assert httpx.get(f"{url}/v1/streams/calib-new").status_code == 404
        assert c.send_frame(frames[1].images, frames[1].meta)["frame_index"] == 1


def test_openapi_states_the_calibration_constraints(live_service) -> None:
    schema = httpx.get(f"{live_service.url}/openapi.json").json()
    text = json.dumps(schema["components"]["schemas"])
    cam = schema["components"]["schemas"]["CameraCalibration"]
    assert "well-conditioned" in cam.get("description", "") or "condition" in text
    # focal lengths have a lower and upper bound, translations a physical range
    assert '"minimum": 1.0' in text and '"maximum": 1000000.0' in text
    assert '"maximum": 100.0' in text and '"minimum": -100.0' in text


def test_lidar_and_can_bus_are_validated(live_service, service_scene) -> None:
    """``lidar`` at registration and ``can_bus`` in a frame's meta: accepted when plausible
    (the nano model ignores both), 422 / 400 naming the field otherwise, the stream untouched."""
    calibration, frames = service_scene
    url = live_service.url
    good = calibration_json(calibration)
    lidar = {"translation": [0.98, 0.0, 1.84], "rotation": [0.7071, 0.0, 0.0, -0.7071]}
    r = httpx.put(f"{url}/v1/streams/lidar-ok", json={**good, "lidar": lidar})
    assert r.status_code in (200, 201), r.text
    for bad in (
        {**lidar, "translation": [0.0, 0.0, 50.0]},
        {**lidar, "rotation": [0.0, 0.0, 0.0, 0.0]},
        {"translation": [0.0, 0.0, 0.0]},
    ):
        r = httpx.put(f"{url}/v1/streams/lidar-ok", json={**good, "lidar": bad})
        assert r.status_code == 422, r.text
        assert "lidar" in r.text
    signals = {
        "velocity": [5.0, 0.0, 0.0],
        "acceleration": [0.1, 0, 0],
        "rotation_rate": [0, 0, 0.1],
    }
    r = _post(url, "lidar-ok", frames[0].images, {**frames[0].meta, "can_bus": signals})
    assert r.status_code == 200, r.text
    for bad in ({**signals, "velocity": [1e4, 0.0, 0.0]}, {"velocity": [1.0, 0.0, 0.0]}):
        r = _post(url, "lidar-ok", frames[1].images, {**frames[1].meta, "can_bus": bad})
        assert r.status_code in (400, 422), r.text
        assert "can_bus" in r.text
    assert httpx.get(f"{url}/v1/streams/lidar-ok").json()["frames_processed"] == 1

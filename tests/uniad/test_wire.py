"""The CBOR frame encoding and the zenoh config of uniad.wire."""

from __future__ import annotations

import json

import cbor2
import cv2
import numpy as np
import pytest

from uniad.conventions import CAMERAS
from uniad.wire import (
    FRAME_FORMAT,
    decode_frame,
    encode_frame,
    encode_image,
    error_object,
    key,
    zenoh_config,
)

META = {
    "timestamp": 1_600_000_000_000_000,
    "command": "left",
    "ego_pose": {"translation": [1.0, 2.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]},
    "reset": True,
}


def test_frame_round_trip_keeps_bytes_and_meta() -> None:
    images = {c: bytes([0xFF, 0xD8, 0xFF, i]) + b"jpeg" for i, c in enumerate(CAMERAS)}
    payload = encode_frame(images, META)
    raw = cbor2.loads(payload)
    assert raw["format"] == FRAME_FORMAT and raw["version"] == 1
    assert raw["timestamp"] == META["timestamp"] and raw["images"]["CAM_BACK"] == images["CAM_BACK"]
    got_images, got_meta = decode_frame(payload)
    assert got_images == images and got_meta == META


def test_arrays_are_jpeg_encoded_rgb() -> None:
    rgb = np.zeros((16, 24, 3), np.uint8)
    rgb[..., 0] = 250  # red
    data = encode_image(rgb)
    assert data[:3] == b"\xff\xd8\xff"
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert back.shape == (16, 24, 3) and back[..., 2].mean() > 200 and back[..., 0].mean() < 50
    png = cv2.imencode(".png", rgb)[1].tobytes()
    assert encode_image(png) == png  # encoded bytes pass unchanged
    with pytest.raises(ValueError, match="uint8"):
        encode_image(np.zeros((4, 4), np.float32))


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"\xff\x00", "not CBOR"),
        (cbor2.dumps([1, 2]), "CBOR map"),
        (cbor2.dumps({"format": "other", "version": 1}), "format"),
        (
            cbor2.dumps({"format": FRAME_FORMAT, "version": 1, "images": {"CAM_FRONT": "text"}}),
            "images",
        ),
    ],
)
def test_bad_frames_say_what_is_wrong(payload: bytes, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        decode_frame(payload)


def test_numpy_meta_values_are_refused() -> None:
    with pytest.raises(TypeError):
        encode_frame({}, {**META, "timestamp": np.int64(5)})


def test_keys_errors_and_config() -> None:
    assert key("uniad", "car-1", "frame") == "uniad/car-1/frame"
    with pytest.raises(ValueError, match="verb"):
        key("uniad", "car-1", "frames")
    err = error_object("bad_image", "no", "s", "frame", 5, 400)
    assert err == {"error": {"code": "bad_image", "message": "no"}, "status": 400,
                   "stream_id": "s", "source": "frame", "timestamp": 5}  # fmt: skip
    conf = json.loads(str(zenoh_config(listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"])))
    assert conf["mode"] == "peer"
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["scouting"]["gossip"]["enabled"] is False
    assert conf["listen"]["endpoints"] == ["tcp/127.0.0.1:1"]
    assert conf["connect"]["endpoints"] == ["tcp/127.0.0.1:2"]

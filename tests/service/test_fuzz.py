"""Property-based fuzzing of snapshots and frames through the real server: whatever the bytes,
no answer is a 5xx (503 overload aside), and a refused snapshot or frame leaves the service
answering every stream's status and the next frame as before.

Beside the schemathesis test (which follows the OpenAPI schema), these start from real inputs
and break them: a snapshot the service itself returned, with bytes flipped, cut or its JSON
header's fields replaced by arbitrary JSON; a frame's ``meta`` replaced by arbitrary JSON, its
images by arbitrary bytes. Bounded (``MAX_EXAMPLES``, derandomised) to stay within a minute.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from uniad.conventions import CAMERAS

pytestmark = pytest.mark.slow
MAX_EXAMPLES = 40
FUZZ = settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**80), 2**80) | st.floats() | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _ok(r: httpx.Response) -> None:
    assert r.status_code < 500 or r.status_code == 503, (r.status_code, r.text[:300])
    if r.status_code >= 400:
        assert set(r.json()["error"]) >= {"code", "message"}


@pytest.fixture(scope="module")
def seeded(live_service, service_scene) -> dict[str, Any]:
    """A stream with two frames, its snapshot, and the next frame's multipart parts."""
    calibration, frames = service_scene
    url = live_service.url
    with httpx.Client(base_url=url, timeout=60) as c:
        c.put("/v1/streams/fuzz-seed", json={"cameras": calibration}).raise_for_status()
        for f in frames[:2]:
            files = {cam: (f"{cam}.jpg", f.images[cam], "image/jpeg") for cam in CAMERAS}
            files["meta"] = (None, json.dumps(f.meta), "application/json")
            c.post("/v1/streams/fuzz-seed/frames", files=files).raise_for_status()
        blob = c.get("/v1/streams/fuzz-seed/state").content
    return {"url": url, "blob": blob, "calibration": calibration, "next": frames[2]}


def _after_restore(c: httpx.Client, sid: str, seeded: dict[str, Any]) -> None:
    """A stream whose snapshot was accepted (or refused) still answers: status, list, a frame."""
    _ok(c.get(f"/v1/streams/{sid}"))
    _ok(c.get("/v1/streams"))
    f = seeded["next"]
    files = {cam: (f"{cam}.jpg", f.images[cam], "image/jpeg") for cam in CAMERAS}
    files["meta"] = (None, json.dumps(f.meta), "application/json")
    _ok(c.post(f"/v1/streams/{sid}/frames", files=files))
    c.delete(f"/v1/streams/{sid}")


def _split(blob: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = struct.unpack("<I", blob[8:12])
    return json.loads(blob[12 : 12 + n]), blob[12 + n :]


@FUZZ
@given(data=st.data())
def test_broken_snapshots_never_give_a_5xx(seeded, data) -> None:
    blob = seeded["blob"]
    kind = data.draw(st.sampled_from(["flip", "cut", "header", "append"]))
    if kind == "flip":
        out = bytearray(blob)
        for pos in data.draw(st.lists(st.integers(0, len(blob) - 1), min_size=1, max_size=8)):
            out[pos] ^= data.draw(st.integers(1, 255))
        blob = bytes(out)
    elif kind == "cut":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    elif kind == "header":
        header, rest = _split(blob)
        key = data.draw(st.sampled_from(sorted(header)))
        header[key] = data.draw(json_values)
        text = json.dumps(header).encode()
        blob = blob[:8] + struct.pack("<I", len(text)) + text + rest
    else:
        blob = blob + data.draw(st.binary(min_size=1, max_size=64))
    with httpx.Client(base_url=seeded["url"], timeout=60) as c:
        c.put("/v1/streams/fuzz-snap", json={"cameras": seeded["calibration"]})
        _ok(c.put("/v1/streams/fuzz-snap/state", content=blob,
                  headers={"Content-Type": "application/octet-stream"}))  # fmt: skip
        _after_restore(c, "fuzz-snap", seeded)


@FUZZ
@given(
    meta=json_values,
    image=st.binary(max_size=256),
    cams=st.lists(st.sampled_from([*CAMERAS, "CAM_TOP", "meta2"]), max_size=8),
)
def test_broken_frames_never_give_a_5xx(seeded, meta, image, cams) -> None:
    f = seeded["next"]
    files: list[tuple[str, Any]] = [
        (cam, (f"{cam}.jpg", image if cam in cams else f.images.get(cam, image), "image/jpeg"))
        for cam in dict.fromkeys([*CAMERAS, *cams])
    ]
    files.append(("meta", (None, json.dumps(meta), "application/json")))
    with httpx.Client(base_url=seeded["url"], timeout=60) as c:
        c.put("/v1/streams/fuzz-frame", json={"cameras": seeded["calibration"]})
        _ok(c.post("/v1/streams/fuzz-frame/frames", files=files))
        _ok(c.get("/v1/streams/fuzz-frame"))

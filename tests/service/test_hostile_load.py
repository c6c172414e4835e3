"""1,000 hostile requests of every kind the hardening refuses, interleaved with a real stream:
the server's memory stays within 200 MiB of where it started, every accepted frame is answered
in order with the result the runtime gives called directly, no answer is a 5xx, and the stream,
snapshotted, deleted and restored under another id afterwards, continues bit-exactly.
"""

from __future__ import annotations

import json
import re
import struct
from typing import Any

import httpx
import pytest

from tests.fixtures.service import strip_timing
from tests.service.test_hardening_images import _huge_jpeg
from tests.service.test_hardening_state import _bombs

pytestmark = pytest.mark.slow
HOSTILE = 1000
RSS_GROWTH_MIB = 200


def _rss_mib() -> float:
    """Resident memory of this process, which runs the service (``live_service``)."""
    with open("/proc/self/status") as f:
        return int(re.search(r"VmRSS:\s+(\d+)", f.read()).group(1)) / 1024.0


def _files(images: dict[str, bytes], meta: Any) -> list[tuple[str, Any]]:
    files: list[tuple[str, Any]] = [(c, (f"{c}.jpg", images[c], "image/jpeg")) for c in images]
    files.append(("meta", (None, meta if isinstance(meta, str) else json.dumps(meta))))
    return files


def _hostile(c: httpx.Client, i: int, sid: str, frame: Any, blob: bytes, cal: dict) -> int:
    """The i-th hostile request (of nine kinds, in turn); returns its status."""
    kind = i % 9
    if kind == 0:  # a snapshot that inflates to GBs
        bomb = list(_bombs(blob).values())[i // 9 % 3]
        return c.put("/v1/streams/hostile-bomb/state", content=bomb).status_code
    if kind == 1:  # a JPEG whose header declares 16000 x 16000 behind a stray byte
        images = {**frame.images, "CAM_FRONT": _huge_jpeg(16000, 16000, True)}
        return c.post(f"/v1/streams/{sid}/frames", files=_files(images, frame.meta)).status_code
    if kind == 2:  # meta nested 100 000 deep
        meta = '{"timestamp": ' + "[" * 100_000 + "]" * 100_000 + "}"
        return c.post(f"/v1/streams/{sid}/frames", files=_files(frame.images, meta)).status_code
    if kind == 3:  # DNS rebinding: a foreign Host
        return c.get("/v1/streams", headers={"Host": "evil.example"}).status_code
    if kind == 4:  # a cross-origin form post
        headers = {"Origin": "https://evil.example"}
        files = _files(frame.images, frame.meta)
        return c.post(f"/v1/streams/{sid}/frames", files=files, headers=headers).status_code
    if kind == 5:  # a singular calibration
        bad = {k: {**v, "intrinsic": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]} for k, v in cal.items()}
        return c.put("/v1/streams/hostile-cal", json={"cameras": bad}).status_code
    if kind == 6:  # a stream id only of dots
        return c.put("/v1/streams/%2E%2E", json={"cameras": cal}).status_code
    if kind == 7:  # a crafted snapshot header (a string timestamp) onto the live stream
        (n,) = struct.unpack("<I", blob[8:12])
        header = json.loads(blob[12 : 12 + n])
        header["last_timestamp_us"] = "soon"
        text = json.dumps(header).encode()
        crafted = blob[:8] + struct.pack("<I", len(text)) + text + blob[12 + n :]
        return c.put(f"/v1/streams/{sid}/state", content=crafted).status_code
    # an old frame again: time going backwards
    return c.post(f"/v1/streams/{sid}/frames", files=_files(frame.images, frame.meta)).status_code


def test_hostile_requests_leave_memory_order_and_state_intact(
    live_service, service_scene, reference_results
) -> None:
    calibration, frames = service_scene
    sid = "hostile-main"
    with httpx.Client(base_url=live_service.url, timeout=120) as c:
        c.put(f"/v1/streams/{sid}", json={"cameras": calibration}).raise_for_status()
        first = c.post(f"/v1/streams/{sid}/frames", files=_files(frames[0].images, frames[0].meta))
        assert strip_timing(first.json()) == strip_timing(reference_results[0])
        blob = c.get(f"/v1/streams/{sid}/state").content
        for i in range(20):  # warm the paths up before the baseline
            _hostile(c, i, sid, frames[0], blob, calibration)
        rss0 = _rss_mib()
        answered, statuses = [], set()
        n_live = len(frames) - 3  # frames 1.. n_live-1 go in between; the rest after the restore
        every = HOSTILE // (n_live - 1)
        for i in range(HOSTILE):
            status = _hostile(c, i, sid, frames[0], blob, calibration)
            statuses.add(status)
            assert 400 <= status < 500, (i % 9, status)
            if i % every == every - 1 and len(answered) < n_live - 1:
                f = frames[1 + len(answered)]
                r = c.post(f"/v1/streams/{sid}/frames", files=_files(f.images, f.meta))
                assert r.status_code == 200, r.text
                answered.append(r.json())
        growth = _rss_mib() - rss0
        assert growth < RSS_GROWTH_MIB, f"RSS grew {growth:.0f} MiB over {HOSTILE} hostile requests"
        assert statuses >= {400, 403, 409, 422}, statuses  # every refusal kind was exercised
        assert [r["frame_index"] for r in answered] == list(range(1, 1 + len(answered)))
        assert [strip_timing(r) for r in answered] == [
            strip_timing(r) for r in reference_results[1 : 1 + len(answered)]
        ]
        # the stream's state, snapshotted, dropped and restored elsewhere, continues exactly
        snap = c.get(f"/v1/streams/{sid}/state").content
        c.delete(f"/v1/streams/{sid}").raise_for_status()
        assert c.put("/v1/streams/hostile-restored/state", content=snap).status_code in (200, 201)
        rest = []
        for f in frames[1 + len(answered) :]:
            r = c.post("/v1/streams/hostile-restored/frames", files=_files(f.images, f.meta))
            assert r.status_code == 200, r.text
            rest.append(strip_timing(r.json()))
        assert rest == [strip_timing(r) for r in reference_results[1 + len(answered) :]]
        for s in ("hostile-restored", "hostile-bomb", "hostile-cal"):
            c.delete(f"/v1/streams/{s}")

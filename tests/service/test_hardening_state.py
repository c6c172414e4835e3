"""Issue 29, part A, through a real server (uvicorn and zenoh on 127.0.0.1): snapshot restore
validates the archive member by member before anything is decompressed or allocated (finding 1),
snapshots have a size limit on HTTP and zenoh alike (finding 1, and finding 11 for the state
route), every header field and array value is checked on restore (finding 4), and stream ids
follow one anchored grammar on both transports, without ``.`` / ``..`` (finding 12)."""

from __future__ import annotations

import base64
import http.client
import io
import json
import os
import struct
import threading
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
import zenoh

from tests.fixtures.service import strip_timing
from uniad.clients.http_client import HttpClient, calibration_json
from uniad.runtime.snapshot import STATE_MAGIC
from uniad.service.schemas import STREAM_ID_PATTERN
from uniad.wire import dumps_json, zenoh_config

MiB = 1 << 20
REPO = Path(__file__).resolve().parents[2]

#: bz2 of 1 GiB of zero bytes (``bz2.BZ2Compressor(9)`` over 16 x 64 MiB of b"\0"): 785 bytes
#: that inflate to 1 GiB, the member of finding 1. CRC-32 of the inflated bytes: 0x5B64C2B0.
BZ2_1GIB_OF_ZEROS = base64.b64decode(
    "QlpoOTFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZDgni3wFfjkAAwAAACCAAMIBNRkKgJakKgJcx"
    "QVkmU1kOCeLfAV+OQADAAAAIIAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZ"
    "Dgni3wFfjkAAwAAACCAAMIBNRkKgJakKgJcxQVkmU1kOCeLfAV+OQADAAAAIIAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8B"
    "X45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZDgni3wFfjkAAwAAACCAAMIBNRkKgJakKgJcxQVkmU1kOCeLfAV+OQADA"
    "AAAIIAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZDgni3wFfjkAAwAAACCAA"
    "MIBNRkKgJakKgJcxQVkmU1kOCeLfAV+OQADAAAAIIAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZC"
    "oCWpCoCXMUFZJlNZDgni3wFfjkAAwAAACCAAMIBNRkKgJakKgJcxQVkmU1kOCeLfAV+OQADAAAAIIAAwgE1GQqAlqQqA"
    "lzFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZDgni3wFfjkAAwAAACCAAMIBNRkKgJakKgJcxQVkm"
    "U1kOCeLfAV+OQADAAAAIIAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZDgni"
    "3wFfjkAAwAAACCAAMIBNRkKgJakKgJcxQVkmU1kOCeLfAV+OQADAAAAIIAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8BX45A"
    "AMAAAAggADCATUZCoCWpCoCXMUFZJlNZDgni3wFfjkAAwAAACCAAMIBNRkKgJakKgJcxQVkmU1kOCeLfAV+OQADAAAAI"
    "IAAwgE1GQqAlqQqAlzFBWSZTWQ4J4t8BX45AAMAAAAggADCATUZCoCWpCoCXMUFZJlNZSHxfyQCKUsgAwAAAEAAggADD"
    "MAUpppEiQ2FEiQ8XckU4UJD2iOQC"
)
BZ2_1GIB_CRC = 0x5B64C2B0


# --- snapshot surgery ---------------------------------------------------------------------------
def split_blob(blob: bytes) -> tuple[dict[str, Any], bytes]:
    (n,) = struct.unpack("<I", blob[8:12])
    return json.loads(blob[12 : 12 + n]), blob[12 + n :]


def join_blob(header: Any, archive: bytes) -> bytes:
    head = header if isinstance(header, bytes) else json.dumps(header).encode()
    return STATE_MAGIC + struct.pack("<I", len(head)) + head + archive


def arrays_of(archive: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(archive), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def savez(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def raw_zip(members: list[tuple[str, int, bytes, int, int]]) -> bytes:
    """A zip archive of ``(name, method, data as stored, declared uncompressed size, crc32)``
    members, written by hand so that any compression method and declared size can be sent."""
    out, central = bytearray(), bytearray()
    for name, method, data, size, crc in members:
        n, off = name.encode(), len(out)
        out += struct.pack(
            "<4s5H3L2H", b"PK\x03\x04", 20, 0, method, 0, 0, crc, len(data), size, len(n), 0
        )
        out += n + data
        central += struct.pack(
            "<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, method, 0, 0, crc, len(data), size,
            len(n), 0, 0, 0, 0, 0, off,
        )  # fmt: skip
        central += n
    eocd = struct.pack(
        "<4s4H2LH", b"PK\x05\x06", 0, 0, len(members), len(members), len(central), len(out), 0
    )
    return bytes(out + central + eocd)


def stored_members(archive: bytes) -> list[tuple[str, int, bytes, int, int]]:
    with zipfile.ZipFile(io.BytesIO(archive)) as z:
        return [(i.filename, 0, z.read(i), i.file_size, i.CRC) for i in z.infolist()]


def deflated_zeros(n_chunks: int, chunk: int = 16 * MiB) -> tuple[bytes, int, int]:
    """(raw deflate of n_chunks * chunk zero bytes, size, crc32), made from one compressed chunk
    (a full flush makes every chunk's bytes the same)."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    piece = c.compress(b"\0" * chunk) + c.flush(zlib.Z_FULL_FLUSH)
    crc = 0
    zeros = b"\0" * chunk
    for _ in range(n_chunks):
        crc = zlib.crc32(zeros, crc)
    return piece * n_chunks + c.flush(), n_chunks * chunk, crc


# --- memory of this process (the service runs in it) --------------------------------------------
def _proc_kib(field: str) -> int:
    for line in Path(f"/proc/{os.getpid()}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/self/status")


def peak_rss_growth_mib(fn: Callable[[], Any]) -> tuple[float, Any]:
    """(peak RSS during ``fn`` minus RSS before it, in MiB; fn's value). The service runs in
    this process; the peak is VmHWM after resetting it (``/proc/self/clear_refs``), or sampled
    in a thread where that reset is not allowed."""
    try:
        Path(f"/proc/{os.getpid()}/clear_refs").write_text("5")
        sampled = False
    except OSError:
        sampled = True
    base = _proc_kib("VmRSS")
    peak = [base]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], _proc_kib("VmRSS"))
            time.sleep(0.002)

    t = threading.Thread(target=sample, daemon=True)
    if sampled:
        t.start()
    try:
        value = fn()
    finally:
        stop.set()
        if sampled:
            t.join()
    top = peak[0] if sampled else _proc_kib("VmHWM")
    return (top - base) / 1024, value


# --- fixtures -----------------------------------------------------------------------------------
@pytest.fixture()
def raw_session(live_service) -> Iterator[Any]:
    s = zenoh.open(zenoh_config(connect=[live_service.settings.zenoh_listen[0]]))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def snapshot_stream(live_service, service_scene) -> tuple[str, bytes]:
    """A stream ``hard-state`` after two frames, and its snapshot."""
    calibration, frames = service_scene
    with HttpClient(live_service.url, "hard-state") as c:
        c.register_stream(calibration)
        for fr in frames[:2]:
            c.send_frame(fr.images, fr.meta)
        return "hard-state", c.get_state()


def _zenoh_query(session: Any, key: str, payload: bytes | None = None) -> tuple[bool, dict | bytes]:
    kwargs: dict[str, Any] = {"timeout": 30.0}
    if payload is not None:
        kwargs["payload"] = payload
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            try:
                return True, json.loads(data)
            except ValueError:
                return True, data
        return False, json.loads(reply.err.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


def _raw_http(url: str, method: str, path: str, body: bytes | None = None, headers=None):
    """A request with the path sent exactly as given (httpx would normalise ``..``)."""
    u = urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


# --- finding 1: bombs -----------------------------------------------------------------------------
def _bombs(blob: bytes) -> dict[str, bytes]:
    header, archive = split_blob(blob)
    members = stored_members(archive)
    deflate, dsize, dcrc = deflated_zeros(16)  # 256 MiB
    bz2_member = ("bomb.npy", zipfile.ZIP_BZIP2, BZ2_1GIB_OF_ZEROS, 1 << 30, BZ2_1GIB_CRC)
    prev_bev_deflated = [
        (m[0], zipfile.ZIP_DEFLATED, deflate, dsize, dcrc) if m[0] == "prev_bev.npy" else m
        for m in members
    ]
    listed = {**header, "array_names": sorted([*header["array_names"], "bomb"])}
    return {
        "bz2 member of 1 GiB, unknown name": join_blob(header, raw_zip([*members, bz2_member])),
        "bz2 member of 1 GiB, listed name": join_blob(listed, raw_zip([*members, bz2_member])),
        "deflate prev_bev of 256 MiB": join_blob(header, raw_zip(prev_bev_deflated)),
    }


def test_snapshot_bombs_are_refused_before_anything_is_inflated(
    live_service, snapshot_stream, service_scene, reference_results
) -> None:
    sid, before = snapshot_stream
    url = live_service.url
    bombs = _bombs(before)
    for name, bomb in bombs.items():
        assert len(bomb) < 2 * MiB, name  # small: the size limit alone does not stop it
        for target in (sid, "hard-bomb-new"):
            growth, r = peak_rss_growth_mib(
                lambda b=bomb, t=target: httpx.put(
                    f"{url}/v1/streams/{t}/state", content=b, timeout=120
                )
            )
            assert r.status_code in (400, 413), (name, r.text)
            assert r.json()["error"]["code"] in ("bad_state", "payload_too_large"), name
            assert growth < 100, f"{name}: the server's RSS grew by {growth:.0f} MiB"
        assert httpx.get(f"{url}/v1/streams/hard-bomb-new").status_code == 404
        assert httpx.get(f"{url}/v1/streams/{sid}/state").content == before, name
    # over zenoh too (same engine path)
    s = zenoh.open(zenoh_config(connect=[live_service.settings.zenoh_listen[0]]))
    try:
        bomb = bombs["bz2 member of 1 GiB, unknown name"]
        growth, (ok, obj) = peak_rss_growth_mib(lambda: _zenoh_query(s, f"uniad/{sid}/state", bomb))
        assert not ok and obj["error"]["code"] == "bad_state" and obj["status"] == 400
        assert growth < 100, f"zenoh: the server's RSS grew by {growth:.0f} MiB"
    finally:
        s.close()
    assert httpx.get(f"{url}/v1/streams/{sid}/state").content == before
    assert httpx.get(f"{url}/v1/streams").status_code == 200


# --- finding 1 (size limit) and 11 (chunked body over the limit: 413) -----------------------------
def test_snapshot_over_the_size_limit_is_413_on_http_and_zenoh(
    live_service, snapshot_stream, raw_session
) -> None:
    sid, before = snapshot_stream
    url = live_service.url
    limit = live_service.settings.max_state_bytes
    assert len(before) < limit  # the bundled (nano) model's snapshot fits the default
    big = before + b"\0" * (limit + 1 - len(before))
    r = httpx.put(f"{url}/v1/streams/{sid}/state", content=big)
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large", r.text
    assert "UNIAD_MAX_STATE_BYTES" in r.json()["error"]["message"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: counted while it arrives
        yield before
        for _ in range(limit // MiB + 1):
            yield b"\0" * MiB

    r = httpx.put(f"{url}/v1/streams/{sid}/state", content=chunks())
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large", r.text
    ok, obj = _zenoh_query(raw_session, f"uniad/{sid}/state", big)
    assert not ok and obj["status"] == 413 and obj["error"]["code"] == "payload_too_large", obj
    assert "UNIAD_MAX_STATE_BYTES" in obj["error"]["message"]
    assert httpx.get(f"{url}/v1/streams/{sid}/state").content == before
    # a snapshot at the limit is not refused for its size (it is just not a snapshot)
    r = httpx.put(f"{url}/v1/streams/{sid}/state", content=big[:limit])
    assert r.status_code == 400 and r.json()["error"]["code"] == "bad_state"


def test_chunked_state_body_over_the_body_limit_is_413(nano_runtime) -> None:
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    settings = Settings(port=0, zenoh_enabled=False, max_body_bytes=200_000, log_level="warning")
    svc = Service(settings, runtime=nano_runtime).start()
    try:

        def chunks() -> Iterator[bytes]:
            for _ in range(30):
                yield b"x" * 10_000

        r = httpx.put(f"{svc.url}/v1/streams/s/state", content=chunks())
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large", r.text
        r = httpx.put(f"{svc.url}/v1/streams/s/state", content=b"x" * 300_000)
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large", r.text
        assert httpx.get(f"{svc.url}/v1/streams/s").status_code == 404
    finally:
        svc.stop()


# --- finding 4: crafted headers and arrays ---------------------------------------------------------
def _crafts(blob: bytes) -> dict[str, bytes]:
    header, archive = split_blob(blob)
    arrays = arrays_of(archive)
    h = lambda **kw: join_blob({**header, **kw}, archive)  # noqa: E731

    def a(**kw: Any) -> bytes:
        return join_blob(header, savez({**arrays, **kw}))

    def live(n: int, ids: list[int], labels: list[int] | None = None) -> dict[str, np.ndarray]:
        mask = np.zeros_like(arrays["track_mask"])
        mask[:n] = True
        tid = np.zeros_like(arrays["track_ids"])
        tid[:n] = ids
        lab = np.zeros_like(arrays["track_labels"])
        lab[:n] = labels or [0] * n
        return {"track_mask": mask, "track_ids": tid, "track_labels": lab}

    nxt = max(int(header["next_track_id"]), 10)
    no_pose = {k: v for k, v in arrays.items() if k != "prev_ego2global"}
    nan_bev = arrays["prev_bev"].copy()
    nan_bev[0, 0] = np.nan
    bad_pose = arrays["prev_ego2global"].copy()
    bad_pose[:3, :3] = 0.0
    bad_k = arrays["calib_intrinsic"].copy()
    bad_k[0, 0, 0] = 0.0
    mask2 = arrays["track_mask"].view(np.uint8).copy()
    mask2[0] = 2
    huge_npy = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        huge_npy, {"descr": "<f4", "fortran_order": False, "shape": (1 << 28,)}
    )
    members = stored_members(archive)
    obj_npy = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        obj_npy, {"descr": "|O", "fortran_order": False, "shape": arrays["track_scores"].shape}
    )
    obj_npy = obj_npy.getvalue() + b"\0" * 8 * arrays["track_scores"].size
    huge_prev_bev = [
        (m[0], 0, huge_npy.getvalue() + m[2][128:], 1 << 30, m[4]) if m[0] == "prev_bev.npy" else m
        for m in members
    ]
    return {
        "timestamp a string": h(last_timestamp_us="1600000000000000"),
        "timestamp a float": h(last_timestamp_us=1.6e15),
        "timestamp negative": h(last_timestamp_us=-1),
        "timestamp 2**70": h(last_timestamp_us=2**70),
        "timestamp a bool": h(last_timestamp_us=True),
        "next_track_id 2**70": h(next_track_id=2**70),
        "next_track_id 0": h(next_track_id=0),
        "next_track_id a string": h(next_track_id="7"),
        "frame_index negative": h(frame_index=-1),
        "frame_index a float": h(frame_index=2.0),
        "frame_index 2**64": h(frame_index=2**64),
        "prev_bev_valid a string": h(prev_bev_valid="yes"),
        "prev_bev_valid an int": h(prev_bev_valid=1),
        "has_calibration a string": h(has_calibration="true"),
        "scene a number": h(scene=5),
        "scene a list": h(scene=["a"]),
        "scene of 100k characters": h(scene="s" * 100_000),
        "model a number": h(model=7),
        "model of another service": h(model="uniad-other"),
        "version true": h(version=True),
        "format a number": h(format=1),
        "unknown header key": h(evil=1),
        "header without next_track_id": join_blob(
            {k: v for k, v in header.items() if k != "next_track_id"}, archive
        ),
        "header a list": join_blob([1, 2], archive),
        "header nested 100k deep": join_blob(b"[" * 100_000 + b"]" * 100_000, archive),
        "header integer of 5000 digits": join_blob(
            json.dumps({**header, "next_track_id": 0}).replace('"next_track_id": 0', '"next_track_id": ' + "9" * 5000).encode(),
            archive,
        ),
        "header length past the end": STATE_MAGIC + struct.pack("<I", 1 << 31) + b"{}",
        "array_names without prev_bev": h(array_names=[n for n in header["array_names"] if n != "prev_bev"]),
        "pose flag without the pose": join_blob(header, savez(no_pose)),
        "pose without a timestamp": h(last_timestamp_us=None),
        "prev_bev with NaN": a(prev_bev=nan_bev),
        "prev_ego2global singular": a(prev_ego2global=bad_pose),
        "calibration with zero focal length": a(calib_intrinsic=bad_k),
        "track_mask byte 2": a(track_mask=mask2.view(bool)),
        "live slot with id 0": a(**live(1, [0])),
        "live ids repeated": a(**live(2, [3, 3])),
        "live id not below next_track_id": a(**live(1, [nxt + 5])),
        "free slot with an id": a(**{**live(1, [1]), "track_ids": live(2, [1, 2])["track_ids"]}),
        "label out of range": a(**live(1, [1], [10_000])),
        "label negative": a(**live(1, [1], [-1])),
        "track_scores big-endian": a(track_scores=arrays["track_scores"].astype(">f4")),
        "track_ids int32": a(track_ids=arrays["track_ids"].astype(np.int32)),
        "memory of the wrong shape": a(memory=arrays["memory"][:, :1]),
        "extra member": join_blob(header, savez({**arrays, "extra": np.zeros(3)})),
        "object array member": join_blob(header, raw_zip([(m[0], 0, obj_npy, len(obj_npy), zlib.crc32(obj_npy)) if m[0] == "track_scores.npy" else m for m in members])),
        "prev_bev npy header declaring 1 GiB": join_blob(header, raw_zip(huge_prev_bev)),
    }  # fmt: skip


def test_crafted_snapshots_are_400_and_the_service_keeps_answering(
    live_service, snapshot_stream, service_scene, reference_results
) -> None:
    sid, before = snapshot_stream
    url = live_service.url
    header, _ = split_blob(before)
    assert header["has_prev_pose"] and header["has_calibration"]
    for name, blob in _crafts(before).items():
        for target in (sid, "hard-craft-new"):
            r = httpx.put(f"{url}/v1/streams/{target}/state", content=blob)
            assert r.status_code == 400, (name, r.status_code, r.text)
            err = r.json()["error"]
            assert err["code"] == "bad_state", (name, err)
            assert len(err["message"]) > 20
            assert "/work/" not in err["message"] and ".py" not in err["message"], err
        assert httpx.get(f"{url}/v1/streams/hard-craft-new").status_code == 404, name
        assert httpx.get(f"{url}/v1/streams").status_code == 200, name
        assert httpx.get(f"{url}/v1/streams/{sid}").status_code == 200, name
        assert httpx.get(f"{url}/v1/streams/{sid}/state").content == before, name
    # a legitimate change still restores, and the untouched snapshot continues exactly
    other = join_blob({**header, "scene": "another-scene"}, split_blob(before)[1])
    assert httpx.put(f"{url}/v1/streams/hard-craft-ok/state", content=other).status_code == 201
    got = httpx.get(f"{url}/v1/streams/hard-craft-ok/state").content
    assert split_blob(got)[0]["scene"] == "another-scene" and got == other
    calibration, frames = service_scene
    with HttpClient(url, "hard-craft-ok") as c:
        assert c.put_state(before)["created"] is False
        assert c.get_state() == before
        nxt = c.send_frame(frames[2].images, frames[2].meta)
        c.delete_stream()
    assert strip_timing(nxt) == strip_timing(reference_results[2])


def test_crafted_snapshot_over_zenoh_is_bad_state(
    live_service, snapshot_stream, raw_session
) -> None:
    sid, before = snapshot_stream
    crafts = _crafts(before)
    for name in ("timestamp a string", "next_track_id 2**70", "scene a number"):
        ok, obj = _zenoh_query(raw_session, f"uniad/{sid}/state", crafts[name])
        assert not ok and obj["status"] == 400 and obj["error"]["code"] == "bad_state", (name, obj)
    ok, status = _zenoh_query(raw_session, f"uniad/{sid}/status")
    assert ok and status["stream_id"] == sid
    assert httpx.get(f"{live_service.url}/v1/streams/{sid}/state").content == before


# --- finding 12: stream ids ---------------------------------------------------------------------
def test_stream_ids_have_one_grammar_without_dots_only_or_newlines(
    live_service, service_scene, raw_session
) -> None:
    calibration, _ = service_scene
    url = live_service.url
    body = json.dumps(calibration_json(calibration)).encode()
    headers = {"content-type": "application/json"}
    for path_id in ("..", ".", "%2E%2E", "%2e", ".hidden", "x%0A", "x%0D%0A"):
        status, data = _raw_http(url, "PUT", f"/v1/streams/{path_id}", body, headers)
        assert status == 422, (path_id, status, data)
        assert json.loads(data)["error"]["code"] == "validation_error"
        status, _ = _raw_http(url, "PUT", f"/v1/streams/{path_id}/state", b"x", headers)
        assert status == 422, path_id
    listed = [s["stream_id"] for s in httpx.get(f"{url}/v1/streams").json()["streams"]]
    assert not any(s.strip(".") == "" or "\n" in s for s in listed), listed
    # over zenoh: the same grammar
    payload = dumps_json(calibration_json(calibration))
    for sid in ("x\n", "..", ".", ".hidden", "x\r\n"):
        ok, obj = _zenoh_query(raw_session, f"uniad/{sid}/calibration", payload)
        assert not ok and obj["status"] == 422 and obj["error"]["code"] == "validation_error", (
            sid,
            obj,
        )
        ok, obj = _zenoh_query(raw_session, f"uniad/{sid}/status")
        assert not ok and obj["status"] == 422, (sid, obj)
    listed = [s["stream_id"] for s in httpx.get(f"{url}/v1/streams").json()["streams"]]
    assert not any(s.strip(".") == "" or "\n" in s for s in listed), listed
    # ids with dots inside still work, on both transports
    for sid in ("car.7", "a..b", "-x-", "_"):
        status, data = _raw_http(url, "PUT", f"/v1/streams/{sid}", body, headers)
        assert status == 201, (sid, data)
        ok, obj = _zenoh_query(raw_session, f"uniad/{sid}/status")
        assert ok and obj["stream_id"] == sid, obj
        assert httpx.delete(f"{url}/v1/streams/{sid}").status_code == 200
    ok, obj = _zenoh_query(raw_session, "uniad/zen.1/calibration", payload)
    assert ok and obj["stream_id"] == "zen.1", obj
    assert httpx.delete(f"{url}/v1/streams/zen.1").status_code == 200
    # the OpenAPI path parameter states the grammar
    spec = httpx.get(f"{url}/openapi.json").json()
    param = next(
        p for p in spec["paths"]["/v1/streams/{stream_id}/state"]["put"]["parameters"]
        if p["name"] == "stream_id"
    )  # fmt: skip
    assert param["schema"]["pattern"] == STREAM_ID_PATTERN
    assert "." in param["description"] and "not" in param["description"]


def test_stream_id_pattern_is_anchored_and_shared() -> None:
    from uniad.service import deps, schemas, zenoh_server

    for bad in ("", ".", "..", "...", ".x", "x\n", "x\r", " x", "x/y", "*", "x" * 129, "é"):
        assert not schemas.valid_stream_id(bad), repr(bad)
    for good in ("x", "car-1", "a.b", "a..b", "x" * 128, "_", "-"):
        assert schemas.valid_stream_id(good), good
    assert zenoh_server._STREAM_RE is schemas.STREAM_ID_RE
    assert deps.STREAM_ID_PATTERN is schemas.STREAM_ID_PATTERN


def test_default_snapshot_limit_fits_the_bundled_model_and_documents_base() -> None:
    from uniad.conventions import default_rig
    from uniad.geometry import transform, yaw_to_quat
    from uniad.graph_spec import symbols
    from uniad.runtime.snapshot import MAX_SCENE_CHARS
    from uniad.runtime.stream_state import StreamState
    from uniad.runtime.validation import parse_calibration
    from uniad.service.settings import Settings

    manifest = json.loads((REPO / "models" / "uniad-nano" / "manifest.json").read_text())
    sym = symbols(manifest["config"])
    rig = parse_calibration(default_rig((64, 36)))
    pose = transform([1.0, 2.0, 0.1], yaw_to_quat(0.3))
    big = StreamState.empty("uniad-nano", sym, rig)
    big.prev_ego2global, big.last_timestamp_us, big.prev_bev_valid = pose, 1, True
    big.scene = "s" * MAX_SCENE_CHARS
    limit = Settings().max_state_bytes
    assert 4 * len(big.to_bytes()) < limit  # a few times the bundled model's largest snapshot
    # base (D 256, 200 x 200 BEV, 128 slots): the size settings.py and the docs state
    base = {"Nt": 128, "D": 256, "L": 4, "H": 200, "W": 200}
    b = StreamState.empty("uniad-base", base, rig)
    b.prev_ego2global, b.last_timestamp_us, b.prev_bev_valid = pose, 1, True
    b.scene = "s" * MAX_SCENE_CHARS
    assert abs(len(b.to_bytes()) - 41_764_493) < 200
    assert "41,764,493" in (REPO / "service" / "settings.py").read_text()

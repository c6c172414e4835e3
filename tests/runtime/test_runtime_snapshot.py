"""Snapshot: frames 1-10 straight == frames 1-5, ``to_bytes``, restore in a new process, 6-10;
restore checks the archive against the model shapes before it reads a member (issue 29)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.fixtures.models import scene_frames
from uniad.runtime.orchestrator import Runtime

REPO = Path(__file__).resolve().parents[2]
FRAMES, SPLIT = 10, 5

SCRIPT = r"""
import importlib.util, json, sys
from pathlib import Path

models_dir, dataroot, blob_path, out_path, repo = sys.argv[1:6]
sys.path.insert(0, repo)
spec = importlib.util.spec_from_file_location("fixture_models", Path(repo) / "tests/fixtures/models.py")
fm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fm)
from uniad.runtime.orchestrator import Runtime, StreamState

rt = Runtime(models_dir, threads=1)
frames, _ = fm.scene_frames(Path(dataroot), int(sys.argv[6]))
state = rt.load_state(Path(blob_path).read_bytes())
results = []
for f in frames[int(sys.argv[7]):]:
    state, r = rt.step(state, f, include_map=True)
    r.pop("timing_ms")
    results.append(r)
Path(out_path).write_text(json.dumps({"results": results, "state": state.to_bytes().hex()}))
"""


def _strip(r: dict) -> dict:
    return json.loads(json.dumps({k: v for k, v in r.items() if k != "timing_ms"}))


def test_snapshot_restored_in_a_new_process_continues_exactly(
    nano_export, small_world, tmp_path: Path
) -> None:
    models_dir, _ = nano_export
    rt = Runtime(models_dir, threads=1)  # one thread: bit-identical kernels across processes
    frames, calib = scene_frames(small_world, FRAMES)
    state = rt.new_state(calib)
    straight = []
    for f in frames:
        state, r = rt.step(state, f, include_map=True)
        straight.append(_strip(r))
    assert any(r["tracks"] for r in straight[SPLIT:]), "the continuation must carry tracks"

    state = rt.new_state(calib)
    for f in frames[:SPLIT]:
        state, _ = rt.step(state, f, include_map=True)
    blob = state.to_bytes()
    assert state.live_tracks() > 0, "the snapshot must hold live tracks"
    (tmp_path / "state.bin").write_bytes(blob)
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(models_dir), str(small_world), str(tmp_path / "state.bin"),
         str(tmp_path / "out.json"), str(REPO), str(FRAMES), str(SPLIT)],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads((tmp_path / "out.json").read_text())
    assert len(out["results"]) == FRAMES - SPLIT
    for i, r in enumerate(out["results"]):
        assert r == straight[SPLIT + i], f"frame {SPLIT + i} differs after restore"
    # and the final state equals the one stepped straight through
    final = rt.load_state(bytes.fromhex(out["state"]))
    s2 = rt.new_state(calib)
    for f in frames:
        s2, _ = rt.step(s2, f, include_map=True)
    assert final == s2


# --- issue 29 (finding 1 and 4): restore validates before it allocates --------------------------
SYM = {"Nt": 4, "D": 8, "L": 3, "H": 5, "W": 5, "C": 10}


def _state() -> Any:
    from uniad.conventions import default_rig
    from uniad.geometry import transform, yaw_to_quat
    from uniad.runtime.stream_state import StreamState
    from uniad.runtime.validation import parse_calibration

    st = StreamState.empty("uniad-test", SYM, parse_calibration(default_rig((64, 36))))
    rng = np.random.default_rng(0)
    st.prev_bev[...] = rng.standard_normal(st.prev_bev.shape)
    st.track_mask[:] = [True, False, True, False]
    st.track_ids[:] = [3, 0, 5, 0]
    st.track_labels[:] = [2, 0, 9, 0]
    st.prev_bev_valid = True
    st.prev_ego2global = transform([1.0, 2.0, 0.1], yaw_to_quat(0.3))
    st.last_timestamp_us = 1_600_000_000_123_456
    st.next_track_id, st.frame_index, st.scene = 6, 4, "scene-0001"
    return st


def test_restore_with_the_model_shapes_is_exact() -> None:
    from uniad.runtime.stream_state import StreamState

    st = _state()
    back = StreamState.from_bytes(st.to_bytes(), sym=SYM, model="uniad-test")
    assert back == st and back.to_bytes() == st.to_bytes()
    empty = StreamState.empty("uniad-test", SYM)
    assert StreamState.from_bytes(empty.to_bytes(), sym=SYM) == empty


def test_restore_refuses_members_from_the_zip_directory_before_reading_them(monkeypatch) -> None:
    """A compressed, oversized or foreign member is refused from the central directory: the
    member is never opened (``ZipFile.open`` fails the test if it is called)."""
    import io
    import struct
    import zipfile

    from uniad.runtime.stream_state import StateError, StreamState

    blob = _state().to_bytes()
    (n,) = struct.unpack("<I", blob[8:12])
    head, archive = blob[: 12 + n], blob[12 + n :]
    with zipfile.ZipFile(io.BytesIO(archive)) as z:
        members = {i.filename: z.read(i) for i in z.infolist()}

    def rezip(compression: int = zipfile.ZIP_STORED, **replace: bytes) -> bytes:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression) as z:
            for name, data in {**members, **replace}.items():
                z.writestr(name, data)
        return head + buf.getvalue()

    def opened(*a: Any, **k: Any) -> Any:
        raise AssertionError("a member was read before its checks")

    prev = members["prev_bev.npy"]
    cases = {
        "deflated members": rezip(zipfile.ZIP_DEFLATED),
        "bz2 members": rezip(zipfile.ZIP_BZIP2),
        "prev_bev of another size": rezip(**{"prev_bev.npy": prev + b"\0" * 4096}),
        "prev_bev truncated": rezip(**{"prev_bev.npy": prev[:-4]}),
        "unknown member": rezip(**{"bomb.npy": b"\0" * 10}),
    }
    monkeypatch.setattr(zipfile.ZipFile, "open", opened)
    for bad in cases.values():
        with pytest.raises(StateError):
            StreamState.from_bytes(bad, sym=SYM, model="uniad-test")
    with pytest.raises(StateError, match="made by model"):
        StreamState.from_bytes(blob, sym=SYM, model="uniad-other")
    with pytest.raises(StateError, match="track_query declares"):
        StreamState.from_bytes(blob, sym={**SYM, "Nt": 5}, model="uniad-test")

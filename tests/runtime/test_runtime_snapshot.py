"""Snapshot: frames 1-10 straight == frames 1-5, ``to_bytes``, restore in a new process, 6-10."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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

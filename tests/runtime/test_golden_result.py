"""The bundled model's result on the example frame is pinned (``tests/data/golden_example.json``).

Three frames of the README's example inputs (``examples/``), 0.5 s apart with the ego 1 m
further ahead each frame, so the second and third frames run with temporal state (carried track
queries, previous BEV, ego-motion compensation). Run through the torch-free runtime on the
plain CPU execution provider in fp32, so the pin does not depend on OpenVINO or AMX.

Regenerate (only when a change is meant to move the result)::

    python tests/runtime/test_golden_result.py --write
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden_example.json"
FRAMES = 3
STEP_US = 500_000
#: float32 graphs on different x86-64 CPUs (AVX-512 with or without AMX) agree to ~1e-5 relative;
#: this tolerance is loose enough for that and far tighter than any real change of the model.
ATOL = 2e-3
#: occupancy cells allowed to flip at the threshold between CPUs (of 5 x H x W)
OCC_FLIPS = 0.002


def _example_results() -> list[dict[str, Any]]:
    import cv2

    from uniad.conventions import CAMERAS
    from uniad.runtime.orchestrator import Frame, Runtime

    ex = ROOT / "examples"
    calibration = json.loads((ex / "calibration.json").read_text())["cameras"]
    meta = json.loads((ex / "frame" / "meta.json").read_text())
    images = {
        cam: cv2.cvtColor(cv2.imread(str(ex / "frame" / f"{cam}.jpg")), cv2.COLOR_BGR2RGB)
        for cam in CAMERAS
    }
    rt = Runtime(threads=1, provider="cpu", precision="fp32", overlap=False)
    state = rt.new_state(calibration)
    w, x, y, z = meta["ego_pose"]["rotation"]
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    results = []
    for i in range(FRAMES):
        t = np.asarray(meta["ego_pose"]["translation"], float)
        t[:2] += i * np.array([np.cos(yaw), np.sin(yaw)])
        frame = Frame(
            images=images,
            timestamp_us=int(meta["timestamp"]) + i * STEP_US,
            command=meta["command"],
            ego_translation=t.tolist(),
            ego_rotation=meta["ego_pose"]["rotation"],
            scene=meta.get("scene"),
        )
        state, result = rt.step(state, frame, include_map=True)
        result.pop("timing_ms")
        results.append(result)
    rt.close()
    return results


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, bool | str) or obj is None:
        return []
    if isinstance(obj, int | float):
        return [float(obj)]
    if isinstance(obj, dict):
        return [v for k in sorted(obj) for v in _numbers(obj[k])]
    return [v for item in obj for v in _numbers(item)]


def _skeleton(obj: Any) -> Any:
    """Everything that must match exactly: keys, list lengths, strings, ints that are ids."""
    if isinstance(obj, dict):
        return {k: _skeleton(v) for k, v in obj.items() if k not in ("data",)}
    if isinstance(obj, list):
        return [_skeleton(v) for v in obj]
    if isinstance(obj, float):
        return "float"
    return obj


def _compare(got: dict[str, Any], want: dict[str, Any]) -> None:
    from uniad.wire import rle_decode

    got_occ, want_occ = got.pop("occupancy"), want.pop("occupancy")
    got_map, want_map = got.pop("map"), want.pop("map")
    assert _skeleton(got) == _skeleton(want)
    np.testing.assert_allclose(_numbers(got), _numbers(want), rtol=0, atol=ATOL)
    shape = want_occ["shape"]
    assert got_occ["shape"] == shape
    a = rle_decode(got_occ["data"], shape)
    b = rle_decode(want_occ["data"], shape)
    assert b.any(), "the pinned occupancy is empty: the pin would not notice a change"
    assert (a != b).mean() <= OCC_FLIPS, f"{int((a != b).sum())} occupancy cells differ"
    assert _skeleton(got_map["elements"]) == _skeleton(want_map["elements"])
    np.testing.assert_allclose(
        _numbers(got_map["elements"]), _numbers(want_map["elements"]), rtol=0, atol=ATOL
    )
    assert got_map["classes"] == want_map["classes"]
    for name, runs in want_map["masks"].items():
        a = rle_decode(got_map["masks"][name], want_map["shape"])
        b = rle_decode(runs, want_map["shape"])
        assert (a != b).mean() <= OCC_FLIPS, f"map {name}: {int((a != b).sum())} cells differ"


def test_bundled_model_result_on_the_example_frames_is_pinned() -> None:
    want = json.loads(GOLDEN.read_text())
    got = json.loads(json.dumps(_example_results()))
    assert len(got) == len(want) == FRAMES
    assert any(r["tracks"] for r in want), "no tracks pinned: the pin would not notice a change"
    for g, w in zip(got, want, strict=True):
        _compare(g, w)


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        GOLDEN.write_text(json.dumps(_example_results()) + "\n")
        print(f"wrote {GOLDEN}")

"""A stream's own LiDAR calibration (registration ``lidar``): used by an official model,
kept in the snapshot, refused when implausible; version-2 snapshots still restore."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest

from uniad.conventions import default_rig
from uniad.geometry import matrix_to_quat, transform
from uniad.runtime.orchestrator import FrameError, Runtime
from uniad.runtime.snapshot import STATE_MAGIC
from uniad.runtime.stream_state import StreamState
from uniad.runtime.validation import parse_calibration, parse_lidar

OWN = {"translation": [1.2, 0.1, 1.9], "rotation": [0.7, 0.0, 0.0, -0.71]}  # normalised


def test_parse_lidar_normalises_and_refuses() -> None:
    v = parse_lidar(OWN)
    assert v.shape == (7,) and abs(np.linalg.norm(v[3:]) - 1) < 1e-12
    for bad in (
        {"translation": [0, 0, 0]},
        {**OWN, "extra": 1},
        {**OWN, "translation": [0, 0, 50.0]},
        {**OWN, "rotation": [0, 0, 0, 0]},
        {**OWN, "translation": [0, float("inf"), 0]},
        [1, 2, 3],
    ):
        with pytest.raises(FrameError) as e:
            parse_lidar(bad)
        assert e.value.code == "bad_calibration" and "lidar" in e.value.message


def test_an_official_stream_uses_its_own_lidar(official_small, small_world) -> None:
    from uniad.dataset import NuScenesDataset
    from uniad.metrics.trace import official_frames

    rt = Runtime(official_small[0], provider="cpu", precision="fp32")
    ((_, frame, calib, _),) = official_frames(
        NuScenesDataset(small_world), "scene-0000", 0, 1, rt.lidar2ego
    )
    own = rt.new_state(calib, OWN)
    default = rt.new_state(calib)
    np.testing.assert_allclose(rt.lidar2ego_of(default), rt.lidar2ego)
    q = np.asarray(OWN["rotation"]) / np.linalg.norm(OWN["rotation"])
    m = transform(OWN["translation"], q.tolist())
    np.testing.assert_allclose(rt.lidar2ego_of(own), m, atol=1e-12)
    tr: dict = {}
    state, _ = rt.step(own, frame, trace=tr)
    got = tr["prepare"]["outputs"]["lidar2img"]
    tr_default: dict = {}
    rt.step(default, frame, trace=tr_default)
    ref = tr_default["prepare"]["outputs"]["lidar2img"]
    # lidar2img = (K inv(cam2ego)) lidar2ego: the same camera part, the stream's extrinsic
    cam_part = ref @ np.linalg.inv(rt.lidar2ego)
    np.testing.assert_allclose(got, cam_part @ m, rtol=1e-9, atol=1e-9 * np.abs(got).max())
    assert not np.allclose(got, ref)
    restored = rt.load_state(state.to_bytes())
    np.testing.assert_array_equal(restored.lidar_extrinsic, state.lidar_extrinsic)
    assert state.lidar_extrinsic.any()


def _v2_blob(state: StreamState) -> bytes:
    """``state`` written as a version-2 snapshot (before ``lidar_extrinsic``)."""
    blob = state.to_bytes()
    (n,) = struct.unpack("<I", blob[8:12])
    header = json.loads(blob[12 : 12 + n])
    arrays = dict(np.load(io.BytesIO(blob[12 + n :])))
    del arrays["lidar_extrinsic"]
    header["version"] = 2
    header["array_names"] = sorted(arrays)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    head = json.dumps(header, sort_keys=True).encode()
    return STATE_MAGIC + struct.pack("<I", len(head)) + head + buf.getvalue()


def test_a_version_2_snapshot_restores_with_the_models_extrinsic() -> None:
    sym = {"Nt": 4, "D": 8, "L": 2, "H": 3, "W": 3, "C": 10}
    s = StreamState.empty("m", sym, parse_calibration(default_rig((64, 36))))
    s.track_mask[1], s.track_ids[1], s.next_track_id = True, 1, 2
    r = StreamState.from_bytes(_v2_blob(s), sym=sym, model="m")
    assert r == s and not r.lidar_extrinsic.any()
    bad = _v2_blob(s).replace(b'"version": 2', b'"version": 9')
    with pytest.raises(FrameError, match="versions"):
        StreamState.from_bytes(bad, sym=sym, model="m")


def test_a_snapshot_with_an_implausible_lidar_is_refused() -> None:
    sym = {"Nt": 2, "D": 4, "L": 1, "H": 2, "W": 2, "C": 10}
    s = StreamState.empty("m", sym)
    s.lidar_extrinsic[:] = [0.0, 0.0, 50.0, 1.0, 0.0, 0.0, 0.0]
    with pytest.raises(FrameError, match="lidar_extrinsic"):
        StreamState.from_bytes(s.to_bytes(), sym=sym, model="m")
    s.lidar_extrinsic[:] = [0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0]  # not a unit quaternion
    with pytest.raises(FrameError, match="lidar_extrinsic"):
        StreamState.from_bytes(s.to_bytes(), sym=sym, model="m")
    s.lidar_extrinsic[:] = [0.5, 0.0, 1.8, *matrix_to_quat(np.eye(3))]
    assert StreamState.from_bytes(s.to_bytes(), sym=sym, model="m") == s

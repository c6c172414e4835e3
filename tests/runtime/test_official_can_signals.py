"""CAN signals sent with a frame go into an official model's ``can_bus``; bad ones are refused."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from uniad.official import can_bus_delta, can_bus_raw
from uniad.runtime.orchestrator import FrameError, Runtime

SIGNALS = {
    "velocity": [4.0, 0.25, 0.0],
    "acceleration": [0.5, -0.1, 0.02],
    "rotation_rate": [0.0, 0.01, 0.05],
}


@pytest.fixture(scope="module")
def two_frames(official_small, small_world):
    from uniad.dataset import NuScenesDataset
    from uniad.metrics.trace import official_frames

    rt = Runtime(official_small[0], provider="cpu", precision="fp32")
    frames = official_frames(NuScenesDataset(small_world), "scene-0000", 0, 2, rt.lidar2ego)
    return rt, frames


def test_sent_signals_replace_the_estimate(two_frames):
    rt, frames = two_frames
    state = rt.new_state(frames[0][2])
    state, _ = rt.step(state, frames[0][1])
    frame = dataclasses.replace(frames[1][1], can_signals=SIGNALS)
    tr_sent: dict = {}
    tr_est: dict = {}
    rt.step(state, frame, trace=tr_sent)
    rt.step(state, frames[1][1], trace=tr_est)
    got = tr_sent["prepare"]["outputs"]["can_bus"]
    raw = can_bus_raw(
        np.asarray(frame.ego_translation),
        np.asarray(frame.ego_rotation),
        np.array(SIGNALS["velocity"]),
        np.array(SIGNALS["acceleration"]),
        np.array(SIGNALS["rotation_rate"]),
    )
    want, _, _ = can_bus_delta(raw, state.official_prev[0:3], float(state.official_prev[3]))
    np.testing.assert_allclose(got, want, atol=1e-9)
    # the official layout: acceleration (7-9), rotation rate (10-12), velocity (13-15)
    sent = [SIGNALS[k] for k in ("acceleration", "rotation_rate", "velocity")]
    np.testing.assert_allclose(got[7:16], np.concatenate(sent), atol=1e-12)
    est = tr_est["prepare"]["outputs"]["can_bus"]
    assert not np.allclose(est[7:16], got[7:16])  # the pose estimate differs
    np.testing.assert_allclose(est[[0, 1, 2, 16, 17]], got[[0, 1, 2, 16, 17]])  # deltas alike


@pytest.mark.parametrize(
    "bad",
    [
        {"velocity": [1.0, 0.0, 0.0], "acceleration": [0.0, 0.0, 0.0]},
        {**SIGNALS, "yaw": [0.0, 0.0, 0.0]},
        {**SIGNALS, "velocity": [1.0, float("nan"), 0.0]},
        {**SIGNALS, "rotation_rate": [0.0, 0.0]},
        {**SIGNALS, "acceleration": [5e3, 0.0, 0.0]},
        [1.0, 2.0, 3.0],
    ],
)
def test_bad_signals_are_refused_and_the_state_is_untouched(two_frames, bad):
    rt, frames = two_frames
    state = rt.new_state(frames[0][2])
    before = state.copy()
    with pytest.raises(FrameError) as e:
        rt.step(state, dataclasses.replace(frames[0][1], can_signals=bad))
    assert e.value.code == "bad_can_bus" and "can_bus" in e.value.message
    assert state == before

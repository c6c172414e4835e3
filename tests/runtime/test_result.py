"""uniad.runtime.result: tracks and forecasts as the result JSON, rounded to the documented decimals."""

from __future__ import annotations

import numpy as np

from uniad.conventions import CLASSES
from uniad.runtime.result import METRE_DECIMALS, UNIT_DECIMALS, forecasts_json, tracks_json


def test_tracks_take_their_fields_from_the_box_columns_rounded() -> None:
    boxes = np.array(
        [[1.234567, -2.5, 0.1, 1.9, 4.51234, 1.6, 0.7853981, 3.333333, -0.000049]], np.float32
    )
    (t,) = tracks_json(np.array([7]), np.array([8]), np.array([0.9876543], np.float32), boxes)
    assert t["id"] == 7 and t["label"] == CLASSES[8] == "pedestrian"
    assert t["center"] == [round(float(boxes[0, i]), METRE_DECIMALS) for i in range(3)]
    assert t["size"] == [1.9, 4.5123, 1.6]
    assert t["yaw"] == round(float(boxes[0, 6]), UNIT_DECIMALS) and t["score"] == 0.98765
    assert t["velocity"] == [3.3333, -0.0]
    assert all(type(v) is float for v in (*t["center"], *t["size"], t["yaw"], t["score"]))
    assert tracks_json(np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 9))) == []


def test_forecasts_keep_every_mode_in_order() -> None:
    rng = np.random.default_rng(0)
    traj = rng.normal(0, 30, (2, 6, 12, 2)).astype(np.float32)
    probs = rng.random((2, 6)).astype(np.float32)
    out = forecasts_json(np.array([3, 5]), traj, probs)
    assert [f["track_id"] for f in out] == [3, 5]
    m = out[1]["modes"][4]
    assert m["probability"] == round(float(probs[1, 4]), UNIT_DECIMALS)
    assert np.array(m["trajectory"]).shape == (12, 2)
    assert np.abs(np.array(m["trajectory"]) - traj[1, 4]).max() <= 0.5 * 10**-METRE_DECIMALS + 1e-6
    assert forecasts_json(np.zeros(0, int), np.zeros((0, 6, 12, 2)), np.zeros((0, 6))) == []

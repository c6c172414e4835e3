"""scripts/calibrate_map.py: every thing class gets its own best (query score, mask threshold)."""

from __future__ import annotations

import numpy as np


def test_sweep_picks_a_pair_per_class_and_a_stuff_threshold(load_script) -> None:
    cm = load_script("calibrate_map")
    h = w = 8
    gt = np.zeros((4, h, w), bool)
    gt[0, 2] = True  # a lane row
    gt[1, 5] = True  # a boundary row
    gt[3, :4] = True  # drivable: the upper half
    things = np.zeros((3, h, w), np.float32)
    things[0, 2] = 0.3  # the lane query is unsure: only a mask threshold below 0.3 finds it
    things[1, 5] = 0.9  # the boundary query is sure ...
    things[1, 6] = 0.6  # ... with a spill that only a threshold >= 0.6 removes
    cls = np.array([[0.7, 0.0, 0.0], [0.0, 0.7, 0.0], [0.0, 0.0, 0.05]], np.float32)
    stuff = np.zeros((1, h, w), np.float32)
    stuff[0, :4] = 0.8
    stuff[0, 4] = 0.35
    res = cm.sweep([{"cls": cls, "things": things, "stuff": stuff, "gt": gt}])
    lane, boundary, crossing = res["best"]
    assert lane[1] < 0.3 and lane[0] <= 0.7
    assert boundary[1] >= 0.6 and boundary[0] <= 0.7
    assert res["table"][lane][0] == 1.0 and res["table"][boundary][1] == 1.0
    # one shared pair could not have both: the lane needs < 0.3, the boundary >= 0.6
    assert max(min(v[0], v[1]) for v in res["table"].values()) < 1.0
    assert crossing in res["table"]  # no GT, no prediction at any pair: NaN, still a pair
    assert 0.35 <= res["best_stuff"] < 0.8 and res["stuff"][res["best_stuff"]] == 1.0

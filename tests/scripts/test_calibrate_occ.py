"""scripts/calibrate_occ.py: the IoU-near-best occupancy threshold, shared or per step."""

from __future__ import annotations

import numpy as np

from uniad.conventions import BEVGrid


def test_sweep_picks_the_threshold_each_step_needs(load_script) -> None:
    co = load_script("calibrate_occ")
    grid = BEVGrid(x_min=-20.0, x_max=20.0, y_min=-20.0, y_max=20.0, nx=10, ny=10)  # 4 m cells
    gt = np.zeros((2, 10, 10), bool)
    prob = np.zeros((2, 10, 10), np.float32)
    gt[0, 4, 4] = True
    prob[0, 4, 4] = 0.9  # now: sure of the object ...
    prob[0, 4, 5] = 0.6  # ... with a spill that only a threshold >= 0.6 removes
    gt[1, 4, 6] = True
    prob[1, 4, 6] = 0.3  # a step ahead: unsure, found only below 0.3
    cv = np.zeros_like(gt)
    cv[:, 4, 4] = True  # the baseline stands still: right now, wrong a step ahead
    gt[1, 0, 0] = prob[1, 0, 0] = True  # outside the near range (corner cell centre 18 m)
    res = co.sweep([{"prob": prob.astype(np.float16), "gt": gt, "cv": cv}], grid)
    per_step = co.best_thresholds(res, single=False)
    assert co.THRESHOLDS[per_step[0]] >= 0.6 and co.THRESHOLDS[per_step[1]] < 0.3
    assert co.pooled(res, "near", per_step) == 1.0
    shared = co.best_thresholds(res, single=True)
    assert shared[0] == shared[1] and co.pooled(res, "near", shared) < 1.0
    np.testing.assert_array_equal(res["cv"]["near"], [[1, 1], [0, 2]])  # (inter, union) per step
    assert res["union"]["far"][1].min() >= 2  # the corner cell counts in the far range only

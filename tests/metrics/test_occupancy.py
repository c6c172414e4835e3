"""Known answers for the occupancy metrics (IoU and VPQ, near and far)."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.conventions import BEVGrid
from uniad.metrics.occupancy import (
    OccupancyAccumulator,
    constant_velocity_occupancy,
    decode_occupancy,
    label_instances,
    range_mask,
    vpq_counts,
)
from uniad.runtime.result import occupancy_json
from uniad.wire import rle_encode

#: 1 m cells over [-40, 40] m: the near range (|x|, |y| < 15 m) is the central 30 x 30 cells.
GRID = BEVGrid(-40.0, 40.0, -40.0, 40.0, 80, 80)
T = 5


def _square(ix0: int, iy0: int, size: int = 10, value: int = 1) -> np.ndarray:
    occ = np.zeros((T, *GRID.shape), dtype=np.int32)
    occ[:, iy0 : iy0 + size, ix0 : ix0 + size] = value
    return occ


def test_range_masks() -> None:
    assert range_mask(GRID, 15.0).sum() == 30 * 30
    assert range_mask(GRID, 50.0).all()


def test_perfect_prediction() -> None:
    gt = _square(35, 35)
    acc = OccupancyAccumulator()
    assert acc.update(gt.copy(), gt, GRID)
    m = acc.compute()
    assert m["iou_near"] == m["iou_far"] == 1.0
    assert m["vpq_near"] == m["vpq_far"] == 1.0


def test_shifted_square_gives_exact_iou_and_vpq() -> None:
    gt = _square(35, 35, value=3)
    acc = OccupancyAccumulator()
    acc.update(_square(37, 35, value=8), gt, GRID)  # 2 cells along x: IoU 80 / 120
    m = acc.compute()
    assert m["iou_near"] == pytest.approx(2 / 3)
    assert m["vpq_near"] == pytest.approx(2 / 3)  # matched (> 0.5) at every step
    acc = OccupancyAccumulator()
    acc.update(_square(39, 35, value=8), gt, GRID)  # 4 cells: IoU 60 / 140 < 0.5
    m = acc.compute()
    assert m["iou_near"] == pytest.approx(60 / 140)
    assert m["vpq_near"] == 0.0  # an FP and an FN at every step


def test_vpq_identity_switch_and_false_positive() -> None:
    gt = _square(35, 35, value=1)
    pred = _square(35, 35, value=7)
    pred[3:][pred[3:] == 7] = 9  # the prediction changes identity at step 3
    pred[:, 0:2, 0:2] = 5  # a spurious instance (far range only) at every step
    iou_sum, tp, fp, fn = vpq_counts(pred, gt)
    # steps 0-2 and 4 are TPs; step 3 is a switch (FP + FN); 5 spurious FPs
    assert (tp, fp, fn) == (4, 1 + 5, 1)
    assert iou_sum == pytest.approx(4.0)
    acc = OccupancyAccumulator()
    acc.update(pred, gt, GRID)
    m = acc.compute()
    assert m["vpq_far"] == pytest.approx(4.0 / (4 + 0.5 * 6 + 0.5 * 1))
    assert m["vpq_near"] == pytest.approx(4.0 / (4 + 0.5 * 1 + 0.5 * 1))  # spurious one is far


def test_far_only_instance_is_ignored_near() -> None:
    gt = _square(65, 35, size=5)  # x in [25, 30] m: outside the near range
    acc = OccupancyAccumulator()
    acc.update(np.zeros_like(gt), gt, GRID)
    m = acc.compute()
    assert np.isnan(m["iou_near"]) and np.isnan(m["vpq_near"])
    assert m["iou_far"] == 0.0 and m["vpq_far"] == 0.0


def test_invalid_steps_skip_the_keyframe() -> None:
    acc = OccupancyAccumulator()
    valid = np.array([True, True, True, False, False])
    assert not acc.update(_square(35, 35), _square(35, 35), GRID, valid)
    assert acc.compute()["num_samples"] == 0


def test_label_instances_links_moving_blobs() -> None:
    occ = np.zeros((T, *GRID.shape), dtype=bool)
    for t in range(T):
        occ[t, 10:14, 10 + t : 14 + t] = True  # moves 1 cell per step
        occ[t, 50:53, 60 - t : 63 - t] = True  # moves the other way
    ids = label_instances(occ)
    a, b = ids[0, 11, 11], ids[0, 51, 61]
    assert a > 0 and b > 0 and a != b
    for t in range(T):
        assert set(np.unique(ids[t])) == {0, a, b}
        assert ids[t, 11, 11 + t] == a and ids[t, 51, 61 - t] == b


def test_decode_occupancy_round_trip() -> None:
    occ = _square(20, 30, size=4) > 0
    ids, grid = decode_occupancy(occupancy_json(occ, GRID))
    assert grid == GRID
    assert ((ids > 0) == occ).all()
    assert len(np.unique(ids[ids > 0])) == 1
    # per-agent instances, when the result has them, keep the track ids
    obj = occupancy_json(occ, GRID)
    obj["instances"] = [{"track_id": 42, "data": rle_encode(occ)}]
    ids, _ = decode_occupancy(obj)
    assert set(np.unique(ids)) == {0, 42}


def test_constant_velocity_occupancy_moves_boxes() -> None:
    box = np.array([[0.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 4.0, 0.0]])  # 4 m/s along +x
    occ = constant_velocity_occupancy(box, np.array([6]), GRID)
    assert occ.shape == (T, 80, 80)
    for k in range(T):
        ys, xs = np.nonzero(occ[k] == 6)
        cx = GRID.x_min + (xs.mean() + 0.5) * GRID.res_x
        cy = GRID.y_min + (ys.mean() + 0.5) * GRID.res_y
        assert cx == pytest.approx(2.0 * k, abs=0.51)
        assert cy == pytest.approx(0.0, abs=0.51)

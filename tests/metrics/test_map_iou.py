"""Known answers for the map IoU and the decoding of the result's ``map`` field."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.conventions import MAP_CLASSES, BEVGrid
from uniad.metrics.map_iou import MapAccumulator, decode_map, mask_iou
from uniad.runtime.result import map_json

GRID = BEVGrid(-10.0, 10.0, -10.0, 10.0, 20, 20)


def _masks() -> np.ndarray:
    m = np.zeros((4, 20, 20), dtype=bool)
    m[0, 5, :] = True  # lane divider row
    m[1, :, 3] = True  # boundary column
    m[2, 8:12, 8:12] = True  # crossing 4 x 4
    m[3, 2:18, 2:18] = True  # drivable 16 x 16
    return m


def test_perfect_map() -> None:
    acc = MapAccumulator()
    acc.update(_masks(), _masks())
    assert acc.compute()["iou"] == {c: 1.0 for c in MAP_CLASSES}


def test_shifted_square_masks() -> None:
    gt = _masks()
    pred = np.roll(gt, 1, axis=2)  # one cell along x
    acc = MapAccumulator()
    acc.update(pred, gt)
    iou = acc.compute()["iou"]
    assert iou["ped_crossing"] == pytest.approx(12 / 20)  # 4x4 squares shifted by 1
    assert iou["drivable_area"] == pytest.approx(240 / 272)
    assert iou["lane_divider"] == 1.0  # a full-width row is unchanged by a shift along x
    assert iou["road_boundary"] == 0.0


def test_iou_is_pooled_over_keyframes() -> None:
    gt = np.zeros((4, 20, 20), dtype=bool)
    gt[:, 0:2, 0:2] = True  # 4 cells
    half = gt.copy()
    half[:, 0, 0:2] = False  # 2 of 4
    acc = MapAccumulator()
    acc.update(gt, gt)  # 4 / 4
    acc.update(half, gt)  # 2 / 4
    assert acc.compute()["iou"]["lane_divider"] == pytest.approx(6 / 8)
    assert np.isnan(mask_iou(np.zeros((3, 3)), np.zeros((3, 3))))


def test_decode_result_map() -> None:
    m = _masks()
    labels = np.array([0, 1, 2])
    obj = map_json(m[:3], labels, np.ones(3), np.zeros((3, 4)), m[3:], GRID)
    masks, grid = decode_map(obj)
    assert grid == GRID
    assert (masks == m).all()
    del obj["masks"]["ped_crossing"]
    with pytest.raises(ValueError, match="ped_crossing"):
        decode_map(obj)

"""BEV rendering of results: forward up, left left, everything where the result says."""

from __future__ import annotations

import numpy as np

from uniad.conventions import BEVGrid
from uniad.render import CLASS_COLORS, BevCanvas, box_corners_xy, render_bev
from uniad.runtime.result import occupancy_json

SIZE = 400


def _result(**kw) -> dict:
    base = {
        "frame_index": 3, "timestamp": 5, "tracks": [], "forecasts": [], "occupancy": None,
        "plan": {"command": "straight", "trajectory": [[2.0 * i, 0.0] for i in range(1, 7)],
                 "trajectory_raw": [[2.0 * i, 1.0] for i in range(1, 7)]},
    }  # fmt: skip
    return {**base, **kw}


def _mask(img: np.ndarray, bgr: tuple[int, int, int], tol: int = 30) -> np.ndarray:
    return np.abs(img.astype(int) - np.array(bgr)).max(axis=2) <= tol


def test_canvas_is_forward_up_left_left() -> None:
    c = BevCanvas(SIZE, (-50, 50), (-50, 50))
    assert tuple(c.to_px(np.array([0.0, 0.0]))) == (200, 200)
    col, row = c.to_px(np.array([25.0, 0.0]))
    assert row < 200 and col == 200  # ahead is up
    col, row = c.to_px(np.array([0.0, 25.0]))
    assert col < 200 and row == 200  # left is left


def test_box_corners_follow_yaw() -> None:
    corners = box_corners_xy([10.0, 0.0], [2.0, 4.0, 1.5], np.pi / 2)
    assert np.allclose(corners.mean(axis=0), [10.0, 0.0])
    assert np.allclose(np.ptp(corners[:, 1]), 4.0) and np.allclose(np.ptp(corners[:, 0]), 2.0)


def test_tracks_occupancy_and_plan_are_drawn_where_they_are() -> None:
    grid = BEVGrid(nx=50, ny=50)
    occ = np.zeros((5, 50, 50), bool)
    xs, ys = grid.cell_centers()
    occ[0] = (np.abs(xs + 30) < 3) & (np.abs(ys - 0) < 3)  # 30 m behind the ego
    tracks = [{"id": 7, "label": "car", "score": 0.9, "center": [30.0, -20.0, 0.0],
               "size": [2.0, 4.5, 1.6], "yaw": 0.0, "velocity": [0.0, 0.0]}]  # fmt: skip
    result = _result(tracks=tracks, occupancy=occupancy_json(occ, grid))
    img = render_bev(result, size=SIZE)
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    car = np.argwhere(_mask(img, CLASS_COLORS["car"]))
    assert len(car) > 5
    assert car[:, 0].mean() < SIZE / 2 and car[:, 1].mean() > SIZE / 2  # ahead and to the right
    b, g, r = (img[:, :, k].astype(int) for k in range(3))
    red = np.argwhere((r > 80) & (r - g > 50) & (r - b > 50))
    assert len(red) > 20 and red[:, 0].mean() > SIZE * 0.75  # behind: lower part
    assert abs(red[:, 1].mean() - SIZE / 2) < 10
    green = np.argwhere(_mask(img, (80, 255, 80), 40))
    assert len(green) > 5 and green[:, 0].max() <= SIZE / 2 + 5  # the plan goes forward


def test_empty_and_minimal_results_render() -> None:
    assert render_bev(None, size=128).shape == (128, 128, 3)
    assert render_bev({"tracks": [], "plan": {}}, size=128).shape == (128, 128, 3)

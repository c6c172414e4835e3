"""LiDAR-frame results of an official model -> the API's ego frame (runtime.official_frame)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uniad.conventions import BEVGrid
from uniad.official import LIDAR2EGO_ROTATION, LIDAR2EGO_TRANSLATION, lidar2ego_matrix
from uniad.runtime.official_frame import (
    boxes_to_ego,
    points_to_ego,
    raster_to_ego,
)


def quat_rotate(q: tuple[float, ...], v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q = (w, x, y, z): q v q*, written out."""
    w, x, y, z = q

    def mul(a, b):
        aw, ax, ay, az = a
        bw, bx, by, bz = b
        return (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        )

    n = math.sqrt(w * w + x * x + y * y + z * z)
    q = (w / n, x / n, y / n, z / n)
    r = mul(mul(q, (0.0, *v)), (q[0], -q[1], -q[2], -q[3]))
    return np.array(r[1:])


T = lidar2ego_matrix(LIDAR2EGO_TRANSLATION, LIDAR2EGO_ROTATION)


def test_boxes_follow_the_quaternion_rotation_then_the_translation() -> None:
    rng = np.random.default_rng(0)
    boxes = np.concatenate(
        [rng.uniform(-40, 40, (5, 3)), rng.uniform(0.5, 5, (5, 3)), rng.uniform(-3, 3, (5, 3))],
        axis=1,
    )
    out = boxes_to_ego(boxes, T)
    for b, o in zip(boxes, out, strict=True):
        c = quat_rotate(LIDAR2EGO_ROTATION, b[:3]) + np.array(LIDAR2EGO_TRANSLATION)
        np.testing.assert_allclose(o[:3], c, atol=1e-9)
        np.testing.assert_array_equal(o[3:6], b[3:6])  # sizes unchanged
        h = quat_rotate(LIDAR2EGO_ROTATION, np.array([math.cos(b[6]), math.sin(b[6]), 0.0]))
        assert o[6] == pytest.approx(math.atan2(h[1], h[0]), abs=1e-9)
        v = quat_rotate(LIDAR2EGO_ROTATION, np.array([b[7], b[8], 0.0]))
        np.testing.assert_allclose(o[7:9], v[:2], atol=1e-9)


def test_the_lidar_x_axis_points_to_the_ego_right() -> None:
    # LIDAR_TOP: x right, y forward; ego: x forward, y left. A box heading along LiDAR +x
    # heads along ego -y, and a point 10 m ahead in the LiDAR frame is 10 m ahead of it.
    (o,) = boxes_to_ego(np.array([[0.0, 10.0, 0.0, 2.0, 4.0, 1.5, 0.0, 1.0, 0.0]]), T)
    assert o[6] == pytest.approx(-math.pi / 2, abs=0.03)
    assert o[0] == pytest.approx(10.0 + LIDAR2EGO_TRANSLATION[0], abs=0.05)
    assert abs(o[1]) < 0.05 and o[8] == pytest.approx(-1.0, abs=0.03)
    xy = points_to_ego(np.array([[0.0, 10.0]]), T)
    np.testing.assert_allclose(xy[0], o[:2], atol=0.05)


def test_a_raster_turned_a_quarter_and_shifted_a_cell_takes_the_written_out_cells() -> None:
    grid = BEVGrid(-8.0, 8.0, -8.0, 8.0, 16, 16)  # 1 m cells
    m = np.eye(4)
    m[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # +90 degrees about z
    m[0, 3] = 1.0  # one cell along ego x
    rng = np.random.default_rng(1)
    src = rng.random((2, 16, 16)) > 0.5
    out = raster_to_ego(src, grid, m)
    # ego cell (row y, col x) <- LiDAR point R^T (p - t): x_l = y, y_l = -(x - 1)
    exp = np.zeros_like(src)
    for yi in range(16):
        for xi in range(16):
            xe, ye = -8 + xi + 0.5, -8 + yi + 0.5
            xl, yl = ye, -(xe - 1.0)
            ci, ri = int(math.floor(xl + 8)), int(math.floor(yl + 8))
            if 0 <= ci < 16 and 0 <= ri < 16:
                exp[:, yi, xi] = src[:, ri, ci]
    np.testing.assert_array_equal(out, exp)
    assert not out[:, :, 0].any()  # ego x = -7.5 is LiDAR y = 8.5: off the grid
    assert out.any()


def test_a_single_lidar_cell_lands_where_its_centre_goes() -> None:
    grid = BEVGrid(-50.0, 50.0, -50.0, 50.0, 200, 200)
    src = np.zeros((200, 200), bool)
    src[150, 60] = True  # LiDAR x = -50 + 60.5 * 0.5, y = -50 + 150.5 * 0.5
    out = raster_to_ego(src, grid, T)
    assert 1 <= out.sum() <= 2
    (iy, ix), *_ = np.argwhere(out)
    centre = points_to_ego(np.array([-50 + 60.5 * 0.5, -50 + 150.5 * 0.5]), T)
    assert abs(-50 + (ix + 0.5) * 0.5 - centre[0]) <= 0.5
    assert abs(-50 + (iy + 0.5) * 0.5 - centre[1]) <= 0.5


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        boxes_to_ego(np.zeros((1, 9)), np.eye(3))
    with pytest.raises(ValueError, match="grid"):
        raster_to_ego(np.zeros((5, 10, 10)), BEVGrid(), T)

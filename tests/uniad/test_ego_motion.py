"""uniad.ego_motion: prev2curr and the can-bus vector on known motions."""

import math

import numpy as np
import pytest

from uniad.ego_motion import CAN_BUS_DIM, CAN_BUS_FIELDS, can_bus_vector, prev2curr
from uniad.geometry import apply, transform, yaw_to_quat


def pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    return transform([x, y, z], yaw_to_quat(yaw))


def test_prev2curr_maps_previous_frame_points_into_current_frame():
    prev, curr = pose(10.0, 20.0, 0.0), pose(11.0, 22.0, math.pi / 2)
    m = prev2curr(prev, curr)
    # the current ego origin, seen from the previous frame at (1, 2), maps to the origin
    np.testing.assert_allclose(apply(m, np.array([[1.0, 2.0, 0.0]])), [[0.0, 0.0, 0.0]], atol=1e-12)
    # the previous ego origin is 1 m behind-left in global terms: global (10, 20) relative to
    # (11, 22) is (-1, -2); the current ego faces +y, so x_curr = -2, y_curr = +1
    np.testing.assert_allclose(apply(m, np.zeros((1, 3))), [[-2.0, 1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(prev2curr(curr, curr), np.eye(4), atol=1e-12)


def test_can_bus_on_known_motion():
    prev, curr = pose(0.0, 0.0, 0.0), pose(1.0, 2.0, 0.3)
    v = can_bus_vector(prev, curr, 0.5)
    f = dict(zip(CAN_BUS_FIELDS, v.tolist(), strict=True))
    assert v.shape == (CAN_BUS_DIM,) and v.dtype == np.float32
    assert (f["dx"], f["dy"], f["dz"]) == pytest.approx((1.0, 2.0, 0.0), abs=1e-6)
    assert f["dyaw"] == pytest.approx(0.3, abs=1e-6)
    assert f["speed"] == pytest.approx(math.sqrt(5) / 0.5, rel=1e-6)
    c, s = math.cos(0.3), math.sin(0.3)
    assert (f["vx"], f["vy"]) == pytest.approx(
        ((c * 1 + s * 2) / 0.5, (-s * 1 + c * 2) / 0.5), rel=1e-5
    )
    assert f["yaw_rate"] == pytest.approx(0.6, rel=1e-6)
    assert f["a_lat"] == pytest.approx(math.sqrt(5) / 0.5 * 0.6, rel=1e-5)
    assert (f["dt"], f["valid"]) == pytest.approx((0.5, 1.0))
    assert (f["sin_yaw"], f["cos_yaw"]) == pytest.approx((s, c), abs=1e-6)
    assert f["reserved_16"] == f["reserved_17"] == 0.0


def test_can_bus_motion_entries_do_not_depend_on_the_global_placement():
    g = pose(1234.0, -567.0, 2.0, z=3.0)
    prev, curr = pose(0.0, 0.0, 0.0), pose(2.0, -0.5, -0.2)
    a = can_bus_vector(prev, curr, 0.5)
    b = can_bus_vector(g @ prev, g @ curr, 0.5)
    np.testing.assert_allclose(a[:12], b[:12], atol=1e-4)
    assert not np.allclose(a[12:14], b[12:14])  # the heading entries are global on purpose


def test_can_bus_first_frame_has_zero_motion_and_the_heading():
    v = can_bus_vector(None, pose(5.0, 5.0, math.pi / 2), 0.0)
    assert np.all(v[:12] == 0.0)
    assert v[12] == pytest.approx(1.0) and v[13] == pytest.approx(0.0, abs=1e-7)
    assert np.all(np.isfinite(v))


def test_can_bus_rejects_non_positive_dt_and_bad_poses():
    with pytest.raises(ValueError, match="dt_s must be > 0"):
        can_bus_vector(pose(0, 0, 0), pose(1, 0, 0), 0.0)
    with pytest.raises(ValueError, match="4x4"):
        can_bus_vector(None, np.eye(3), 0.5)
    with pytest.raises(ValueError, match="prev_ego2global"):
        prev2curr(np.full((4, 4), np.nan), np.eye(4))

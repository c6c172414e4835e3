"""uniad.official: each input convention of the official UniAD against its formula written out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uniad.geometry import invert, quat_to_matrix, transform, yaw_to_quat
from uniad.official import (
    LIDAR2EGO_TRANSLATION,
    bev_alignment,
    bev_shift,
    can_bus_delta,
    can_bus_raw,
    lidar2ego_matrix,
    lidar2img,
    motion_signals_step,
    padded_hw,
    planning_command,
    resize_scale,
    yaw_degrees,
)


def pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    return transform([x, y, z], yaw_to_quat(yaw).tolist())


def test_default_lidar_extrinsic_is_the_nuscenes_lidar_top():
    m = lidar2ego_matrix()
    assert np.allclose(m[:3, 3], LIDAR2EGO_TRANSLATION)
    # the LiDAR's x axis (right) is the ego's -y, its y axis (forward) the ego's x, z stays up
    assert np.allclose(m[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=0.05)
    assert np.allclose(m[:3, :3] @ [0, 1, 0], [1, 0, 0], atol=0.05)
    assert np.allclose(m[:3, :3] @ [0, 0, 1], [0, 0, 1], atol=0.05)


def test_padded_size_is_a_multiple_of_32_at_the_bottom_right():
    assert padded_hw((900, 1600)) == (928, 1600)
    assert padded_hw((448, 800)) == (448, 800)
    assert padded_hw((450, 801)) == (480, 832)


def test_lidar2img_is_k_times_the_inverse_chain():
    rng = np.random.default_rng(0)
    k = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    cam2ego = transform([1.7, 0.01, 1.5], (rng.normal(size=4) / 2 + [1, 0, 0, 0]).tolist())
    l2e = lidar2ego_matrix()
    e2g_c, e2g_r = pose(100.0, 50.0, 0.3), pose(100.2, 50.1, 0.31)
    k4 = np.eye(4)
    k4[:3, :3] = k
    want = k4 @ np.linalg.inv(cam2ego) @ np.linalg.inv(e2g_c) @ e2g_r @ l2e
    assert np.allclose(lidar2img(k, cam2ego, l2e, e2g_c, e2g_r), want, rtol=1e-12, atol=1e-9)
    # one pose per frame: the camera's own pose cancels
    assert np.allclose(lidar2img(k, cam2ego, l2e), k4 @ np.linalg.inv(cam2ego) @ l2e)
    # folding the camera pose into the extrinsic (what uniad trace sends) is the same matrix
    folded = invert(e2g_r) @ e2g_c @ cam2ego
    assert np.allclose(lidar2img(k, folded, l2e), want, rtol=1e-10, atol=1e-7)
    # a point 10 m ahead of the ego, seen by a forward camera, lands at depth ~ 10 - 1.7 m
    p_ego = np.array([10.0, 0.0, 1.5, 1.0])
    uvd = lidar2img(k, transform([1.7, 0, 1.5], [0.5, -0.5, 0.5, -0.5]), l2e) @ (
        np.linalg.inv(l2e) @ p_ego
    )
    assert uvd[2] == pytest.approx(8.3, abs=1e-6)
    assert uvd[0] / uvd[2] == pytest.approx(816.3, abs=1e-6)


def test_resize_scales_x_and_y_separately():
    s = resize_scale((900, 1600), (448, 800))
    assert np.allclose(np.diag(s), [800 / 1600, 448 / 900, 1, 1])


def test_yaw_degrees_is_in_0_360():
    assert yaw_degrees(yaw_to_quat(math.radians(30))) == pytest.approx(30)
    assert yaw_degrees(yaw_to_quat(math.radians(-30))) == pytest.approx(330)
    assert yaw_degrees([1.0, 0, 0, 0]) == 0.0


def test_can_bus_layout():
    q = yaw_to_quat(math.radians(-90)).tolist()
    v = can_bus_raw([1, 2, 3], q, [4, 5, 6], [7, 8, 9], [0, 0, 0.5])
    assert v.shape == (18,)
    assert np.allclose(v[0:3], [1, 2, 3]) and np.allclose(v[3:7], q)
    assert np.allclose(v[7:10], [7, 8, 9]) and np.allclose(v[10:13], [0, 0, 0.5])
    assert np.allclose(v[13:16], [4, 5, 6])
    assert v[17] == pytest.approx(270) and v[16] == pytest.approx(1.5 * math.pi)


def test_motion_signals_by_backward_differences():
    # no previous pose: all zero
    z = motion_signals_step(pose(0, 0, 0), None, 0.0)
    assert all(np.all(a == 0) for a in z.values())
    # heading 90 deg, moving 2 m along global y in 0.5 s: 4 m/s forward in the ego frame
    p0, p1 = pose(10, 0, math.pi / 2), pose(10, 2, math.pi / 2 + 0.1)
    s = motion_signals_step(p1, p0, 0.5)
    r1 = quat_to_matrix(yaw_to_quat(math.pi / 2 + 0.1))
    assert np.allclose(s["velocity"], r1.T @ [0, 4, 0])
    assert np.allclose(s["rotation_rate"], [0, 0, 0.2])
    assert np.all(s["acceleration"] == 0)  # no previous velocity
    # the acceleration from the velocity of the interval before: R^T (R v - R' v') / dt
    v_prev = np.array([3.0, 0.0, 0.0])
    s = motion_signals_step(p1, p0, 0.5, v_prev)
    r0 = quat_to_matrix(yaw_to_quat(math.pi / 2))
    want = r1.T @ (r1 @ s["velocity"] - r0 @ v_prev) / 0.5
    assert np.allclose(s["acceleration"], want)
    # the yaw change is wrapped across +-pi
    s = motion_signals_step(pose(0, 0, -math.pi + 0.05), pose(0, 0, math.pi - 0.05), 0.5)
    assert s["rotation_rate"][2] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="dt"):
        motion_signals_step(p1, p0, 0.0)


def test_can_bus_deltas_keep_the_first_frame_absolute():
    raw0 = can_bus_raw([600.0, 1600.0, 0.0], yaw_to_quat(0.5).tolist())
    m0, pos, ang = can_bus_delta(raw0, np.zeros(3), 0.0)
    assert np.allclose(m0, raw0)  # previous values 0: the official first-frame quirk
    raw1 = can_bus_raw([601.0, 1600.5, 0.0], yaw_to_quat(0.52).tolist())
    m1, pos1, ang1 = can_bus_delta(raw1, pos, ang)
    assert np.allclose(m1[0:3], [1.0, 0.5, 0.0])
    assert m1[17] == pytest.approx(math.degrees(0.02))
    assert m1[16] == raw1[16]  # the yaw in rad stays absolute
    assert np.allclose(pos1, raw1[0:3]) and ang1 == raw1[17]


def test_bev_shift_is_the_official_formula():
    rng = np.random.default_rng(1)
    for _ in range(50):
        cb = np.zeros(18)
        cb[0:2] = rng.normal(size=2) * 3
        cb[16] = rng.uniform(0, 2 * math.pi)
        dx, dy = cb[0], cb[1]
        ego = cb[16] / math.pi * 180
        length = math.sqrt(dx**2 + dy**2)
        bev_angle = ego - math.atan2(dy, dx) / math.pi * 180
        want_y = length * math.cos(bev_angle / 180 * math.pi) / 0.512 / 200
        want_x = length * math.sin(bev_angle / 180 * math.pi) / 0.512 / 200
        assert np.allclose(bev_shift(cb, 0.512, (200, 200)), [want_x, want_y], atol=1e-12)
    assert np.all(bev_shift(np.zeros(18), 0.512, (200, 200)) == 0)


def test_planning_command_from_the_route():
    l2g = pose(100, 100, 0.3) @ lidar2ego_matrix()

    def ahead(x_right: float, y_fwd: float) -> np.ndarray:
        return l2g @ transform([x_right, y_fwd, 0.0], [1.0, 0, 0, 0])

    assert planning_command(l2g, []) == 2
    assert planning_command(l2g, [ahead(0, 3), ahead(2.5, 10)]) == 0  # right
    assert planning_command(l2g, [ahead(0, 3), ahead(-2.0, 10)]) == 1  # left
    assert planning_command(l2g, [ahead(0, 3), ahead(1.9, 10)]) == 2
    # only the next six keyframes count: the 7th is past the horizon
    route = [ahead(0, k) for k in range(1, 7)] + [ahead(30, 7)]
    assert planning_command(l2g, route) == 2


def test_bev_alignment_holds_the_shift_and_the_rotation():
    cb = np.zeros(18)
    cb[0:2], cb[16], cb[17] = [1.0, 2.0], 0.7, 3.5
    a = bev_alignment(cb, 0.512, (200, 200))
    assert np.allclose(a[:2], bev_shift(cb, 0.512, (200, 200)))
    assert a[2] == math.cos(math.radians(-3.5)) and a[3] == math.sin(math.radians(-3.5))

"""Ego motion between two keyframes: the ``prev2curr`` transform and the 18-d can-bus vector.

Torch-free (numpy only). The runtime (from the two ego poses of consecutive frames of a stream)
and the training dataset (from consecutive keyframes of a scene) both call these functions, so the
BEV encoder sees exactly the same numbers in training and in deployment.

The can-bus vector (``CAN_BUS_FIELDS``, length ``CAN_BUS_DIM`` = 18, float32) replaces the
official nuScenes CAN-bus signal (which a generic client does not have) with quantities that two
ego poses and their time difference determine. Everything is expressed relative to the ego, so
the vector does not depend on where the ego is in the global frame:

=====  ==================  ==============================================================
index  name                meaning
=====  ==================  ==============================================================
0-2    ``dx, dy, dz``      translation of the current ego origin in the previous ego frame (m)
3      ``dyaw``            yaw of the current ego relative to the previous one (rad, wrapped)
4      ``speed``           planar speed over the interval, ``hypot(dx, dy) / dt`` (m/s)
5-7    ``vx, vy, vz``      mean velocity over the interval, in the current ego frame (m/s)
8      ``yaw_rate``        ``dyaw / dt`` (rad/s)
9      ``a_lat``           centripetal acceleration proxy ``speed * yaw_rate`` (m/s^2)
10     ``dt``              time since the previous frame (s)
11     ``valid``           1.0 when a previous pose was given, else 0.0
12-13  ``sin_yaw, cos_yaw``  heading of the current ego in the global frame
14-15  ``roll, pitch``     of the current ego in the global frame (rad; 0 on flat ground)
16-17  reserved            always 0.0
=====  ==================  ==============================================================

Acceleration along the path would need a third pose; it is left out rather than faked. On the
first frame of a stream (``prev_ego2global is None``) every motion entry (0-11) is 0.0, and the
pose-only entries (12-15) are filled, so the vector is always finite and valid model input.
"""

from __future__ import annotations

import numpy as np

from uniad.geometry import invert, wrap_angle, yaw_of

#: Names of the can-bus vector entries, in order (see the module docstring).
CAN_BUS_FIELDS: tuple[str, ...] = (
    "dx",
    "dy",
    "dz",
    "dyaw",
    "speed",
    "vx",
    "vy",
    "vz",
    "yaw_rate",
    "a_lat",
    "dt",
    "valid",
    "sin_yaw",
    "cos_yaw",
    "roll",
    "pitch",
    "reserved_16",
    "reserved_17",
)
CAN_BUS_DIM = len(CAN_BUS_FIELDS)
assert CAN_BUS_DIM == 18


def _check_pose(m: np.ndarray, name: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(
            f"{name} must be a finite 4x4 ego-to-global transform, got shape {m.shape}"
        )
    return m


def prev2curr(prev_ego2global: np.ndarray, curr_ego2global: np.ndarray) -> np.ndarray:
    """(4, 4) transform mapping points of the previous ego frame into the current ego frame.

    ``p_curr = prev2curr @ p_prev`` with ``prev2curr = inv(curr_ego2global) @ prev_ego2global``.
    """
    prev = _check_pose(prev_ego2global, "prev_ego2global")
    curr = _check_pose(curr_ego2global, "curr_ego2global")
    return invert(curr) @ prev


def _roll_pitch(r: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (ZYX Euler convention) of a 3x3 rotation matrix."""
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    return roll, pitch


def can_bus_vector(
    prev_ego2global: np.ndarray | None, curr_ego2global: np.ndarray, dt_s: float
) -> np.ndarray:
    """The (18,) float32 can-bus vector for a frame (fields in ``CAN_BUS_FIELDS``).

    ``prev_ego2global`` is the previous frame's (4, 4) ego-to-global pose or None on a first
    frame; ``dt_s`` the time since the previous frame in seconds (ignored when there is none,
    must be > 0 otherwise).
    """
    curr = _check_pose(curr_ego2global, "curr_ego2global")
    out = np.zeros(CAN_BUS_DIM, dtype=np.float64)
    yaw = yaw_of(curr)
    out[12], out[13] = np.sin(yaw), np.cos(yaw)
    out[14], out[15] = _roll_pitch(curr[:3, :3])
    if prev_ego2global is None:
        return out.astype(np.float32)
    prev = _check_pose(prev_ego2global, "prev_ego2global")
    if not np.isfinite(dt_s) or dt_s <= 0:
        raise ValueError(
            f"dt_s must be > 0 seconds when a previous pose is given, got {dt_s}; "
            "pass prev_ego2global=None to start a new stream"
        )
    curr_in_prev = invert(prev) @ curr  # current ego pose in the previous ego frame
    d = curr_in_prev[:3, 3]
    dyaw = float(wrap_angle(yaw_of(curr_in_prev)))
    # mean velocity: the global displacement expressed in the current ego frame
    v = curr[:3, :3].T @ (curr[:3, 3] - prev[:3, 3]) / dt_s
    speed = float(np.hypot(d[0], d[1]) / dt_s)
    yaw_rate = dyaw / dt_s
    out[0:3] = d
    out[3] = dyaw
    out[4] = speed
    out[5:8] = v
    out[8] = yaw_rate
    out[9] = speed * yaw_rate
    out[10] = dt_s
    out[11] = 1.0
    return out.astype(np.float32)

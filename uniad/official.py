"""The official UniAD's input conventions, torch-free: LiDAR frame, ``lidar2img``, image
preprocessing, the 18-value ``can_bus`` and its per-frame deltas, the planning command.

A model converted from the official checkpoint (``uniad convert``, config ``conventions =
"official"``) works in the frame of the nuScenes LIDAR_TOP sensor, as the official code does:
x right, y forward, z up, origin about 0.94 m ahead of and 1.84 m above the ego origin. Its
inputs are built here exactly as the official data pipeline builds them
(``tools/data_converter/uniad_nuscenes_converter.py``, ``NuScenesE2EDataset.get_data_info``,
the test pipeline and ``UniAD.forward_test`` of OpenDriveLab/UniAD at commit dd161b2), and its
outputs are turned into the API's ego frame with :func:`lidar2ego_matrix`.

``can_bus`` layout (``CAN_BUS_FIELDS``, float64)::

    0-2 position (global, m)     3-6 orientation quaternion (w, x, y, z)
    7-9 acceleration (ego, m/s^2)  10-12 rotation rate (ego, rad/s)  13-15 velocity (ego, m/s)
    16 yaw (rad, [0, 2 pi))      17 yaw (deg, [0, 360))

The CAN signals (7-15) come from the frame's ``meta`` when a client sends them, otherwise from
the ego poses by backward differences (:func:`motion_signals_step`). ``forward_test`` then replaces
the position and the yaw in degrees by their change since the previous frame
(:func:`can_bus_delta`); the previous values start at 0, so the first frame of a stream keeps
the absolute position and yaw (an official quirk kept as it is).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from uniad.geometry import invert, quat_to_matrix, transform

#: nuScenes LIDAR_TOP calibration (translation m, rotation quaternion w, x, y, z): the default
#: LiDAR extrinsic of an official model (its manifest; a stream may override it).
LIDAR2EGO_TRANSLATION: tuple[float, float, float] = (0.985793, 0.0, 1.84019)
LIDAR2EGO_ROTATION: tuple[float, float, float, float] = (
    0.706749235646644,
    -0.015300993788500868,
    0.01739745181256607,
    -0.7070846669051719,
)
#: ``NormalizeMultiviewImage`` of the official config: BGR order, caffe means, std 1.
IMAGE_MEAN_BGR: tuple[float, float, float] = (103.530, 116.280, 123.675)
IMAGE_STD: tuple[float, float, float] = (1.0, 1.0, 1.0)
#: ``PadMultiViewImage(size_divisor=32)``: zeros at the bottom and the right.
PAD_DIVISOR = 32
#: The official nuScenes image size (H, W); the default resize target (no resize).
NUSCENES_IMAGE_HW: tuple[int, int] = (900, 1600)
#: ``get_sdc_planning_label``: keyframes ahead, and the lateral offset (m) that makes a turn.
PLANNING_STEPS = 6
COMMAND_LATERAL_M = 2.0

CAN_BUS_FIELDS: tuple[str, ...] = (
    "x", "y", "z", "qw", "qx", "qy", "qz",
    "ax", "ay", "az", "wx", "wy", "wz", "vx", "vy", "vz",
    "yaw_rad", "yaw_deg",
)  # fmt: skip
CAN_BUS_DIM = len(CAN_BUS_FIELDS)


def lidar2ego_matrix(
    translation: Sequence[float] = LIDAR2EGO_TRANSLATION,
    rotation: Sequence[float] = LIDAR2EGO_ROTATION,
) -> np.ndarray:
    """(4, 4) float64 LiDAR -> ego transform (``p_ego = M @ p_lidar``)."""
    return transform(list(translation), list(rotation))


def padded_hw(hw: Sequence[int], divisor: int = PAD_DIVISOR) -> tuple[int, int]:
    """The network input size of images of ``hw`` after ``PadMultiViewImage``."""
    h, w = int(hw[0]), int(hw[1])
    return (-(-h // divisor) * divisor, -(-w // divisor) * divisor)


def lidar2img(
    intrinsic: np.ndarray,
    cam2ego: np.ndarray,
    lidar2ego: np.ndarray,
    ego2global_cam: np.ndarray | None = None,
    ego2global_ref: np.ndarray | None = None,
) -> np.ndarray:
    """(4, 4) float64 LiDAR -> pixels of one camera, as the official converter builds it.

    ``K4 @ inv(cam2ego) @ inv(ego2global_cam) @ ego2global_ref @ lidar2ego`` with ``K4`` the
    3x3 intrinsic padded to 4x4; ``ego2global_cam`` is the ego pose at the camera's own
    timestamp and ``ego2global_ref`` the one at the reference (LiDAR) timestamp. Without them
    (one pose per frame, as the API has) the two cancel.
    """
    k4 = np.eye(4)
    k4[:3, :3] = np.asarray(intrinsic, np.float64)
    m = invert(np.asarray(cam2ego, np.float64))
    if ego2global_cam is not None and ego2global_ref is not None:
        m = m @ invert(np.asarray(ego2global_cam, np.float64)) @ np.asarray(ego2global_ref)
    return k4 @ m @ np.asarray(lidar2ego, np.float64)


def resize_scale(from_hw: Sequence[int], to_hw: Sequence[int]) -> np.ndarray:
    """(4, 4) ``diag(W / W0, H / H0, 1, 1)``: what a resize does to ``lidar2img``
    (``RandomScaleImageMultiViewImage`` with separate x and y factors)."""
    s = np.eye(4)
    s[0, 0] = to_hw[1] / from_hw[1]
    s[1, 1] = to_hw[0] / from_hw[0]
    return s


def quaternion_yaw(rotation: Sequence[float]) -> float:
    """Yaw (rad, (-pi, pi]) of a w, x, y, z quaternion: the direction of its rotated x axis
    (the nuScenes devkit's ``quaternion_yaw``)."""
    v = quat_to_matrix(rotation) @ np.array([1.0, 0.0, 0.0])
    return float(np.arctan2(v[1], v[0]))


def yaw_degrees(rotation: Sequence[float]) -> float:
    """The converter's ``patch_angle``: yaw in degrees, in [0, 360)."""
    a = quaternion_yaw(rotation) / np.pi * 180.0
    return a + 360.0 if a < 0 else a


def motion_signals_step(
    ego2global: np.ndarray,
    prev_ego2global: np.ndarray | None,
    dt_s: float,
    prev_velocity: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The CAN signals of a frame from its pose and the previous one, by backward differences.

    In the ego frame of this frame, with R, p this pose and R', p' the previous one:
    ``velocity = R^T (p - p') / dt``, ``rotation_rate = (0, 0, wrap(yaw - yaw') / dt)``,
    ``acceleration = R^T (R v - R' v') / dt`` with v' = ``prev_velocity``, the previous
    frame's velocity (in its own ego frame). Each is zero where the previous pose (and, for
    the acceleration, the previous velocity) is missing. Returns float64 ``velocity``,
    ``acceleration``, ``rotation_rate``.
    """
    out = {k: np.zeros(3) for k in ("velocity", "acceleration", "rotation_rate")}
    if prev_ego2global is None:
        return out
    cur, prev = np.asarray(ego2global, np.float64), np.asarray(prev_ego2global, np.float64)
    if not dt_s > 0:
        raise ValueError(f"dt must be > 0 s with a previous pose, got {dt_s}")
    r, rp = cur[:3, :3], prev[:3, :3]
    v = r.T @ (cur[:3, 3] - prev[:3, 3]) / dt_s
    out["velocity"] = v
    dy = (quaternion_yaw_matrix(cur) - quaternion_yaw_matrix(prev) + np.pi) % (2 * np.pi) - np.pi
    out["rotation_rate"] = np.array([0.0, 0.0, dy / dt_s])
    if prev_velocity is not None:
        out["acceleration"] = r.T @ (r @ v - rp @ np.asarray(prev_velocity, np.float64)) / dt_s
    return out


def quaternion_yaw_matrix(m: np.ndarray) -> float:
    """:func:`quaternion_yaw` of the rotation of a (4, 4) or (3, 3) matrix."""
    v = np.asarray(m, np.float64)[:3, :3] @ np.array([1.0, 0.0, 0.0])
    return float(np.arctan2(v[1], v[0]))


def can_bus_raw(
    translation: Sequence[float],
    rotation: Sequence[float],
    velocity: Sequence[float] = (0.0, 0.0, 0.0),
    acceleration: Sequence[float] = (0.0, 0.0, 0.0),
    rotation_rate: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """The (18,) float64 ``can_bus`` of a frame before ``forward_test`` (``CAN_BUS_FIELDS``):
    the ego pose (translation, w x y z quaternion), the CAN signals, the yaw in rad and deg."""
    out = np.zeros(CAN_BUS_DIM)
    out[0:3] = np.asarray(translation, np.float64)
    out[3:7] = np.asarray(rotation, np.float64)
    out[7:10] = np.asarray(acceleration, np.float64)
    out[10:13] = np.asarray(rotation_rate, np.float64)
    out[13:16] = np.asarray(velocity, np.float64)
    deg = yaw_degrees(rotation)
    out[16] = deg / 180.0 * np.pi
    out[17] = deg
    return out


def can_bus_delta(
    raw: np.ndarray, prev_pos: np.ndarray, prev_angle: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """``forward_test``'s in-place change of ``can_bus``: position and yaw (deg) minus the
    previous frame's. Returns ``(model can_bus, prev_pos, prev_angle)`` for the next frame
    (the previous values of a new stream are 0, so its first frame keeps the absolute ones)."""
    out = np.asarray(raw, np.float64).copy()
    pos, angle = out[0:3].copy(), float(out[17])
    out[0:3] -= np.asarray(prev_pos, np.float64)
    out[17] -= float(prev_angle)
    return out, pos, angle


def bev_shift(can_bus: np.ndarray, grid_length_m: float, bev_hw: Sequence[int]) -> np.ndarray:
    """(2,) the shift (x, y, in grid fractions) that the official BEV encoder adds to its
    temporal reference points, from a model ``can_bus`` (its position delta and absolute yaw)."""
    dx, dy = float(can_bus[0]), float(can_bus[1])
    ego_angle = float(can_bus[16]) / np.pi * 180.0
    length = math.sqrt(dx * dx + dy * dy)
    bev_angle = ego_angle - math.atan2(dy, dx) / np.pi * 180.0
    shift_y = length * math.cos(bev_angle / 180.0 * np.pi) / grid_length_m / bev_hw[0]
    shift_x = length * math.sin(bev_angle / 180.0 * np.pi) / grid_length_m / bev_hw[1]
    return np.array([shift_x, shift_y])


def bev_alignment(can_bus: np.ndarray, grid_length_m: float, bev_hw: Sequence[int]) -> np.ndarray:
    """(4,) float64 what the official BEV encoder aligns the previous frame with: the TSA
    shift (x, y; :func:`bev_shift`), and the cosine and sine of the previous BEV's rotation
    (the ``can_bus`` yaw change in degrees, counter-clockwise; computed in float64 as
    torchvision computes its rotation matrix, so the graph's float32 grid is the same)."""
    rot = math.radians(-float(can_bus[17]))  # as torchvision: radians of the negated angle
    return np.array([*bev_shift(can_bus, grid_length_m, bev_hw), math.cos(rot), math.sin(rot)])


def planning_command(lidar2global: np.ndarray, future_lidar2global: Sequence[np.ndarray]) -> int:
    """The command of ``get_sdc_planning_label``: where the LiDAR origin is at the last of the
    next (up to ``PLANNING_STEPS``) keyframes, in the current LiDAR frame: x >= 2 m -> 0
    (right), x <= -2 m -> 1 (left), otherwise and without a next keyframe 2 (forward)."""
    future = list(future_lidar2global)[:PLANNING_STEPS]
    if not future:
        return 2
    p = invert(np.asarray(lidar2global, np.float64)) @ np.asarray(future[-1])[:, 3]
    if p[0] >= COMMAND_LATERAL_M:
        return 0
    if p[0] <= -COMMAND_LATERAL_M:
        return 1
    return 2


def normalize_image_bgr(img_bgr: np.ndarray) -> np.ndarray:
    """(h, w, 3) BGR image -> float32 minus the caffe means (std 1), channels last."""
    return np.asarray(img_bgr, np.float32) - np.asarray(IMAGE_MEAN_BGR, np.float32)

"""Torch-free rigid-body geometry: quaternions [w, x, y, z], 4x4 transforms, camera projection.

Naming: ``a2b`` is the 4x4 matrix that maps homogeneous points of frame ``a`` into frame ``b``
(``p_b = a2b @ p_a``), as in nuScenes' ``sensor2ego`` and ``ego2global``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from uniad.conventions import BEVGrid


def quat_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] -> 3x3 rotation matrix (normalises the input)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion [w, x, y, z] with w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    t = np.trace(r)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians -> quaternion [w, x, y, z]."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_to_yaw(q: Sequence[float] | np.ndarray) -> float:
    """Yaw (rotation about +z, radians, CCW from +x) of a quaternion [w, x, y, z]."""
    r = quat_to_matrix(q)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def transform(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """4x4 transform from a translation (3,) and a quaternion [w, x, y, z]."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def invert(m: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    r = m[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ m[:3, 3]
    return out


def apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3)."""
    p = np.asarray(points, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def apply_2d(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply the planar part (rotation about z and x, y translation) of a 4x4 transform to (..., 2)."""
    p = np.asarray(xy, dtype=np.float64)
    return p @ m[:2, :2].T + m[:2, 3]


def yaw_of(m: np.ndarray) -> float:
    """Yaw of the rotation part of a 4x4 transform."""
    return float(np.arctan2(m[1, 0], m[0, 0]))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def ego2img(intrinsic: np.ndarray, sensor2ego: np.ndarray) -> np.ndarray:
    """4x4 projection from ego-frame points to image pixels: ``[u*d, v*d, d, 1] = P @ [x, y, z, 1]``.

    ``intrinsic`` is the 3x3 K of the image size the projection is for; ``sensor2ego`` the 4x4
    camera-to-ego extrinsics. This is the lidar2img matrix of BEVFormer with the ego frame in
    place of the LiDAR frame.
    """
    k = np.eye(4)
    k[:3, :3] = intrinsic
    return k @ invert(sensor2ego)


def project(p: np.ndarray, points: np.ndarray, eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Project ego points (N, 3) with a 4x4 ``ego2img`` -> pixels (N, 2) and depth (N,)."""
    q = np.asarray(points, dtype=np.float64) @ p[:3, :3].T + p[:3, 3]
    depth = q[:, 2]
    uv = q[:, :2] / np.maximum(depth[:, None], eps)
    return uv, depth


def box_corners(box: np.ndarray) -> np.ndarray:
    """8 corners (8, 3) of a box [x, y, z, w, l, h, yaw, ...] (z is the box centre).

    nuScenes size convention: ``l`` along the heading (x of the box), ``w`` across it.
    Corner order: bottom face (front-left, front-right, back-right, back-left), then top face.
    """
    x, y, z, w, l, h, yaw = (float(v) for v in box[:7])
    dx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    dy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    dz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + c * dx - s * dy, y + s * dx + c * dy, z + dz], axis=1)


def box_footprint(box: np.ndarray) -> np.ndarray:
    """Ground footprint polygon (4, 2) of a box [x, y, z, w, l, h, yaw, ...]."""
    return box_corners(box)[:4, :2]


def bev_cells_seen(
    ego2img_: np.ndarray,
    grid: BEVGrid,
    z_range: tuple[float, float],
    z_anchors: int,
    image_hw: tuple[int, int],
    margin: float = 1e-3,
) -> np.ndarray:
    """BEV cells each camera sees, as the BEV encoder's spatial cross-attention counts them.

    A cell is seen when one of its ``z_anchors`` pillar points (BEVFormer's anchors from
    ``z_min + 0.5`` to ``z_max - 0.5`` m) projects in front of the camera and inside the image.
    ``margin`` (in normalised image units) widens the image a little, so a cell on the border is
    counted even if float32 rounding in the model decides the other way: the count is an upper
    bound of the model's. ego2img_ (N, 4, 4) for ``image_hw`` pixels -> (N,) int counts.
    """
    hi, wi = image_hw
    xs = grid.x_min + (np.arange(grid.nx) + 0.5) * grid.res_x
    ys = grid.y_min + (np.arange(grid.ny) + 0.5) * grid.res_y
    zr = z_range[1] - z_range[0]
    zs = np.linspace(0.5, zr - 0.5, z_anchors) + z_range[0]
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    pts = np.stack(
        [
            np.broadcast_to(gx.reshape(1, -1), (z_anchors, gx.size)),
            np.broadcast_to(gy.reshape(1, -1), (z_anchors, gy.size)),
            np.broadcast_to(zs[:, None], (z_anchors, gx.size)),
            np.ones((z_anchors, gx.size)),
        ],
        -1,
    )  # (Z, HW, 4)
    cam = np.einsum("nij,zqj->nzqi", np.asarray(ego2img_, dtype=np.float64), pts)
    depth = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam[..., 0] / np.maximum(depth, 1e-5) / wi
        v = cam[..., 1] / np.maximum(depth, 1e-5) / hi
    inside = (
        (depth > 1e-5 - margin)
        & (u > -margin)
        & (u < 1 + margin)
        & (v > -margin)
        & (v < 1 + margin)
    )
    return inside.any(axis=1).sum(axis=1).astype(np.int64)

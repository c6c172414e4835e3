"""Results of an official-conventions model, from its LiDAR frame to the API's ego frame.

The official UniAD model works in the nuScenes LIDAR_TOP frame (``uniad.official``); the API
reports every box, trajectory and raster in the ego frame (``docs/ARCHITECTURE.md``). With
``T = lidar2ego`` (4, 4), rotation ``R`` and translation ``t``:

- a box centre ``c`` goes to ``R c + t``; its heading vector ``(cos yaw, sin yaw, 0)`` to ``R``
  of it, whose planar angle is the ego-frame yaw; its velocity ``(vx, vy, 0)`` to ``R v``
  (the planar part is kept); its size is unchanged. This is what the official nuScenes export
  does with a ``NuScenesBox`` (``rotate`` then ``translate``).
- trajectories and the plan are points of the official BEV plane (LiDAR ``z = 0``):
  ``R (x, y, 0) + t``, planar part.
- a BEV raster (official layout: row = y, column = x on a :class:`~uniad.conventions.BEVGrid`
  in the LiDAR frame) is resampled onto the same grid in the ego frame: each ego cell takes the
  LiDAR cell nearest to its centre's LiDAR-frame position (``R^T (p - t)``, ``p`` on the ego
  ``z = t_z`` plane, i.e. the LiDAR ``z = 0`` plane to within the rig's tilt), cells that fall
  outside the LiDAR grid are empty.
"""

from __future__ import annotations

import numpy as np

from uniad.conventions import BEVGrid


def _split(lidar2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(lidar2ego, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"lidar2ego must be a (4, 4) matrix, got shape {t.shape}")
    return t[:3, :3], t[:3, 3]


def boxes_to_ego(boxes: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """(N, 9) boxes (x, y, z, w, l, h, yaw, vx, vy) in the LiDAR frame -> the same in the ego
    frame, float64."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    r, t = _split(lidar2ego)
    out = b.copy()
    out[:, 0:3] = b[:, 0:3] @ r.T + t
    head = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))], axis=1) @ r.T
    out[:, 6] = np.arctan2(head[:, 1], head[:, 0])
    vel = np.concatenate([b[:, 7:9], np.zeros((len(b), 1))], axis=1) @ r.T
    out[:, 7:9] = vel[:, :2]
    return out


def points_to_ego(xy: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """(..., 2) points of the LiDAR BEV plane (z = 0) -> (..., 2) ego-frame x, y, float64."""
    p = np.asarray(xy, dtype=np.float64)
    if p.shape[-1] != 2:
        raise ValueError(f"points must end in (x, y), got shape {p.shape}")
    r, t = _split(lidar2ego)
    return p @ r[:2, :2].T + t[:2]


def raster_index(grid: BEVGrid, lidar2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every ego cell of ``grid``: the flat index of the nearest LiDAR cell (H, W) int64
    and whether it lies on the LiDAR grid (H, W) bool."""
    r, t = _split(lidar2ego)
    gx, gy = grid.cell_centers()
    pe = np.stack([gx, gy, np.full(gx.shape, t[2])], axis=-1)
    pl = (pe - t) @ r  # R^T (p - t), row vectors
    cr = grid.to_index(pl[..., :2])
    col, row = np.rint(cr[..., 0]).astype(np.int64), np.rint(cr[..., 1]).astype(np.int64)
    inside = (col >= 0) & (col < grid.nx) & (row >= 0) & (row < grid.ny)
    flat = np.where(inside, row * grid.nx + col, 0)
    return flat, inside


def raster_to_ego(raster: np.ndarray, grid: BEVGrid, lidar2ego: np.ndarray) -> np.ndarray:
    """(..., H, W) raster on ``grid`` in the LiDAR frame -> the same grid in the ego frame
    (nearest cell; zero / False outside the LiDAR grid)."""
    a = np.asarray(raster)
    if a.shape[-2:] != grid.shape:
        raise ValueError(f"raster shape {a.shape} does not end in the grid's {grid.shape}")
    flat, inside = raster_index(grid, lidar2ego)
    src = a.reshape(*a.shape[:-2], -1)
    out = np.take(src, flat.reshape(-1), axis=-1).reshape(a.shape)
    return np.where(inside, out, np.zeros((), a.dtype))

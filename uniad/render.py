"""Bird's-eye-view rendering of a result (OpenCV), forward up: what replay and the viewer draw.

Drawn from the result JSON only (docs/ARCHITECTURE.md "Result"), so any client can render what the
service answered: the occupancy (now brightest, the future fading), the optional online map,
every track as an oriented box with its id, its forecast modes (the most likely one thicker),
and the plan (optimised in green, raw in grey) from the ego at the centre.

Image axes: ego +x (forward) points up and +y (left) points left, so pixel
``col = (y_max - y) / (y_max - y_min) * W`` and ``row = (x_max - x) / (x_max - x_min) * H``.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from uniad.wire import rle_decode  # the result's RLE, defined once (numpy only)

#: BGR colour per detection class.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "car": (255, 160, 40),
    "truck": (200, 90, 255),
    "construction_vehicle": (0, 140, 255),
    "bus": (255, 60, 160),
    "trailer": (160, 160, 255),
    "barrier": (180, 180, 180),
    "motorcycle": (60, 220, 255),
    "bicycle": (40, 255, 200),
    "pedestrian": (60, 60, 255),
    "traffic_cone": (0, 200, 255),
}
#: BGR colour per map class (the optional ``map`` object).
MAP_COLORS: dict[str, tuple[int, int, int]] = {
    "drivable_area": (55, 50, 45),
    "lane_divider": (150, 150, 150),
    "road_boundary": (90, 170, 230),
    "ped_crossing": (200, 200, 120),
}
EGO_SIZE_WL = (1.85, 4.08)  # nuScenes ego width, length (m), drawn at the origin
_BACKGROUND = (25, 22, 20)


class BevCanvas:
    """Ego-frame metres -> pixels of a square, forward-up canvas of ``size`` x ``size``."""

    def __init__(self, size: int, x_range: tuple[float, float], y_range: tuple[float, float]):
        self.size = int(size)
        self.x_min, self.x_max = float(x_range[0]), float(x_range[1])
        self.y_min, self.y_max = float(y_range[0]), float(y_range[1])
        self.px_per_m = self.size / (self.x_max - self.x_min)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) ego (x, y) metres -> (..., 2) int32 pixel (col, row)."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (self.y_max - xy[..., 1]) / (self.y_max - self.y_min) * self.size
        row = (self.x_max - xy[..., 0]) / (self.x_max - self.x_min) * self.size
        return np.round(np.stack([col, row], axis=-1)).astype(np.int32)

    def grid_to_image(self, mask_yx: np.ndarray) -> np.ndarray:
        """A BEV array indexed [iy, ix] (x, y ascending) -> (size, size) forward-up image."""
        up = np.ascontiguousarray(np.asarray(mask_yx)[::-1, ::-1].T)
        return cv2.resize(
            up.astype(np.uint8), (self.size, self.size), interpolation=cv2.INTER_NEAREST
        )


def box_corners_xy(center: list[float], size: list[float], yaw: float) -> np.ndarray:
    """(4, 2) ego-frame corners of a box: ``size`` = [w, l, h] (nuScenes), ``yaw`` about +z."""
    w, l = float(size[0]), float(size[1])
    local = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2]])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.asarray(center[:2], dtype=np.float64)


def _ranges(result: dict[str, Any]) -> tuple[tuple[float, float], tuple[float, float]]:
    occ = result.get("occupancy") or {}
    rng = occ.get("range_m")
    if isinstance(rng, list) and len(rng) == 2 and all(isinstance(r, list) for r in rng):
        return (float(rng[0][0]), float(rng[0][1])), (float(rng[1][0]), float(rng[1][1]))
    return (-51.2, 51.2), (-51.2, 51.2)


def _draw_occupancy(img: np.ndarray, canvas: BevCanvas, occ: dict[str, Any]) -> None:
    if occ.get("encoding") != "rle":
        return
    masks = rle_decode(occ["data"], occ["shape"])  # (T, H, W)
    t_steps = masks.shape[0]
    for t in range(t_steps - 1, -1, -1):  # future first, so "now" ends on top
        m = canvas.grid_to_image(masks[t]).astype(bool)
        strength = 1.0 - 0.7 * t / max(t_steps - 1, 1)
        colour = np.array([60, 60, 240], dtype=np.float64) * strength
        img[m] = (0.6 * img[m] + 0.4 * colour).astype(
            np.uint8
        )  # translucent: grid and boxes stay visible


def _draw_map(img: np.ndarray, canvas: BevCanvas, mp: dict[str, Any]) -> None:
    if not isinstance(mp, dict) or mp.get("encoding") != "rle":
        return
    shape = list(mp.get("shape") or [])
    for name in ("drivable_area", "ped_crossing", "road_boundary", "lane_divider"):
        runs = (mp.get("masks") or {}).get(name)
        if runs is None:
            continue
        m = canvas.grid_to_image(rle_decode(runs, shape)).astype(bool)
        img[m] = np.array(MAP_COLORS[name], dtype=np.uint8)


def _grid_lines(img: np.ndarray, canvas: BevCanvas, step_m: float = 10.0) -> None:
    for v in np.arange(np.ceil(canvas.x_min / step_m) * step_m, canvas.x_max, step_m):
        a, b = canvas.to_px(np.array([[v, canvas.y_min], [v, canvas.y_max]]))
        cv2.line(img, tuple(a), tuple(b), (45, 42, 40), 1)
    for v in np.arange(np.ceil(canvas.y_min / step_m) * step_m, canvas.y_max, step_m):
        a, b = canvas.to_px(np.array([[canvas.x_min, v], [canvas.x_max, v]]))
        cv2.line(img, tuple(a), tuple(b), (45, 42, 40), 1)


def render_bev(
    result: dict[str, Any] | None, size: int = 512, title: str | None = None
) -> np.ndarray:
    """A result -> (size, size, 3) uint8 BGR image, forward up (see the module docstring).

    ``result`` None draws the empty grid with the ego and "no frame yet" (the viewer before a
    stream's first frame).
    """
    result = result or {}
    x_range, y_range = _ranges(result)
    canvas = BevCanvas(size, x_range, y_range)
    img = np.full((size, size, 3), _BACKGROUND, dtype=np.uint8)
    if result.get("map"):
        _draw_map(img, canvas, result["map"])
    if result.get("occupancy"):
        _draw_occupancy(img, canvas, result["occupancy"])
    _grid_lines(img, canvas)
    lw = max(1, size // 400)

    centers: dict[int, np.ndarray] = {}
    for tr in result.get("tracks") or []:
        colour = CLASS_COLORS.get(tr.get("label", ""), (255, 255, 255))
        corners = canvas.to_px(box_corners_xy(tr["center"], tr["size"], float(tr["yaw"])))
        cv2.polylines(img, [corners.reshape(-1, 1, 2)], True, colour, lw, cv2.LINE_AA)
        front = corners[:2].mean(axis=0).astype(np.int32)
        c_px = canvas.to_px(np.asarray(tr["center"][:2]))
        cv2.line(img, tuple(c_px), tuple(front), colour, lw, cv2.LINE_AA)
        centers[int(tr["id"])] = np.asarray(tr["center"][:2], dtype=np.float64)
        cv2.putText(
            img,
            str(tr["id"]),
            (int(c_px[0]) + 4, int(c_px[1]) - 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35 * size / 512,
            colour,
            1,
            cv2.LINE_AA,
        )

    for fc in result.get("forecasts") or []:
        modes = fc.get("modes") or []
        if not modes:
            continue
        best = int(np.argmax([m.get("probability", 0.0) for m in modes]))
        start = centers.get(int(fc.get("track_id", -1)))
        for k, mode in enumerate(modes):
            traj = np.asarray(mode["trajectory"], dtype=np.float64).reshape(-1, 2)
            if start is not None:
                traj = np.vstack([start[None], traj])
            pts = canvas.to_px(traj).reshape(-1, 1, 2)
            colour = (80, 230, 255) if k == best else (60, 140, 160)
            cv2.polylines(img, [pts], False, colour, lw + (1 if k == best else 0), cv2.LINE_AA)

    ego = canvas.to_px(box_corners_xy([0.0, 0.0], list(EGO_SIZE_WL), 0.0))
    cv2.fillPoly(img, [ego.reshape(-1, 1, 2)], (240, 240, 240))
    plan = result.get("plan") or {}
    for key, colour, width in (
        ("trajectory_raw", (150, 150, 150), lw),
        ("trajectory", (80, 255, 80), lw + 1),
    ):
        waypoints = plan.get(key)
        if waypoints:
            pts = np.vstack([[0.0, 0.0], np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)])
            cv2.polylines(
                img, [canvas.to_px(pts).reshape(-1, 1, 2)], False, colour, width, cv2.LINE_AA
            )
            for p in canvas.to_px(pts[1:]):
                cv2.circle(img, tuple(p), lw + 1, colour, -1, cv2.LINE_AA)

    scale = 0.45 * size / 512
    lines = []
    if title:
        lines.append(title)
    if result:
        lines.append(
            f"frame {result.get('frame_index', '?')}  t={result.get('timestamp', '?')}  "
            f"tracks {len(result.get('tracks') or [])}  cmd {plan.get('command', '?')}"
        )
    else:
        lines.append("no frame yet")
    for i, text in enumerate(lines):
        cv2.putText(
            img,
            text,
            (8, int(18 * size / 512) * (i + 1)),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (235, 235, 235),
            1,
            cv2.LINE_AA,
        )
    return img


def encode_png(img_bgr: np.ndarray) -> bytes:
    """BGR image -> PNG bytes."""
    ok, buf = cv2.imencode(".png", img_bgr)
    if not ok:
        raise ValueError(f"could not encode an image of shape {img_bgr.shape} as PNG")
    return buf.tobytes()


__all__ = ["BevCanvas", "box_corners_xy", "encode_png", "render_bev", "rle_decode"]

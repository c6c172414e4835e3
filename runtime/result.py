"""Conversion of decoded model outputs into the result schema of docs/ARCHITECTURE.md (numpy only).

Occupancy and map masks use the run-length encoding of ``uniad.wire`` (``encoding: "rle"``,
``rle_encode``). Grid indexing is that of
``uniad.conventions.BEVGrid``: ``[iy, ix]``, cell centre ``x = x_min + (ix + 0.5) * res_x``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uniad.conventions import CLASSES, MAP_STUFF_CLASSES, MAP_THING_CLASSES, STEP_S, BEVGrid
from uniad.wire import rle_encode

#: Decimals of the result's numbers: 0.1 mm for positions, sizes and trajectories, 1e-5 for
#: scores, probabilities and angles. float32 model outputs carry ~7 significant digits; their
#: float64 reprs (17 digits) made the JSON 2-3x larger and slower to write and to parse.
METRE_DECIMALS = 4
UNIT_DECIMALS = 5


def _round_list(a: np.ndarray, decimals: int = METRE_DECIMALS) -> list[Any]:
    return np.round(np.asarray(a, dtype=np.float64), decimals).tolist()


def _round(x: float, decimals: int = UNIT_DECIMALS) -> float:
    return round(float(x), decimals)


def tracks_json(
    ids: np.ndarray, labels: np.ndarray, scores: np.ndarray, boxes: np.ndarray
) -> list[dict[str, Any]]:
    """Reported tracks: ids (N,), labels (N,), scores (N,), boxes (N, 9) BOX_FIELDS, ego frame."""
    # one rounding and one tolist per array, not per track (postprocess time, docs/BENCHMARKS.md)
    b = np.asarray(boxes, dtype=np.float64).reshape(len(ids), 9)
    metres = np.round(b, METRE_DECIMALS).tolist()
    yaw = np.round(b[:, 6], UNIT_DECIMALS).tolist() if len(ids) else []
    sc = np.round(np.asarray(scores, dtype=np.float64), UNIT_DECIMALS).tolist()
    return [
        {
            "id": int(ids[i]),
            "label": CLASSES[int(labels[i])],
            "score": sc[i],
            "center": metres[i][0:3],
            "size": metres[i][3:6],
            "yaw": yaw[i],
            "velocity": metres[i][7:9],
        }
        for i in range(len(ids))
    ]


def forecasts_json(ids: np.ndarray, traj_xy: np.ndarray, probs: np.ndarray) -> list[dict[str, Any]]:
    """Forecasts: ids (N,), traj_xy (N, K, T, 2) ego-frame metres, probs (N, K)."""
    traj = np.round(np.asarray(traj_xy, dtype=np.float64), METRE_DECIMALS).tolist()
    pr = np.round(np.asarray(probs, dtype=np.float64), UNIT_DECIMALS).tolist()
    return [
        {
            "track_id": int(ids[i]),
            "modes": [
                {"probability": pr[i][k], "trajectory": traj[i][k]} for k in range(len(traj[i]))
            ],
        }
        for i in range(len(ids))
    ]


def occupancy_json(occ: np.ndarray, grid: BEVGrid) -> dict[str, Any]:
    """Merged binary occupancy (To, H, W) -> the result's ``occupancy`` object."""
    t = occ.shape[0]
    return {
        "times_s": [round(i * STEP_S, 6) for i in range(t)],
        "resolution_m": float(grid.res_x),
        "range_m": [[grid.x_min, grid.x_max], [grid.y_min, grid.y_max]],
        "shape": [int(s) for s in occ.shape],
        "encoding": "rle",
        "data": rle_encode(occ),
    }


def map_json(
    thing_masks: np.ndarray,
    thing_labels: np.ndarray,
    thing_scores: np.ndarray,
    thing_boxes: np.ndarray,
    stuff_masks: np.ndarray,
    grid: BEVGrid,
) -> dict[str, Any]:
    """The optional ``map`` object: one RLE mask per map class plus the kept thing elements.

    ``thing_masks`` (N, Hm, Wm) bool for the N kept thing queries with ``thing_labels`` (N,)
    into MAP_THING_CLASSES, ``thing_scores`` (N,), ``thing_boxes`` (N, 4) normalised
    (cx, cy, w, h); ``stuff_masks`` (S, Hm, Wm) bool in MAP_STUFF_CLASSES order. The mask grid
    covers the BEV extent at ``shape``.
    """
    hm, wm = stuff_masks.shape[-2:]
    masks: dict[str, list[int]] = {}
    for c, name in enumerate(MAP_THING_CLASSES):
        sel = thing_masks[thing_labels == c]
        masks[name] = rle_encode(sel.any(axis=0) if len(sel) else np.zeros((hm, wm), bool))
    for s, name in enumerate(MAP_STUFF_CLASSES):
        masks[name] = rle_encode(stuff_masks[s])
    ext = np.array([grid.x_max - grid.x_min, grid.y_max - grid.y_min])
    elements = []
    for i in range(len(thing_labels)):
        cx, cy, w, h = (float(v) for v in thing_boxes[i])
        centre = grid.denormalize(np.array([cx, cy]))
        elements.append(
            {
                "label": MAP_THING_CLASSES[int(thing_labels[i])],
                "score": _round(thing_scores[i]),
                "box": {
                    "center": _round_list(centre),
                    "size": _round_list(np.array([w, h]) * ext),
                },
            }
        )
    return {
        "classes": list(MAP_THING_CLASSES + MAP_STUFF_CLASSES),
        "shape": [int(hm), int(wm)],
        "resolution_m": float((grid.x_max - grid.x_min) / wm),
        "range_m": [[grid.x_min, grid.x_max], [grid.y_min, grid.y_max]],
        "encoding": "rle",
        "masks": masks,
        "elements": elements,
    }

"""Map metrics: per-class IoU of BEV map masks (lane divider, road boundary, crossing, drivable).

Convention (docs/METRICS.md, "Map"): for each class of ``MAP_CLASSES`` the intersections and
unions are pooled over every evaluated keyframe, ``IoU_c = sum |P_c & G_c| / sum |P_c | G_c|``
(NaN for a class that is empty in both prediction and GT everywhere). Prediction masks are the
result's ``map`` field (``include_map``), decoded from its run-length encoding; GT masks come
from the dataset on the same grid.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uniad.conventions import MAP_CLASSES, BEVGrid
from uniad.metrics.occupancy import grid_of
from uniad.wire import rle_decode


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of two bool masks of one shape; NaN when both are empty."""
    pred = np.asarray(pred, dtype=bool)
    gt = np.asarray(gt, dtype=bool)
    if pred.shape != gt.shape:
        raise ValueError(f"mask shapes differ: prediction {pred.shape}, GT {gt.shape}")
    union = int((pred | gt).sum())
    return float((pred & gt).sum() / union) if union else float("nan")


def decode_map(map_obj: dict[str, Any]) -> tuple[np.ndarray, BEVGrid]:
    """A result's ``map`` object -> masks (4, H, W) bool in ``MAP_CLASSES`` order and its grid."""
    if map_obj.get("encoding", "rle") != "rle":
        raise ValueError(f"map encoding {map_obj.get('encoding')!r} is not supported (only 'rle')")
    shape = [int(s) for s in map_obj["shape"]]
    masks = map_obj["masks"]
    missing = [c for c in MAP_CLASSES if c not in masks]
    if missing:
        raise ValueError(
            f"the result's map has no mask for {missing}; expected {list(MAP_CLASSES)}"
        )
    out = np.stack([rle_decode(masks[c], shape) for c in MAP_CLASSES])
    return out, grid_of(map_obj)


class MapAccumulator:
    """Pools per-class intersections and unions; ``compute()`` gives ``{"iou": {CLASS: float}}``."""

    def __init__(self) -> None:
        self._inter = np.zeros(len(MAP_CLASSES))
        self._union = np.zeros(len(MAP_CLASSES))
        self.num_samples = 0

    def update(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Add one keyframe: ``pred`` and ``gt`` (4, H, W) bool, ``MAP_CLASSES`` channels."""
        pred = np.asarray(pred, dtype=bool)
        gt = np.asarray(gt, dtype=bool)
        if pred.shape != gt.shape or pred.shape[0] != len(MAP_CLASSES):
            raise ValueError(
                f"map masks must both be ({len(MAP_CLASSES)}, H, W) on one grid; got prediction "
                f"{pred.shape} and GT {gt.shape} (load the GT on the prediction's grid)"
            )
        self._inter += (pred & gt).sum(axis=(1, 2))
        self._union += (pred | gt).sum(axis=(1, 2))
        self.num_samples += 1

    def compute(self) -> dict[str, Any]:
        iou = {
            c: float(i / u) if u else float("nan")
            for c, i, u in zip(MAP_CLASSES, self._inter, self._union, strict=True)
        }
        return {"iou": iou, "num_samples": self.num_samples}

"""Occupancy metrics: IoU and video panoptic quality (VPQ) over the T_o = 5 steps, near and far.

Conventions (docs/METRICS.md, "Occupancy"), following FIERY / UniAD:

- Ranges: ``near`` keeps the cells whose centre lies within ``OCC_NEAR_HALF_M`` (15 m) of the
  ego in x and y (30 x 30 m), ``far`` within ``OCC_FAR_HALF_M`` (50 m, 100 x 100 m).
- IoU: binary occupancy (any instance) pooled over every evaluated keyframe and step:
  ``sum |P & G| / sum |P | G|``.
- VPQ: per keyframe, the 5 steps form one sequence. At each step, a GT instance and a predicted
  instance match when their IoU inside the range is > 0.5 (unique by construction). A match is a
  true positive unless the GT instance was matched to a *different* predicted id earlier in the
  same sequence (an identity switch), which counts as one FP and one FN instead. Unmatched
  non-empty GT instances are FNs, unmatched non-empty predictions FPs. Over the data set,
  ``VPQ = sum TP IoU / (TP + 0.5 FP + 0.5 FN)`` (all steps and keyframes pooled).
- Keyframes whose GT occupancy is not valid for all 5 steps (scene end) are skipped.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage

from uniad.conventions import OCC_FAR_HALF_M, OCC_NEAR_HALF_M, OCC_STEPS, STEP_S, BEVGrid
from uniad.geometry import box_footprint
from uniad.map_raster import draw_polygon
from uniad.wire import rle_decode

#: Evaluation ranges: name -> half side length (metres).
OCC_RANGES: dict[str, float] = {"near": OCC_NEAR_HALF_M, "far": OCC_FAR_HALF_M}
VPQ_MATCH_IOU = 0.5


def grid_of(obj: dict[str, Any]) -> BEVGrid:
    """The BEVGrid of a result's ``occupancy`` or ``map`` object (``range_m`` + ``shape``)."""
    (x0, x1), (y0, y1) = obj["range_m"]
    h, w = (int(s) for s in obj["shape"][-2:])
    return BEVGrid(float(x0), float(x1), float(y0), float(y1), w, h)


def label_instances(occ: np.ndarray) -> np.ndarray:
    """Instance ids (T, H, W) int32 for a binary occupancy (T, H, W) without identities.

    Fallback when a result carries no per-agent occupancy: 8-connected components per step; a
    component continues the id of the previous step's component it overlaps most (each id taken
    at most once, largest overlaps first), else it gets a new id.
    """
    occ = np.asarray(occ, dtype=bool)
    out = np.zeros(occ.shape, dtype=np.int32)
    next_id = 1
    structure = np.ones((3, 3), dtype=bool)
    for t in range(occ.shape[0]):
        comp, n = ndimage.label(occ[t], structure=structure)
        if t == 0 or n == 0:
            out[t][comp > 0] = comp[comp > 0] + next_id - 1
            next_id += n
            continue
        prev = out[t - 1]
        both = (comp > 0) & (prev > 0)
        pairs, counts = np.unique(np.stack([comp[both], prev[both]]), axis=1, return_counts=True)
        assigned: dict[int, int] = {}
        used: set[int] = set()
        for k in np.argsort(-counts, kind="stable"):
            c, p = int(pairs[0, k]), int(pairs[1, k])
            if c not in assigned and p not in used:
                assigned[c] = p
                used.add(p)
        lut = np.zeros(n + 1, dtype=np.int32)
        for c in range(1, n + 1):
            if c in assigned:
                lut[c] = assigned[c]
            else:
                lut[c], next_id = next_id, next_id + 1
        out[t] = lut[comp]
    return out


def decode_occupancy(occ: dict[str, Any]) -> tuple[np.ndarray, BEVGrid]:
    """A result's ``occupancy`` object -> instance ids (T, H, W) int32 and its grid.

    With ``instances`` (a list of ``{"track_id": int, "data": RLE over shape}``) the ids are the
    track ids; otherwise the merged binary ``data`` is split by ``label_instances``.
    """
    if occ.get("encoding", "rle") != "rle":
        raise ValueError(
            f"occupancy encoding {occ.get('encoding')!r} is not supported (only 'rle')"
        )
    shape = [int(s) for s in occ["shape"]]
    grid = grid_of(occ)
    instances = occ.get("instances")
    if instances:
        ids = np.zeros(shape, dtype=np.int32)
        for inst in instances:
            ids[rle_decode(inst["data"], shape)] = int(inst["track_id"])
        return ids, grid
    return label_instances(rle_decode(occ["data"], shape)), grid


def range_mask(grid: BEVGrid, half_m: float) -> np.ndarray:
    """(H, W) bool: cells whose centre is within ``half_m`` of the ego in both x and y."""
    gx, gy = grid.cell_centers()
    return (np.abs(gx) < half_m) & (np.abs(gy) < half_m)


def vpq_counts(
    pred_ids: np.ndarray, gt_ids: np.ndarray, region: np.ndarray | None = None
) -> tuple[float, int, int, int]:
    """VPQ components ``(sum TP IoU, TP, FP, FN)`` of one sequence (T, H, W) of instance ids.

    0 is free space. ``region`` (H, W) bool restricts the evaluation (cells outside are ignored).
    """
    pred_ids = np.asarray(pred_ids)
    gt_ids = np.asarray(gt_ids)
    if pred_ids.shape != gt_ids.shape:
        raise ValueError(f"prediction {pred_ids.shape} and GT {gt_ids.shape} grids differ")
    if region is not None:
        pred_ids = np.where(region[None], pred_ids, 0)
        gt_ids = np.where(region[None], gt_ids, 0)
    iou_sum, tp, fp, fn = 0.0, 0, 0, 0
    last_match: dict[int, int] = {}
    for t in range(gt_ids.shape[0]):
        g, p = gt_ids[t].ravel(), pred_ids[t].ravel()
        g_u, g_area = np.unique(g[g > 0], return_counts=True)
        p_u, p_area = np.unique(p[p > 0], return_counts=True)
        both = (g > 0) & (p > 0)
        pairs, inter = np.unique(np.stack([g[both], p[both]]), axis=1, return_counts=True)
        ga = dict(zip(g_u.tolist(), g_area.tolist(), strict=True))
        pa = dict(zip(p_u.tolist(), p_area.tolist(), strict=True))
        matched_g: set[int] = set()
        matched_p: set[int] = set()
        for (gi, pi), n in zip(pairs.T.tolist(), inter.tolist(), strict=True):
            iou = n / (ga[gi] + pa[pi] - n)
            if iou <= VPQ_MATCH_IOU:
                continue
            matched_g.add(gi)
            matched_p.add(pi)
            if gi in last_match and last_match[gi] != pi:
                fp, fn = fp + 1, fn + 1  # identity switch
            else:
                tp, iou_sum = tp + 1, iou_sum + iou
            last_match[gi] = pi
        fn += len(set(ga) - matched_g)
        fp += len(set(pa) - matched_p)
    return iou_sum, tp, fp, fn


class OccupancyAccumulator:
    """Pools IoU and VPQ counts over keyframes for each range; ``compute()`` gives the block."""

    def __init__(self, steps: int = OCC_STEPS) -> None:
        self.steps = steps
        self._inter = {r: np.zeros(steps) for r in OCC_RANGES}
        self._union = {r: np.zeros(steps) for r in OCC_RANGES}
        self._vpq = {r: np.zeros(4) for r in OCC_RANGES}  # iou_sum, tp, fp, fn
        self.num_samples = 0

    def update(
        self,
        pred_ids: np.ndarray,
        gt_ids: np.ndarray,
        grid: BEVGrid,
        gt_valid: np.ndarray | None = None,
    ) -> bool:
        """Add one keyframe: instance ids (T, H, W) on ``grid`` (0 free); False if skipped."""
        pred_ids = np.asarray(pred_ids)
        gt_ids = np.asarray(gt_ids)
        expected = (self.steps, *grid.shape)
        if pred_ids.shape != expected or gt_ids.shape != expected:
            raise ValueError(
                f"occupancy prediction {pred_ids.shape} and GT {gt_ids.shape} must both be "
                f"{expected} (steps, H, W of the grid); load the GT on the prediction's grid"
            )
        if gt_valid is not None and not np.all(gt_valid):
            return False
        for name, half in OCC_RANGES.items():
            region = range_mask(grid, half)
            p = (pred_ids > 0) & region[None]
            g = (gt_ids > 0) & region[None]
            self._inter[name] += (p & g).sum(axis=(1, 2))
            self._union[name] += (p | g).sum(axis=(1, 2))
            self._vpq[name] += np.array(vpq_counts(pred_ids, gt_ids, region), dtype=np.float64)
        self.num_samples += 1
        return True

    def compute(self) -> dict[str, Any]:
        """``{iou_near, iou_far, vpq_near, vpq_far, iou_per_step_{near,far}, num_samples}``.

        IoU is NaN when no cell of the range is occupied in prediction or GT; VPQ when there
        is no instance at all (TP + FP + FN = 0)."""
        nan = float("nan")
        out: dict[str, Any] = {}
        for name in OCC_RANGES:
            i, u = self._inter[name], self._union[name]
            out[f"iou_{name}"] = float(i.sum() / u.sum()) if u.sum() else nan
            s, tp, fp, fn = self._vpq[name]
            den = tp + 0.5 * fp + 0.5 * fn
            out[f"vpq_{name}"] = float(s / den) if den else nan
            out[f"iou_per_step_{name}"] = [
                float(a / b) if b else nan for a, b in zip(i, u, strict=True)
            ]
        out["num_samples"] = self.num_samples
        return out


def constant_velocity_occupancy(
    boxes: np.ndarray, ids: np.ndarray, grid: BEVGrid, steps: int = OCC_STEPS
) -> np.ndarray:
    """Baseline instance occupancy (T, H, W) int32: boxes (N, 9) ``BOX_FIELDS`` moved at their
    velocity (vx, vy) for t = 0, 0.5 .. (T-1) * 0.5 s, footprints filled with ``ids`` (N,) as the
    dataset fills the GT (``uniad.map_raster.draw_polygon``)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    occ = np.zeros((steps, *grid.shape), dtype=np.int32)
    for k in range(steps):
        moved = boxes.copy()
        moved[:, 0:2] += k * STEP_S * boxes[:, 7:9]
        for box, i in zip(moved, ids, strict=True):
            draw_polygon(occ[k], box_footprint(box), grid, int(i))
    return occ

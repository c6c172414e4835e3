"""The official occupancy output from the ``occ`` graph of an official-conventions model,
torch-free (``OccHead.forward_test`` after ``OccHead.forward``, as the official code runs it).

The official occupancy head takes only the kept tracks whose label is a vehicle class
(``MotionHead.forward_test``'s ``filter_vehicle_query`` with the default ``vehicle_id_list``
0-4, 6, 7: car, truck, construction vehicle, bus, trailer, motorcycle, bicycle; not barrier,
pedestrian, traffic cone), in kept order. The ``occ`` graph takes those rows through its
``agent_mask`` (``occupancy_agent_mask``): a row the mask excludes is left out of the
pixel-agent attention as if it were absent, so every instance's logits are the official ones.
Then per instance sigmoid(logit) x the track's score, the max over instances, and ``seg_out``
= max > 0.1 (``test_seg_thresh``, ``test_with_track_score``). Without a vehicle track (the
official ``no_query``) there is no instance and ``seg_out`` is all zeros.

The grid is the official occupancy grid (``uniad.official_planning.OCC_GRID``): 200 x 200 cells
of 0.5 m over +-50 m of the LiDAR frame, (t, y, x) with t = now and 4 future steps 0.5 s apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: ``MotionHead`` ``vehicle_id_list``: the classes whose tracks get occupancy.
VEHICLE_LABELS: tuple[int, ...] = (0, 1, 2, 3, 4, 6, 7)
#: ``OccHead`` ``test_seg_thresh`` of the official config.
SEG_THRESHOLD = 0.1


@dataclass
class OfficialOccupancy:
    """The official occupancy of one frame (Q instances, T_o = 5 steps, H = W = 200).

    ``seg_out`` (1, T_o, 1, H, W) int64; ``ins_occ_logits`` (Q, T_o, H, W) float32;
    ``ins_occ_sigmoid_max`` (T_o, H, W) float32; ``ins_kept_index`` (Q,) int64: the kept
    track (index into the kept tracks, kept order) of each instance.
    """

    seg_out: np.ndarray
    ins_occ_logits: np.ndarray
    ins_occ_sigmoid_max: np.ndarray
    ins_kept_index: np.ndarray

    def trace(self) -> dict[str, np.ndarray]:
        """The ``occ/*`` keys of ``uniad trace`` (the fidelity reference's names): also the
        mean and the unbiased std of all the logits (float64; 0 without an instance)."""
        lg = self.ins_occ_logits.astype(np.float64)
        mean = float(lg.mean()) if lg.size else 0.0
        std = float(lg.std(ddof=1)) if lg.size > 1 else 0.0
        return {
            "occ/seg_out": self.seg_out,
            "occ/ins_occ_logits": self.ins_occ_logits,
            "occ/ins_occ_logits_mean": np.float32(mean),
            "occ/ins_occ_logits_std": np.float32(std),
            "occ/ins_occ_sigmoid_max": self.ins_occ_sigmoid_max,
            "occ/ins_kept_index": self.ins_kept_index,
        }


def vehicle_index(kept_labels: np.ndarray) -> np.ndarray:
    """(Q,) int64 indices of the kept tracks that get occupancy (a vehicle label), kept order."""
    labels = np.asarray(kept_labels).astype(np.int64).reshape(-1)
    return np.flatnonzero(np.isin(labels, VEHICLE_LABELS)).astype(np.int64)


def occupancy_agent_mask(kept_rows: np.ndarray, kept_labels: np.ndarray, na: int) -> np.ndarray:
    """The ``occ`` graph's ``agent_mask`` (Na,) float32: 1.0 at the graph rows of the vehicle
    tracks.

    Args:
        kept_rows: (N,) the graph row (agent row of the ``motion`` / ``occ`` inputs) of each
            kept track, kept order.
        kept_labels: (N,) the kept tracks' labels.
        na: the graphs' agent rows ``Na``.
    """
    rows = _rows(kept_rows, kept_labels, na)
    mask = np.zeros((na,), np.float32)
    mask[rows[vehicle_index(kept_labels)]] = 1.0
    return mask


def decode_official_occ(
    occ_logits: np.ndarray,
    kept_rows: np.ndarray,
    kept_labels: np.ndarray,
    kept_scores: np.ndarray,
) -> OfficialOccupancy:
    """The official occupancy from the ``occ`` graph's logits.

    Args:
        occ_logits: (Na, T_o, H, W) or (1, Na, T_o, H, W) the graph output, computed with
            ``occupancy_agent_mask(kept_rows, kept_labels, Na)`` as its ``agent_mask``.
        kept_rows: (N,) graph row of each kept track, kept order.
        kept_labels: (N,) labels of the kept tracks.
        kept_scores: (N,) scores of the kept tracks (the official ``track_scores``).
    """
    lg = np.asarray(occ_logits)
    if lg.ndim == 5:
        lg = lg[0]
    if lg.ndim != 4:
        raise ValueError(
            f"occ_logits must be (Na, T_o, H, W) or (1, Na, T_o, H, W), got {lg.shape}"
        )
    na, t, h, w = lg.shape
    rows = _rows(kept_rows, kept_labels, na)
    scores = np.asarray(kept_scores, dtype=np.float32).reshape(-1)
    if scores.shape != rows.shape:
        raise ValueError(f"kept_scores {scores.shape} and kept_rows {rows.shape} must match")
    index = vehicle_index(kept_labels)
    ins = np.ascontiguousarray(lg[rows[index]], dtype=np.float32)  # (Q, T_o, H, W)
    if len(index):
        sig = _sigmoid(ins) * scores[index][:, None, None, None]
        smax = sig.max(axis=0)
    else:
        smax = np.zeros((t, h, w), np.float32)
    seg = (smax > np.float32(SEG_THRESHOLD)).astype(np.int64)[None, :, None]  # (1, T_o, 1, H, W)
    return OfficialOccupancy(seg, ins, smax.astype(np.float32), index)


def _rows(kept_rows: np.ndarray, kept_labels: np.ndarray, na: int) -> np.ndarray:
    rows = np.asarray(kept_rows).astype(np.int64).reshape(-1)
    labels = np.asarray(kept_labels).reshape(-1)
    if rows.shape != labels.shape:
        raise ValueError(f"kept_rows {rows.shape} and kept_labels {labels.shape} must match")
    if len(rows) and (rows.min() < 0 or rows.max() >= na):
        raise ValueError(
            f"kept_rows must be graph rows in [0, {na}), got {rows.min()}..{rows.max()}"
        )
    if len(np.unique(rows)) != len(rows):
        raise ValueError("kept_rows must not repeat a graph row")
    return rows


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """float32 logistic without overflow warnings."""
    x = np.asarray(x, dtype=np.float32)
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e)).astype(np.float32)

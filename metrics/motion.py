"""Motion forecasting metrics: minADE, minFDE, miss rate and EPA on matched true positives.

Conventions (docs/METRICS.md, "Motion"):

- Classes are grouped as in the paper: every class of ``VEHICLE_CLASSES`` is a ``vehicle``,
  ``pedestrian`` is its own group; static classes (barrier, cone) are not evaluated.
- Per keyframe, predicted agents are matched one-to-one to ground-truth agents of the same group
  by the Hungarian algorithm on the BEV centre distance, pairs further apart than
  ``MATCH_THRESHOLD_M`` = 1 m excluded. A matched pair whose GT agent has no valid future step is
  ignored (neither TP, FP nor GT). Unmatched predictions are false positives (FP).
- For a true positive with K modes (K, 12, 2) and the GT future (12, 2) with validity (12,):
  ADE_k = mean displacement over the valid steps, FDE_k = displacement at the last valid step;
  minADE = min_k ADE_k and minFDE = min_k FDE_k (each minimised separately, as in UniAD).
- Miss: minFDE > ``MISS_THRESHOLD_M`` = 2 m (exactly 2 m is a hit). MR = misses / TPs.
- EPA (ViP3D): ``(N_hit - EPA_FP_WEIGHT * N_FP) / N_GT`` with N_hit the TPs that are not
  misses, N_FP the unmatched predictions, N_GT the GT agents with a valid future step and
  ``EPA_FP_WEIGHT`` = 0.5. It can be negative.
- The top-level figures are the ``vehicle`` group (the paper's main table reports vehicles);
  ``groups`` holds ``vehicle``, ``pedestrian`` and ``all`` (both groups pooled).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from uniad.conventions import MOTION_STEPS, STEP_S, VEHICLE_CLASSES

MATCH_THRESHOLD_M = 1.0
MISS_THRESHOLD_M = 2.0
EPA_FP_WEIGHT = 0.5
MOTION_GROUPS: tuple[str, ...] = ("vehicle", "pedestrian")
#: The group whose figures are the top-level motion metrics (the paper's table).
HEADLINE_GROUP = "vehicle"


def motion_group(label: str) -> str | None:
    """The evaluation group of a class name: ``vehicle``, ``pedestrian`` or None (not evaluated)."""
    if label in VEHICLE_CLASSES:
        return "vehicle"
    if label == "pedestrian":
        return "pedestrian"
    return None


def match_centers(
    pred_xy: np.ndarray,
    pred_groups: Sequence[Any],
    gt_xy: np.ndarray,
    gt_groups: Sequence[Any],
    max_dist: float = MATCH_THRESHOLD_M,
) -> list[tuple[int, int]]:
    """One-to-one matches ``(pred index, gt index)`` minimising the total centre distance.

    ``pred_xy`` (P, 2), ``gt_xy`` (G, 2); only pairs of equal group within ``max_dist`` metres
    (inclusive) can match.
    """
    pred_xy = np.asarray(pred_xy, dtype=np.float64).reshape(-1, 2)
    gt_xy = np.asarray(gt_xy, dtype=np.float64).reshape(-1, 2)
    if len(pred_xy) == 0 or len(gt_xy) == 0:
        return []
    dist = np.linalg.norm(pred_xy[:, None, :] - gt_xy[None, :, :], axis=-1)  # (P, G)
    same = (
        np.asarray(pred_groups, dtype=object)[:, None] == np.asarray(gt_groups, dtype=object)[None]
    )
    feasible = same & (dist <= max_dist)
    if not feasible.any():
        return []
    big = 1e6
    cost = np.where(feasible, dist, big)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if feasible[r, c]]


def displacement_errors(
    trajs: np.ndarray, gt: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-mode ADE (K,), FDE (K,) and per-step displacement (K, T) of ``trajs`` (K, T, 2).

    ``gt`` (T, 2) with ``valid`` (T,) bool (at least one valid step); ADE averages the valid
    steps, FDE is taken at the last valid step; invalid steps of the per-step array are NaN.
    """
    trajs = np.asarray(trajs, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if trajs.ndim != 3 or trajs.shape[1:] != gt.shape:
        raise ValueError(f"trajs {trajs.shape} must be (K, T, 2) with (T, 2) = gt {gt.shape}")
    if not valid.any():
        raise ValueError("the GT future has no valid step; skip such agents before calling")
    d = np.linalg.norm(trajs - gt[None], axis=-1)  # (K, T)
    ade = d[:, valid].mean(axis=1)
    last = int(np.flatnonzero(valid)[-1])
    fde = d[:, last]
    per_step = np.where(valid[None], d, np.nan)
    return ade, fde, per_step


class _GroupStats:
    def __init__(self, steps: int) -> None:
        self.ade: list[float] = []
        self.fde: list[float] = []
        self.per_step: list[np.ndarray] = []  # (T,) of the min-ADE mode, NaN where invalid
        self.num_fp = 0
        self.num_gt = 0
        self.steps = steps

    def merged(self, other: _GroupStats) -> _GroupStats:
        out = _GroupStats(self.steps)
        out.ade, out.fde = self.ade + other.ade, self.fde + other.fde
        out.per_step = self.per_step + other.per_step
        out.num_fp, out.num_gt = self.num_fp + other.num_fp, self.num_gt + other.num_gt
        return out

    def compute(self) -> dict[str, Any]:
        tp = len(self.ade)
        fde = np.asarray(self.fde)
        misses = int(np.sum(fde > MISS_THRESHOLD_M))
        hits = tp - misses
        nan = float("nan")
        if self.per_step:
            ps = np.stack(self.per_step)
            counts = np.sum(~np.isnan(ps), axis=0)
            sums = np.nansum(ps, axis=0)
            per_step = [float(s / c) if c else nan for s, c in zip(sums, counts, strict=True)]
        else:
            per_step = [nan] * self.steps
        return {
            "min_ade": float(np.mean(self.ade)) if tp else nan,
            "min_fde": float(np.mean(fde)) if tp else nan,
            "miss_rate": misses / tp if tp else nan,
            "epa": (hits - EPA_FP_WEIGHT * self.num_fp) / self.num_gt if self.num_gt else nan,
            "num_tp": tp,
            "num_fp": self.num_fp,
            "num_gt": self.num_gt,
            "num_hit": hits,
            "ade_per_step": per_step,
        }


class MotionAccumulator:
    """Accumulates matched forecasts over keyframes; ``compute()`` gives the motion block."""

    def __init__(self, steps: int = MOTION_STEPS) -> None:
        self.steps = steps
        self._stats = {g: _GroupStats(steps) for g in MOTION_GROUPS}

    def update(
        self,
        pred_xy: np.ndarray,
        pred_labels: Sequence[str],
        pred_trajs: Sequence[np.ndarray],
        gt_xy: np.ndarray,
        gt_labels: Sequence[str],
        gt_traj: np.ndarray,
        gt_valid: np.ndarray,
    ) -> None:
        """Add one keyframe.

        ``pred_xy`` (P, 2) current centres of the predicted agents with class names
        ``pred_labels`` (P,) and forecasts ``pred_trajs[i]`` (K_i, T, 2) (ego frame, absolute
        positions at t+0.5 .. t+T*0.5 s); ``gt_xy`` (G, 2), ``gt_labels`` (G,), ``gt_traj``
        (G, T, 2), ``gt_valid`` (G, T). Agents of classes outside the groups are dropped.
        """
        pred_xy = np.asarray(pred_xy, dtype=np.float64).reshape(-1, 2)
        gt_xy = np.asarray(gt_xy, dtype=np.float64).reshape(-1, 2)
        gt_traj = np.asarray(gt_traj, dtype=np.float64).reshape(-1, self.steps, 2)
        gt_valid = np.asarray(gt_valid, dtype=bool).reshape(-1, self.steps)
        if not (len(pred_xy) == len(pred_labels) == len(pred_trajs)):
            raise ValueError(
                f"pred_xy ({len(pred_xy)}), pred_labels ({len(pred_labels)}) and pred_trajs "
                f"({len(pred_trajs)}) must have one entry per predicted agent"
            )
        if not (len(gt_xy) == len(gt_labels) == len(gt_traj) == len(gt_valid)):
            raise ValueError(
                "gt_xy, gt_labels, gt_traj and gt_valid must have one row per GT agent"
            )
        # "" for classes outside the groups (dropped below)
        pg = [motion_group(str(label)) or "" for label in pred_labels]
        gg = [motion_group(str(label)) or "" for label in gt_labels]
        p_idx = [i for i, g in enumerate(pg) if g]
        g_idx = [j for j, g in enumerate(gg) if g]
        has_future = gt_valid.any(axis=1)
        for j in g_idx:
            if has_future[j]:
                self._stats[gg[j]].num_gt += 1
        matches = match_centers(
            pred_xy[p_idx], [pg[i] for i in p_idx], gt_xy[g_idx], [gg[j] for j in g_idx]
        )
        matched_pred: set[int] = set()
        for a, b in matches:
            i, j = p_idx[a], g_idx[b]
            matched_pred.add(i)
            if not has_future[j]:
                continue  # ignored: nothing to compare with
            trajs = np.asarray(pred_trajs[i], dtype=np.float64).reshape(-1, self.steps, 2)
            ade, fde, per_step = displacement_errors(trajs, gt_traj[j], gt_valid[j])
            st = self._stats[gg[j]]
            st.ade.append(float(ade.min()))
            st.fde.append(float(fde.min()))
            st.per_step.append(per_step[int(np.argmin(ade))])
        for i in p_idx:
            if i not in matched_pred:
                self._stats[pg[i]].num_fp += 1

    def compute(self) -> dict[str, Any]:
        """``{min_ade, min_fde, miss_rate, epa, ade_per_step, num_*}`` of the headline group plus
        ``groups`` {vehicle, pedestrian, all} with the same keys."""
        groups = {g: s.compute() for g, s in self._stats.items()}
        allg = self._stats["vehicle"].merged(self._stats["pedestrian"])
        groups["all"] = allg.compute()
        out = dict(groups[HEADLINE_GROUP])
        out["groups"] = groups
        return out


def constant_position_forecast(center_xy: np.ndarray, steps: int = MOTION_STEPS) -> np.ndarray:
    """Baseline forecast (1, T, 2): the agent stays at ``center_xy`` (2,)."""
    c = np.asarray(center_xy, dtype=np.float64).reshape(1, 1, 2)
    return np.repeat(c, steps, axis=1)


def constant_velocity_forecast(
    center_xy: np.ndarray,
    velocity_xy: np.ndarray,
    steps: int = MOTION_STEPS,
    step_s: float = STEP_S,
) -> np.ndarray:
    """Baseline forecast (1, T, 2): the agent keeps its velocity (2,) (m/s, ego frame)."""
    c = np.asarray(center_xy, dtype=np.float64).reshape(2)
    v = np.asarray(velocity_xy, dtype=np.float64).reshape(2)
    t = step_s * np.arange(1, steps + 1)
    return (c[None, :] + t[:, None] * v[None, :])[None]

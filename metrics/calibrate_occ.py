"""``uniad calibrate occ``: the occupancy threshold of each future step, picked on calibration
scenes.

The runtime merges OccFormer's per-agent logits (``occ`` graph, ``occ_logits`` (1, Na, T_o, H,
W)) into the result's occupancy: a cell of step t is occupied when some reported agent's
probability there exceeds ``runtime.occ_threshold`` (one number, or one per step, now and the
T_o - 1 future steps). The exporter writes the config's ``occ.mask_threshold`` (0.5). The
further ahead, the more a forecast spreads its probability over the places an agent may be,
so the IoU-best threshold may fall with the step (``--per-step``; by default one threshold,
the best pooled over the steps). This command replays scenes through the runtime once, keeps
each keyframe's per-agent probabilities and the GT instance occupancy (as ``uniad eval``
scores it: keyframes with all T_o steps valid) and scores every threshold of every step by the
pooled IoU inside the near range (``uniad.metrics.occupancy``, IoU-near), and prints the
constant-velocity box-extrapolation baseline of the same keyframes beside it.

Occupancy is drawn for the reported tracks: calibrate the tracks first (``uniad calibrate
tracks``). Calibrate on scenes that are not the held-out scenes the metrics are reported on
(the shipped nano: ``data/calib``, seed 5000, docs/TRAINING.md)::

    uniad calibrate occ --data data/calib --split all --write
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from uniad.conventions import BEVGrid
from uniad.metrics.calibrate import CalibrationError, Scenes, open_runtime, record, replay
from uniad.metrics.evaluate import AGENT_CLASSES, result_tracks
from uniad.metrics.occupancy import OCC_RANGES, constant_velocity_occupancy, range_mask

#: The thresholds the sweep tries.
THRESHOLDS = [round(x, 2) for x in np.arange(0.10, 0.81, 0.05)]


def collect(rt: Any, scenes: Scenes) -> list[dict[str, np.ndarray]]:
    """Per scored keyframe of ``scenes`` through the runtime ``rt``: the agents' occupancy
    probabilities (T_o, H, W) float16 (the maximum over the agents), the GT occupancy (T_o, H,
    W) bool and the box-extrapolation baseline (T_o, H, W) bool."""
    out = []
    for sample, result, trace in replay(rt, scenes):
        if not np.all(sample.occupancy_valid):
            continue  # scene end: uniad eval skips it too
        gt = np.asarray(sample.occupancy) > 0
        n = int(np.asarray(trace["occ"]["inputs"]["agent_mask"])[0].sum())
        logits = np.asarray(trace["occ"]["outputs"]["occ_logits"], np.float32)[0][:n]
        if gt.shape != logits.shape[1:]:
            raise CalibrationError(
                f"the GT occupancy {gt.shape} of {scenes.data} and the prediction "
                f"{logits.shape[1:]} of {rt.models_dir} differ in grid; calibrate on a dataroot "
                "generated for this model's BEV grid"
            )
        ids, labels, boxes = result_tracks(result)
        agents = np.array([lab in AGENT_CLASSES for lab in labels], dtype=bool)
        cv = constant_velocity_occupancy(boxes[agents], ids[agents], rt.grid) > 0
        prob = 1.0 / (1.0 + np.exp(-logits.max(axis=0, initial=-30.0)))  # (T_o, H, W)
        out.append({"prob": prob.astype(np.float16), "gt": gt, "cv": cv})
    return out


def sweep(frames: list[dict[str, np.ndarray]], grid: BEVGrid) -> dict[str, Any]:
    """Intersections and unions per (range, step, threshold), and the baseline's per (range,
    step), pooled over ``frames`` (``collect``) on ``grid``."""
    steps = frames[0]["gt"].shape[0]
    regions = {r: range_mask(grid, h) for r, h in OCC_RANGES.items()}
    inter = {r: np.zeros((steps, len(THRESHOLDS))) for r in regions}
    union = {r: np.zeros((steps, len(THRESHOLDS))) for r in regions}
    cv_iu = {r: np.zeros((steps, 2)) for r in regions}
    thr = np.array(THRESHOLDS, np.float32)[:, None, None, None]  # (K, 1, 1, 1)
    for f in frames:
        pred = f["prob"][None].astype(np.float32) > thr  # (K, T_o, H, W)
        for r, reg in regions.items():
            p, g = pred & reg, f["gt"] & reg
            inter[r] += (p & g).sum(axis=(2, 3)).T
            union[r] += (p | g).sum(axis=(2, 3)).T
            c = f["cv"] & reg
            cv_iu[r][:, 0] += (c & g).sum(axis=(1, 2))
            cv_iu[r][:, 1] += (c | g).sum(axis=(1, 2))
    return {"inter": inter, "union": union, "cv": cv_iu, "steps": steps}


def pooled(res: dict[str, Any], rng: str, per_step: list[int]) -> float:
    """IoU of a range pooled over steps with threshold index ``per_step[t]`` at step t."""
    i = sum(res["inter"][rng][t, k] for t, k in enumerate(per_step))
    u = sum(res["union"][rng][t, k] for t, k in enumerate(per_step))
    return float(i / u) if u else float("nan")


def best_thresholds(res: dict[str, Any], single: bool = True) -> list[int]:
    """Per step, the index into ``THRESHOLDS`` of the best IoU-near: one shared threshold (best
    pooled over the steps) or each step its own."""
    i, u = res["inter"]["near"], np.maximum(res["union"]["near"], 1)
    if single:
        return [int(np.argmax(i.sum(0) / u.sum(0)))] * res["steps"]
    return [int(np.argmax(i[t] / u[t])) for t in range(res["steps"])]


def run(args: argparse.Namespace) -> int:
    """``uniad calibrate occ`` (module docstring); returns the exit status."""
    from uniad.runtime.manifest import occ_thresholds, update_runtime

    scenes = Scenes.open(args.data, args.split, args.max_scenes)
    rt = open_runtime(args, overlap=False)
    frames = collect(rt, scenes)
    if not frames:
        raise CalibrationError(
            f"no keyframe of {args.data} split {args.split} has valid occupancy for all steps; "
            "replay longer scenes (or more of them: --max-scenes)"
        )
    res = sweep(frames, rt.grid)
    steps = res["steps"]
    current = occ_thresholds(rt.manifest.get("runtime", {}), rt.config, steps)
    cur_k = [int(np.argmin([abs(x - c) for x in THRESHOLDS])) for c in current]
    iou = {r: res["inter"][r] / np.maximum(res["union"][r], 1) for r in res["inter"]}
    best_k = best_thresholds(res, single=not args.per_step)
    cv = res["cv"]
    print(f"{len(frames)} keyframes of {args.data} split {args.split} (all {steps} steps valid)")
    print("step: current threshold -> IoU-near | best -> IoU-near | box extrapolation")
    for t in range(steps):
        print(
            f"  {t}: {THRESHOLDS[cur_k[t]]:.2f} -> {iou['near'][t, cur_k[t]]:.3f} | "
            f"{THRESHOLDS[best_k[t]]:.2f} -> {iou['near'][t, best_k[t]]:.3f} | "
            f"{cv['near'][t, 0] / max(cv['near'][t, 1], 1):.3f}"
        )
    for r in res["inter"]:
        base = cv[r][:, 0].sum() / max(cv[r][:, 1].sum(), 1)
        print(
            f"IoU-{r}: current {pooled(res, r, cur_k):.3f}, best {pooled(res, r, best_k):.3f}, "
            f"box extrapolation {base:.3f}"
        )
    if args.write:
        chosen = [THRESHOLDS[k] for k in best_k]
        path = update_runtime(
            rt.models_dir,
            {"occ_threshold": chosen if args.per_step else chosen[0]},
            {
                "occ_calibration": record(
                    args,
                    "occ",
                    keyframes=len(frames),
                    iou_near=pooled(res, "near", best_k),
                    iou_far=pooled(res, "far", best_k),
                )
            },
        )
        print(f"wrote the thresholds into {path}")
    return 0

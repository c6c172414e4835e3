"""``uniad calibrate map``: the map's runtime thresholds, picked on calibration scenes.

The runtime turns MapFormer's outputs into the result's map masks with numbers from the
manifest's ``runtime`` block: ``map_query_score`` (a thing query is kept when its best class
probability reaches it), ``map_mask_threshold`` (a kept thing's mask probability above which a
cell is that class), each one number or one per thing class, and ``map_stuff_threshold`` (the
same for the drivable-area stuff mask). The exporter writes 0.3 / 0.5 / 0.5. This command
replays scenes through the runtime once, keeps MapFormer's raw outputs (the ``trace``) and the
GT map masks, and scores every pair (query score, mask threshold) by the pooled IoU of
``uniad.metrics.map_iou``, as ``uniad eval`` computes it; each thing class gets its best pair,
the stuff class its best threshold.

Calibrate on scenes that are not the held-out scenes the metrics are reported on: the training
seed's ``val`` split, or scenes of a seed of their own (the shipped nano: ``data/calib``, seed
5000, docs/TRAINING.md)::

    uniad calibrate map --data data/calib --split all --write
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from uniad.conventions import MAP_CLASSES, MAP_QUERY_SCORE, MAP_THING_CLASSES
from uniad.metrics.calibrate import CalibrationError, Scenes, open_runtime, record, replay
from uniad.metrics.map_iou import MapAccumulator

#: The query scores and mask thresholds the sweep tries.
SCORES = [round(x, 2) for x in np.arange(0.10, 0.81, 0.05)]
MASKS = [round(x, 2) for x in np.arange(0.10, 0.71, 0.05)]


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def collect(rt: Any, scenes: Scenes) -> list[dict[str, np.ndarray]]:
    """Per keyframe of ``scenes`` through the runtime ``rt``: thing class probabilities (M, C),
    thing / stuff mask probabilities, GT."""
    out = []
    for sample, _, trace in replay(rt, scenes):
        mp = trace["map"]["outputs"]
        things = mp["map_thing_masks"][0]
        gt = sample.map_masks
        if gt.shape[-2:] != things.shape[-2:]:
            raise CalibrationError(
                f"the GT map {gt.shape} of {scenes.data} and the prediction {things.shape} of "
                f"{rt.models_dir} "
                "differ in grid; calibrate on a dataroot generated for this model's BEV grid"
            )
        out.append(
            {
                "cls": sigmoid(mp["map_cls_logits"][0]),
                "things": sigmoid(things),
                "stuff": sigmoid(mp["map_stuff_masks"][0]),
                "gt": gt.astype(bool),
            }
        )
    return out


def sweep(frames: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """IoU of every thing class (``MapAccumulator``, as ``uniad eval``) for every (query score,
    mask threshold), and of the stuff class for every mask threshold. A query counts for the
    class of its best probability, so each class's IoU depends on its own pair only and the
    classes are calibrated one by one."""
    nt = len(MAP_THING_CLASSES)
    acc = {(s, m): MapAccumulator() for s in SCORES for m in MASKS}
    for f in frames:
        score, label = f["cls"].max(1), f["cls"].argmax(1)
        for (s, m), a in acc.items():
            keep = score >= s
            pred = np.zeros(f["gt"].shape, bool)
            for c in range(nt):
                sel = f["things"][keep & (label == c)]
                if len(sel):
                    pred[c] = (sel > m).any(0)
            pred[nt] = f["stuff"][0] > m
            a.update(pred, f["gt"])
    ious = {k: [a.compute()["iou"][c] for c in MAP_CLASSES] for k, a in acc.items()}
    table = {k: v[:nt] for k, v in ious.items()}
    stuff = {m: ious[(SCORES[0], m)][nt] for m in MASKS}
    best = [max(table, key=lambda k, c=c: _num(table[k][c])) for c in range(nt)]
    best_stuff = max(stuff, key=lambda k: _num(stuff[k]))
    return {"table": table, "stuff": stuff, "best": best, "best_stuff": best_stuff}


def _num(x: float) -> float:
    return -1.0 if np.isnan(x) else float(x)


def _nearest(table: dict, s: float, m: float) -> tuple[float, float]:
    return min(table, key=lambda k: abs(k[0] - s) + abs(k[1] - m))


def run(args: argparse.Namespace) -> int:
    """``uniad calibrate map`` (module docstring); returns the exit status."""
    from uniad.runtime.manifest import per_thing_class, update_runtime

    scenes = Scenes.open(args.data, args.split, args.max_scenes)
    runtime = open_runtime(args, overlap=False)
    frames = collect(runtime, scenes)
    res = sweep(frames)
    names = list(MAP_THING_CLASSES)
    rt = runtime.manifest.get("runtime", {})
    cur_s = per_thing_class(
        rt.get("map_query_score", MAP_QUERY_SCORE), "map_query_score", probability=False
    )
    cur_m = per_thing_class(rt.get("map_mask_threshold", 0.5), "map_mask_threshold")
    cur_stuff = min(res["stuff"], key=lambda k: abs(k - float(rt.get("map_stuff_threshold", 0.5))))
    print(f"{len(frames)} keyframes of {args.data} split {args.split}")
    print("class: current (query score, mask threshold) -> IoU | best -> IoU")
    for c, name in enumerate(names):
        cur = _nearest(res["table"], cur_s[c], cur_m[c])
        best = res["best"][c]
        print(
            f"  {name:14s} {cur[0]:.2f}, {cur[1]:.2f} -> {res['table'][cur][c]:.3f} | "
            f"{best[0]:.2f}, {best[1]:.2f} -> {res['table'][best][c]:.3f}"
        )
    print(
        f"stuff ({MAP_CLASSES[-1]}) threshold: current {cur_stuff:.2f} -> "
        f"{res['stuff'][cur_stuff]:.3f}, best {res['best_stuff']:.2f} -> "
        f"{res['stuff'][res['best_stuff']]:.3f}"
    )
    if args.write:
        best = {n: res["best"][c] for c, n in enumerate(names)}
        path = update_runtime(
            runtime.models_dir,
            {
                "map_query_score": {n: b[0] for n, b in best.items()},
                "map_mask_threshold": {n: b[1] for n, b in best.items()},
                "map_stuff_threshold": res["best_stuff"],
            },
            {
                "map_calibration": record(
                    args,
                    "map",
                    keyframes=len(frames),
                    iou_things={n: res["table"][best[n]][c] for c, n in enumerate(names)},
                    iou_stuff=res["stuff"][res["best_stuff"]],
                )
            },
        )
        print(f"wrote the thresholds into {path}")
    return 0

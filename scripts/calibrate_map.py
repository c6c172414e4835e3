"""Pick the map's runtime thresholds on calibration scenes and write them into a manifest.

The runtime turns MapFormer's outputs into the result's map masks with numbers from the
manifest's ``runtime`` block: ``map_query_score`` (a thing query is kept when its best class
probability reaches it), ``map_mask_threshold`` (a kept thing's mask probability above which a
cell is that class), each one number or one per thing class, and ``map_stuff_threshold`` (the
same for the drivable-area stuff mask). The exporter writes 0.3 / 0.5 / 0.5. This script
replays scenes through the runtime once, keeps MapFormer's raw outputs (the ``trace``) and the
GT map masks, and scores every pair (query score, mask threshold) by the pooled IoU of
``metrics.map_iou``, as ``uniad eval`` computes it; each thing class gets its best pair, the
stuff class its best threshold.

Calibrate on scenes that are not the held-out scenes the metrics are reported on: the training
seed's ``val`` split, or scenes of a seed of their own (the shipped nano: ``data/calib``, seed
5000, docs/TRAINING.md).

    python scripts/calibrate_map.py --models models/uniad-nano --data data/calib --split all --write
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from uniad.conventions import MAP_CLASSES, MAP_THING_CLASSES  # noqa: E402
from uniad.metrics.evaluate import calibration_parser, replay  # noqa: E402
from uniad.metrics.map_iou import MapAccumulator  # noqa: E402
from uniad.runtime.manifest import MANIFEST_NAME, update_runtime  # noqa: E402
from uniad.runtime.orchestrator import Runtime, per_thing_class  # noqa: E402

SCORES = [round(x, 2) for x in np.arange(0.10, 0.81, 0.05)]
MASKS = [round(x, 2) for x in np.arange(0.10, 0.71, 0.05)]


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def collect(
    models: Path, data: Path, split: str, max_scenes: int | None, threads: int | None
) -> list[dict[str, np.ndarray]]:
    """Per keyframe: thing class probabilities (M, C), thing / stuff mask probabilities, GT."""
    rt = Runtime(models, threads=threads, overlap=False)
    out = []
    for sample, _, trace in replay(rt, data, split, max_scenes):
        mp = trace["map"]["outputs"]
        things = mp["map_thing_masks"][0]
        gt = sample.map_masks
        if gt.shape[-2:] != things.shape[-2:]:
            raise SystemExit(f"GT map {gt.shape} and prediction {things.shape} differ in grid")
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
    """IoU of every thing class (``metrics.map_iou.MapAccumulator``, as ``uniad eval``) for every
    (query score, mask threshold), and of the stuff class for every mask threshold. A query
    counts for the class of its best probability, so each class's IoU depends on its own pair
    only and the classes are calibrated one by one."""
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


def main() -> int:
    p = calibration_parser(__doc__, ROOT / "models" / "uniad-nano")
    args = p.parse_args()

    try:
        frames = collect(args.models, args.data, args.split, args.max_scenes, args.threads)
    except ValueError as e:  # a split without scenes: the message says which
        raise SystemExit(f"calibrate_map: {e}") from None
    res = sweep(frames)
    names = list(MAP_THING_CLASSES)
    rt = json.loads((args.models / MANIFEST_NAME).read_text()).get("runtime", {})
    cur_s = per_thing_class(rt.get("map_query_score", 0.3), "map_query_score", probability=False)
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
            args.models,
            {
                "map_query_score": {n: b[0] for n, b in best.items()},
                "map_mask_threshold": {n: b[1] for n, b in best.items()},
                "map_stuff_threshold": res["best_stuff"],
            },
            {
                "map_calibration": {
                    "data": str(args.data),
                    "split": args.split,
                    "keyframes": len(frames),
                    "iou_things": {n: res["table"][best[n]][c] for c, n in enumerate(names)},
                    "iou_stuff": res["stuff"][res["best_stuff"]],
                    "script": "scripts/calibrate_map.py",
                }
            },
        )
        print(f"wrote the thresholds into {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

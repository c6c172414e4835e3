"""Classify a model's output tracks on held-out frames (a diagnostic, not a metric).

    .venv/bin/python tools/probe_tracks.py --models models/uniad-nano --data data/val

Replays the first ``--frames`` keyframes of the first ``--scenes`` scenes through the runtime and
puts every output track, highest score first, in one of four bins by its BEV centre: ``tp`` (a
GT box of its class within 2 m that no higher-scored track took), ``dup`` (such a box, already
taken), ``other_class`` (only a box of another class within 2 m) or ``far`` (no GT box within 2
m). Prints the count, the median score and the range from the ego per bin: whether the false
positives that keep AMOTA at 0 are duplicates of found objects or detections of nothing
(docs/TRAINING.md).

Then, by track age (frames since the id was born): for every track born within 2 m of a GT
box, the distance to that same GT instance while it is annotated, the share within 2 m and
the median score, and how many outputs the track gave after its instance left the annotations:
whether tracks stay on their object. The ``far`` bin is also split by where its tracks were born
(near a GT box, or away from every GT box) and by their age: whether false tracks are drifted
tracks of objects or false detections that the track queries keep alive. Last, for tracks born
on a moving vehicle, by age: the GT and predicted speeds and the track's offset along the
vehicle's motion (negative: behind it): whether tracks keep up with what they track.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def probe_parser(doc: str, scenes: int | None = None) -> argparse.ArgumentParser:
    """``--models`` (default: the bundled model) and ``--data``; with ``scenes``, also
    ``--scenes`` (that default) and ``--frames`` (40 keyframes per scene)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--models", type=Path, default=None, help="export directory (default: bundled)")
    ap.add_argument("--data", type=Path, required=True, help="nuScenes-format dataroot")
    if scenes is not None:
        ap.add_argument("--scenes", type=int, default=scenes, help="first N scenes")
        ap.add_argument("--frames", type=int, default=40, help="keyframes per scene")
    return ap


def open_replay(args: argparse.Namespace) -> tuple[Any, Any]:
    """(dataset over every scene of ``args.data``, a one-thread Runtime of ``args.models``)."""
    from uniad.dataset import NuScenesDataset
    from uniad.runtime.orchestrator import Runtime

    return NuScenesDataset(args.data, split="all"), Runtime(args.models, threads=1)


MATCH_M = 2.0
#: a GT box faster than this (m/s) is moving
MOVING_MPS = 1.0
VEHICLES = ("car", "truck", "bus")


def _by_age(
    table: dict[int, list],
    cols: int,
    describe: Callable[[np.ndarray, int], str],
    empty: Callable[[int], str] = lambda a: "",
) -> None:
    """One line per age bin of ``table`` (the last bin holds every older track)."""
    last = max(table)
    for age in range(last + 1):
        rows = np.asarray(table[age]).reshape(-1, cols)
        label = f"{age:>3d}" if age < last else f">={last}"
        if not len(rows):
            print(f"  age {label}: n=0{empty(age)}")
        else:
            print(f"  age {label}: n={len(rows):5d}  {describe(rows, age)}")


def main(argv: list[str] | None = None) -> int:
    args = probe_parser(__doc__, scenes=6).parse_args(argv)

    from uniad.conventions import CLASSES
    from uniad.frame import sample_calibration, sample_frame

    ds, rt = open_replay(args)
    bins: dict[str, list[tuple[float, float, float, float, float]]] = {
        k: [] for k in ("tp", "dup", "other_class", "far")
    }  # (score, range from the ego, distance to the nearest GT box, age, born near a GT box)
    frames = 0
    ages = 10  # the last age bin holds every older track
    follow: dict[int, list[tuple[float, float]]] = {a: [] for a in range(ages + 1)}
    # tracks of moving vehicles: (GT speed, predicted speed, offset along the GT motion) by age
    moving: dict[int, list[tuple[float, float, float]]] = {a: [] for a in range(ages + 1)}
    orphaned = np.zeros(ages + 1, dtype=np.int64)
    for scene in ds.scene_names()[: args.scenes]:
        state = None
        owner: dict[int, tuple[int | None, int]] = {}  # track id -> (GT instance, birth frame)
        for fi, tok in enumerate(ds.scene_samples(scene)[: args.frames]):
            s = ds.load(tok)
            if state is None:
                state = rt.new_state(sample_calibration(s))
            state, res = rt.step(state, sample_frame(s))
            frames += 1
            gt = s.gt_boxes[:, :2]
            gt_cls = np.array([CLASSES[int(c)] for c in s.gt_labels])
            inst = [int(i) for i in s.gt_instance_ids]
            for t in res["tracks"]:
                c = np.asarray(t["center"][:2])
                if t["id"] not in owner:
                    d = np.linalg.norm(gt - c, axis=1) if len(gt) else np.full(1, np.inf)
                    j = int(np.argmin(d))
                    owner[t["id"]] = (inst[j] if d[j] < MATCH_M else None, fi)
                o, born = owner[t["id"]]
                if o is None:
                    continue
                age = min(fi - born, ages)
                if o in inst:
                    j = inst.index(o)
                    err = float(np.linalg.norm(gt[j] - c))
                    follow[age].append((err, float(t["score"])))
                    v = s.gt_boxes[j, 7:9]
                    speed = float(np.linalg.norm(v))
                    if speed > MOVING_MPS and gt_cls[j] in VEHICLES:
                        pred = float(np.linalg.norm(np.asarray(t["velocity"][:2])))
                        moving[age].append((speed, pred, float((c - gt[j]) @ v / speed)))
                else:
                    orphaned[age] += 1
            taken: set[int] = set()
            for t in sorted(res["tracks"], key=lambda t: -t["score"]):
                c = np.asarray(t["center"][:2])
                d = np.linalg.norm(gt - c, axis=1) if len(gt) else np.full(1, np.inf)
                same = (gt_cls == t["label"]) if len(gt) else np.zeros(1, bool)
                ds_same = np.where(same, d, np.inf)
                j = int(np.argmin(ds_same))
                if ds_same[j] < MATCH_M:
                    kind = "dup" if j in taken else "tp"
                    taken.add(j)
                else:
                    kind = "other_class" if d.min() < MATCH_M else "far"
                o, born = owner[t["id"]]
                bins[kind].append(
                    (t["score"], float(np.linalg.norm(c)), float(d.min()), fi - born, o is not None)
                )
    print(f"{frames} keyframes of {min(args.scenes, len(ds.scene_names()))} scenes of {args.data}")
    for kind, rows in bins.items():
        if not rows:
            print(f"{kind:12s} n=0")
            continue
        a = np.asarray(rows)
        rng = a[:, 1]
        print(
            f"{kind:12s} n={len(a):5d}  score median {np.median(a[:, 0]):.3f}  range from the "
            f"ego <20 m {np.mean(rng < 20):.2f}, 20-35 m {np.mean((rng >= 20) & (rng < 35)):.2f}, "
            f">35 m {np.mean(rng >= 35):.2f}"
            + (f"  nearest GT median {np.median(a[:, 2]):.1f} m" if kind == "far" else "")
        )
    far = np.asarray(bins["far"]).reshape(-1, 5)
    if len(far):
        age, near = far[:, 3], far[:, 4] > 0
        print(
            f"far, by the track's birth: born within {MATCH_M:g} m of a GT box {near.mean():.2f}; "
            f"born away from every GT box {(~near).mean():.2f} (at age 0 {(~near & (age == 0)).mean():.2f}, "
            f"1-4 {(~near & (age >= 1) & (age <= 4)).mean():.2f}, >=5 {(~near & (age >= 5)).mean():.2f})"
        )
    print("tracks born within 2 m of a GT box, by age (frames since birth):")
    _by_age(
        follow,
        2,
        lambda r, a: (
            f"distance to its instance median {np.median(r[:, 0]):.2f} m, within 2 m "
            f"{np.mean(r[:, 0] < MATCH_M):.2f}, score median {np.median(r[:, 1]):.2f}; after the "
            f"instance left {orphaned[a]}"
        ),
        lambda a: f", after the instance left {orphaned[a]}",
    )
    print(f"tracks of moving vehicles (GT speed > {MOVING_MPS:g} m/s) born on them, by age:")
    _by_age(
        moving,
        3,
        lambda r, a: (
            f"GT speed median {np.median(r[:, 0]):.2f} m/s, predicted "
            f"{np.median(r[:, 1]):.2f} m/s; offset along the motion median {np.median(r[:, 2]):+.2f} m"
        ),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

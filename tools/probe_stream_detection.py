"""Do the detection queries still find objects in a stream? (a diagnostic, not a metric)

    .venv/bin/python tools/probe_stream_detection.py --models models/uniad-nano --data data/val

Replays the first ``--frames`` keyframes of the first ``--scenes`` scenes through the runtime three
ways: ``stream`` (as served: track slots and the BEV history carry over), ``no_slots`` (the BEV
history carries over, the track slots are emptied before every frame) and ``fresh`` (a new
stream every frame). For every GT box of the tracking classes within the devkit's class range
it asks whether a detection-query candidate of its class scoring >= ``TRACK_NEW_SCORE`` (one
that may be born as a track) lies within 2 m, and whether a reported track does. Prints the two
shares per class and mode.

The question it answers (docs/TRAINING.md): a model trained the MOTR way turns every
matched detection into a training track, so its detection queries rarely meet an object after
a clip's first frame; in a stream, where only detections that reach ``TRACK_NEW_SCORE`` are
born, they must still find the rest. ``stream`` well below ``no_slots`` means the live track
slots silence the detection queries.
"""

from __future__ import annotations

import argparse
import sys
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
#: The devkit's tracking class ranges (``tracking_nips_2019``), metres from the ego.
CLASS_RANGE_M = {"car": 50.0, "truck": 50.0, "bus": 50.0, "bicycle": 40.0, "pedestrian": 40.0}
MODES = ("stream", "no_slots", "fresh")
SLOT_FIELDS = (
    "track_query",
    "track_ref",
    "track_mask",
    "track_ids",
    "track_scores",
    "track_labels",
    "track_boxes",
    "track_missed_s",
    "memory",
    "memory_mask",
)


def _covered(gt: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(G,) bool: a point lies within MATCH_M of each GT centre."""
    if not len(points) or not len(gt):
        return np.zeros(len(gt), bool)
    return (np.linalg.norm(gt[:, None] - points[None], axis=2) < MATCH_M).any(1)


def main(argv: list[str] | None = None) -> int:
    args = probe_parser(__doc__, scenes=6).parse_args(argv)

    from uniad.conventions import CLASSES, TRACK_NEW_SCORE, decode_boxes
    from uniad.frame import sample_calibration, sample_frame
    from uniad.runtime.tracker import sigmoid

    ds, rt = open_replay(args)
    nd = rt.sym["Nd"]
    scenes = ds.scene_names()[: args.scenes]
    # counts[mode][class] = [GT boxes, covered by a detection candidate, covered by a track]
    counts = {m: {c: np.zeros(3, np.int64) for c in CLASS_RANGE_M} for m in MODES}
    for mode in MODES:
        for scene in scenes:
            state = None
            for tok in ds.scene_samples(scene)[: args.frames]:
                s = ds.load(tok)
                if state is None or mode == "fresh":
                    state = rt.new_state(sample_calibration(s))
                elif mode == "no_slots":
                    empty = rt.new_state(sample_calibration(s))
                    for f in SLOT_FIELDS:
                        setattr(state, f, getattr(empty, f).copy())
                trace: dict = {}
                state, res = rt.step(state, sample_frame(s), trace=trace)
                out = trace["track"]["outputs"]
                # the scores the lifecycle reads (with the manifest's calibrated offsets)
                probs = sigmoid((out["cls_logits"][0] + rt.settings.track_logit_offset)[:nd])
                score, label = probs.max(1), probs.argmax(1)
                det_xy = decode_boxes(out["box_code"][0][:nd])[:, :2]
                gt_xy = s.gt_boxes[:, :2]
                gt_cls = np.array([CLASSES[int(c)] for c in s.gt_labels])
                for c, r in CLASS_RANGE_M.items():
                    g = gt_xy[(gt_cls == c) & (np.linalg.norm(gt_xy, axis=1) <= r)]
                    ci = CLASSES.index(c)
                    det = det_xy[(score >= TRACK_NEW_SCORE) & (label == ci)]
                    trk = np.array([t["center"][:2] for t in res["tracks"] if t["label"] == c])
                    counts[mode][c] += [
                        len(g),
                        _covered(g, det).sum(),
                        _covered(g, trk.reshape(-1, 2)).sum(),
                    ]
    print(
        f"{len(scenes)} scenes x {args.frames} keyframes of {args.data}; share of GT boxes with a "
        f"detection candidate >= {TRACK_NEW_SCORE} / a reported track of their class within "
        f"{MATCH_M:g} m"
    )
    for mode in MODES:
        parts = []
        for c, (n, det, trk) in counts[mode].items():
            if n:
                parts.append(f"{c} {det / n:.2f} / {trk / n:.2f} (n={n})")
        print(f"{mode:9s} " + "  ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Probe a model's detector on held-out frames through the runtime (a diagnostic, not a metric).

    .venv/bin/python tools/probe_detector.py --models models/uniad-nano --data data/val

For the first ``--frames`` keyframes of the first scene: per GT box, the distance to the nearest
detection query's box centre and that query's score, by distance from the ego (the figures of
docs/TRAINING.md); over the first ``--auc-frames`` keyframes of the first two scenes: the AUC of
the detection scores between queries within 1 m of a GT box and queries farther than 3 m.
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


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    vals = np.concatenate([pos, neg])
    ranks = np.empty(len(vals))
    ranks[np.argsort(vals, kind="stable")] = np.arange(len(vals))
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) - 1) / 2) / (len(pos) * len(neg)))


def main(argv: list[str] | None = None) -> int:
    ap = probe_parser(__doc__)
    ap.add_argument("--frames", type=int, default=20, help="keyframes of the first scene")
    ap.add_argument("--auc-frames", type=int, default=10, help="keyframes per scene for the AUC")
    args = ap.parse_args(argv)

    from uniad.frame import sample_calibration, sample_frame

    ds, rt = open_replay(args)
    nd = rt.sym["Nd"]
    rows, near, far = [], [], []
    for si, scene in enumerate(ds.scene_names()[:2]):
        state = None
        n = args.frames if si == 0 else args.auc_frames
        for fi, tok in enumerate(ds.scene_samples(scene)[:n]):
            s = ds.load(tok)
            if state is None:
                state = rt.new_state(sample_calibration(s))
            trace: dict = {}
            state, _ = rt.step(state, sample_frame(s), trace=trace)
            out = trace["track"]["outputs"]
            logits = (out["cls_logits"][0] + rt.settings.track_logit_offset)[
                :nd
            ]  # as the lifecycle
            score = (1.0 / (1.0 + np.exp(-logits))).max(-1)
            xy = out["box_code"][0, :nd, :2]
            gt = s.gt_boxes[:, :2]
            if len(gt) == 0:
                continue
            d = np.linalg.norm(xy[:, None] - gt[None], axis=-1)  # (Nd, G)
            if si == 0:
                for g in range(len(gt)):
                    rows.append((np.linalg.norm(gt[g]), d[:, g].min(), score[d[:, g].argmin()]))
            if fi < args.auc_frames:
                dq = d.min(1)
                near += list(score[dq < 1.0])
                far += list(score[dq > 3.0])
    a = np.array(rows)
    for lo, hi in ((0, 10), (10, 20), (20, 35), (35, 60)):
        m = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if m.any():
            print(
                f"GT {lo}-{hi} m: n={int(m.sum())}, nearest query median {np.median(a[m, 1]):.2f} m, "
                f"within 2 m {np.mean(a[m, 1] < 2):.2f}, its score median {np.median(a[m, 2]):.3f}"
            )
    near_a, far_a = np.array(near), np.array(far)
    print(
        f"scores: within 1 m of a GT n={len(near_a)} mean {near_a.mean():.3f}; "
        f"farther than 3 m n={len(far_a)} mean {far_a.mean():.3f}; AUC {_auc(near_a, far_a):.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

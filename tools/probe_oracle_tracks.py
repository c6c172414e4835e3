"""What would AMOTA be if the reported tracks were placed, labelled or scored right? (a diagnostic)

    .venv/bin/python tools/probe_oracle_tracks.py --data data/val \
        --submission out/eval/tracking_submission.json

Scores a ``uniad eval`` tracking submission with the devkit, as ``uniad eval`` does, as it is
and after oracle edits that use the GT: ``place`` (a track within ``--snap`` m of a GT box of
its class moves onto the nearest such box: perfect localisation of what is roughly found),
``label`` (a track within 2 m of a GT box of another tracking class takes that class),
``score`` (a track within 2 m of a GT box of its class scores 1, every other one 0.36: a perfect
ranking; the ids stay, so identity switches stay) and ``place+score``. What no edit reaches is
what the reported tracks do not cover: objects without a track near them.
"""

from __future__ import annotations

import copy
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

MATCH_M = 2.0
EDITS = {
    "as submitted": {},
    "place": {"place": True},
    "label": {"label": True},
    "score": {"score": True},
    "place+score": {"place": True, "score": True},
}


def gt_centres(data: Path) -> tuple[dict[str, list[tuple[str, np.ndarray]]], list[str]]:
    """Per sample token, the (tracking class, global xy) of its GT boxes; the scene names."""
    from uniad.conventions import CLASSES
    from uniad.dataset import NuScenesDataset
    from uniad.metrics.tracking import TRACKING_NAMES

    ds = NuScenesDataset(data, split="all")
    out: dict[str, list[tuple[str, np.ndarray]]] = {}
    for scene in ds.scene_names():
        for tok in ds.scene_samples(scene):
            s = ds.load_annotations(tok)
            boxes = np.asarray(s.gt_boxes, np.float64).reshape(-1, 9)
            xyz1 = np.column_stack([boxes[:, :3], np.ones(len(boxes))])
            world = (np.asarray(s.ego2global) @ xyz1.T).T[:, :2]
            names = [CLASSES[int(c)] for c in s.gt_labels]
            out[tok] = [(n, w) for n, w in zip(names, world, strict=True) if n in TRACKING_NAMES]
    return out, ds.scene_names()


def edit(
    submission: dict[str, Any],
    gt: dict[str, list[tuple[str, np.ndarray]]],
    place: bool = False,
    label: bool = False,
    score: bool = False,
    snap_m: float = 4.0,
) -> dict[str, Any]:
    """A copy of ``submission`` with the oracle edits applied (module docstring)."""
    out = copy.deepcopy(submission)
    for tok, boxes in out["results"].items():
        g = gt.get(tok, [])
        for b in boxes:
            xy = np.asarray(b["translation"][:2], np.float64)
            if label and g:
                d, name = min((float(np.linalg.norm(w - xy)), n) for n, w in g)
                if d < MATCH_M:
                    b["tracking_name"] = name
            same = [w for n, w in g if n == b["tracking_name"]]
            dist = [float(np.linalg.norm(w - xy)) for w in same]
            near = int(np.argmin(dist)) if dist else -1
            if place and near >= 0 and dist[near] < snap_m:
                b["translation"][:2] = [float(v) for v in same[near]]
                dist[near] = 0.0  # placed: a match for ``score``
            if score:
                b["tracking_score"] = 1.0 if near >= 0 and dist[near] < MATCH_M else 0.36
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    from uniad.metrics.tracking import evaluate_tracking

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the dataroot the submission is of")
    ap.add_argument("--submission", type=Path, required=True, help="tracking_submission.json")
    ap.add_argument("--snap", type=float, default=4.0, help="metres within which 'place' snaps")
    args = ap.parse_args(argv)
    submission = json.loads(args.submission.read_text())
    gt, scenes = gt_centres(args.data)
    missing = set(submission.get("results", {})) - set(gt)
    if missing:
        raise SystemExit(
            f"{len(missing)} sample tokens of {args.submission} are not in {args.data}"
        )
    with tempfile.TemporaryDirectory() as tmp:
        for name, kw in EDITS.items():
            path = Path(tmp) / f"{name}.json"
            path.write_text(json.dumps(edit(submission, gt, snap_m=args.snap, **kw)))
            m = evaluate_tracking(args.data, path, scenes, Path(tmp) / name)
            per = ", ".join(f"{c} {v['amota']:.3f}" for c, v in m["per_class"].items())
            print(f"{name:>13s}: AMOTA {m['amota']:.4f}, recall {m['recall']:.3f} ({per})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""tools/probe_oracle_tracks.py: the oracle edits of a tracking submission."""

from __future__ import annotations

import numpy as np


def _box(x: float, name: str, score: float) -> dict:
    return {"translation": [x, 0.0, 1.0], "tracking_name": name, "tracking_score": score}


def test_edits_place_label_and_score_only_what_lies_near_a_gt_box(load_tool) -> None:
    po = load_tool("probe_oracle_tracks")
    gt = {"s": [("car", np.array([10.0, 0.0])), ("pedestrian", np.array([30.0, 0.0]))]}
    sub = {
        "results": {"s": [_box(13.0, "car", 0.5), _box(31.0, "car", 0.6), _box(60.0, "car", 0.7)]}
    }
    placed = po.edit(sub, gt, place=True)["results"]["s"]
    assert [b["translation"][0] for b in placed] == [10.0, 31.0, 60.0]  # 3 m off: snapped
    assert sub["results"]["s"][0]["translation"][0] == 13.0  # the input is left alone
    labelled = po.edit(sub, gt, label=True)["results"]["s"]
    assert [b["tracking_name"] for b in labelled] == ["car", "pedestrian", "car"]
    scored = po.edit(sub, gt, place=True, score=True)["results"]["s"]
    assert [b["tracking_score"] for b in scored] == [1.0, 0.36, 0.36]
    assert [b["tracking_score"] for b in po.edit(sub, gt, score=True)["results"]["s"]] == [
        0.36,  # 3 m from its car: not a match unless placed first
        0.36,
        0.36,
    ]

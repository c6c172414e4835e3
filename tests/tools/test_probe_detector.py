"""tools/probe_detector.py: the nearest detection query per GT box, and the AUC of the scores."""

from __future__ import annotations

import numpy as np


def test_auc_ranks_positives_above_negatives(load_tool) -> None:
    pd = load_tool("probe_detector")
    assert pd._auc(np.array([0.9, 0.8]), np.array([0.1, 0.2])) == 1.0
    assert pd._auc(np.array([0.1]), np.array([0.9])) == 0.0
    assert pd._auc(np.array([0.2, 0.8]), np.array([0.5])) == 0.5


def test_replays_and_reports_by_range(load_tool, small_world, capsys) -> None:
    pd = load_tool("probe_detector")
    assert pd.main(["--data", str(small_world), "--frames", "2", "--auc-frames", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(ln.startswith("GT ") for ln in lines[:-1])
    assert lines[-1].startswith("scores: within 1 m of a GT") and "AUC" in lines[-1]

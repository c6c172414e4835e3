"""tools/probe_stream_detection.py: GT boxes covered within 2 m, three replay modes."""

from __future__ import annotations

import numpy as np


def test_covered_counts_gt_boxes_with_a_point_within_2_m(load_tool) -> None:
    psd = load_tool("probe_stream_detection")
    gt = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 30.0]])
    pts = np.array([[1.5, 1.0], [10.0, 2.5]])  # 1.8 m from the first, 2.5 m from the second
    assert psd._covered(gt, pts).tolist() == [True, False, False]
    assert psd._covered(gt, np.zeros((0, 2))).tolist() == [False, False, False]


def test_replays_the_three_modes(load_tool, small_world, capsys) -> None:
    psd = load_tool("probe_stream_detection")
    assert psd.main(["--data", str(small_world), "--scenes", "1", "--frames", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("1 scenes x 2 keyframes")
    assert [ln.split()[0] for ln in lines[1:]] == list(psd.MODES)
    # every mode reports a share in [0, 1] for the classes the small world has
    for ln in lines[1:]:
        shares = [float(x) for x in ln.replace("/", " ").split() if x.replace(".", "").isdigit()]
        assert shares and all(0.0 <= v <= 1.0 for v in shares)

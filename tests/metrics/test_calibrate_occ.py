"""``uniad calibrate occ``: the IoU-near-best occupancy threshold, shared or per step; the
command replays a scene and writes the pick with the command's record."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from uniad.cli import main
from uniad.conventions import BEVGrid
from uniad.metrics.calibrate_occ import THRESHOLDS, best_thresholds, pooled, sweep

#: one scene of the small world, on the cpu provider (it starts fastest)
CPU = ["--split", "all", "--max-scenes", "1", "--threads", "1", "--provider", "cpu"]


def test_sweep_picks_the_threshold_each_step_needs() -> None:
    grid = BEVGrid(x_min=-20.0, x_max=20.0, y_min=-20.0, y_max=20.0, nx=10, ny=10)  # 4 m cells
    gt = np.zeros((2, 10, 10), bool)
    prob = np.zeros((2, 10, 10), np.float32)
    gt[0, 4, 4] = True
    prob[0, 4, 4] = 0.9  # now: sure of the object ...
    prob[0, 4, 5] = 0.6  # ... with a spill that only a threshold >= 0.6 removes
    gt[1, 4, 6] = True
    prob[1, 4, 6] = 0.3  # a step ahead: unsure, found only below 0.3
    cv = np.zeros_like(gt)
    cv[:, 4, 4] = True  # the baseline stands still: right now, wrong a step ahead
    gt[1, 0, 0] = prob[1, 0, 0] = True  # outside the near range (corner cell centre 18 m)
    res = sweep([{"prob": prob.astype(np.float16), "gt": gt, "cv": cv}], grid)
    per_step = best_thresholds(res, single=False)
    assert THRESHOLDS[per_step[0]] >= 0.6 and THRESHOLDS[per_step[1]] < 0.3
    assert pooled(res, "near", per_step) == 1.0
    shared = best_thresholds(res, single=True)
    assert shared[0] == shared[1] and pooled(res, "near", shared) < 1.0
    np.testing.assert_array_equal(res["cv"]["near"], [[1, 1], [0, 2]])  # (inter, union) per step
    assert res["union"]["far"][1].min() >= 2  # the corner cell counts in the far range only


def test_the_command_writes_a_threshold_per_step_and_its_record(
    nano_export, small_world, tmp_path: Path, capsys
) -> None:
    from uniad.runtime.orchestrator import Runtime

    models = tmp_path / "model"
    shutil.copytree(nano_export[0], models)
    argv = ["calibrate", "occ", "--models", str(models), "--data", str(small_world), "--write"]
    assert main([*argv, *CPU, "--per-step"]) == 0
    out = capsys.readouterr().out
    man = json.loads((models / "manifest.json").read_text())
    steps = int(man["config"]["occ"]["steps"])
    assert f"(all {steps} steps valid)" in out and "wrote the thresholds into" in out
    rt = man["runtime"]
    assert len(rt["occ_threshold"]) == steps and set(rt["occ_threshold"]) <= set(THRESHOLDS)
    rec = rt["occ_calibration"]
    assert rec["command"] == "uniad calibrate occ" and rec["split"] == "all"
    assert 0 < rec["keyframes"] < 16  # the scene's last keyframes lack a full future
    assert 0.0 <= rec["iou_near"] <= 1.0
    fresh = Runtime(models, threads=1, provider="cpu")  # the runtime reads the written thresholds
    expect = np.log(np.array(rt["occ_threshold"]) / (1 - np.array(rt["occ_threshold"])))
    np.testing.assert_allclose(fresh.settings.occ_logit_threshold.ravel(), expect, atol=1e-5)

"""``uniad calibrate map``: every thing class gets its own best (query score, mask threshold);
the command replays a scene and writes the pick with the command's record."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from uniad.cli import main
from uniad.conventions import MAP_THING_CLASSES
from uniad.metrics.calibrate_map import MASKS, SCORES, sweep

#: one scene of the small world, on the cpu provider (it starts fastest)
CPU = ["--split", "all", "--max-scenes", "1", "--threads", "1", "--provider", "cpu"]


def test_sweep_picks_a_pair_per_class_and_a_stuff_threshold() -> None:
    h = w = 8
    gt = np.zeros((4, h, w), bool)
    gt[0, 2] = True  # a lane row
    gt[1, 5] = True  # a boundary row
    gt[3, :4] = True  # drivable: the upper half
    things = np.zeros((3, h, w), np.float32)
    things[0, 2] = 0.3  # the lane query is unsure: only a mask threshold below 0.3 finds it
    things[1, 5] = 0.9  # the boundary query is sure ...
    things[1, 6] = 0.6  # ... with a spill that only a threshold >= 0.6 removes
    cls = np.array([[0.7, 0.0, 0.0], [0.0, 0.7, 0.0], [0.0, 0.0, 0.05]], np.float32)
    stuff = np.zeros((1, h, w), np.float32)
    stuff[0, :4] = 0.8
    stuff[0, 4] = 0.35
    res = sweep([{"cls": cls, "things": things, "stuff": stuff, "gt": gt}])
    lane, boundary, crossing = res["best"]
    assert lane[1] < 0.3 and lane[0] <= 0.7
    assert boundary[1] >= 0.6 and boundary[0] <= 0.7
    assert res["table"][lane][0] == 1.0 and res["table"][boundary][1] == 1.0
    # one shared pair could not have both: the lane needs < 0.3, the boundary >= 0.6
    assert max(min(v[0], v[1]) for v in res["table"].values()) < 1.0
    assert crossing in res["table"]  # no GT, no prediction at any pair: NaN, still a pair
    assert 0.35 <= res["best_stuff"] < 0.8 and res["stuff"][res["best_stuff"]] == 1.0


def test_the_command_writes_the_pick_and_its_record(
    nano_export, small_world, tmp_path: Path, capsys
) -> None:
    from uniad.runtime.orchestrator import Runtime

    models = tmp_path / "model"
    shutil.copytree(nano_export[0], models)
    argv = ["calibrate", "map", "--models", str(models), "--data", str(small_world)]
    assert main([*argv, *CPU, "--write"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("16 keyframes of") and "wrote the thresholds into" in out
    rt = json.loads((models / "manifest.json").read_text())["runtime"]
    assert set(rt["map_query_score"]) == set(rt["map_mask_threshold"]) == set(MAP_THING_CLASSES)
    assert set(rt["map_query_score"].values()) <= set(SCORES)
    assert set(rt["map_mask_threshold"].values()) <= set(MASKS)
    assert rt["map_stuff_threshold"] in MASKS
    rec = rt["map_calibration"]
    assert rec["command"] == "uniad calibrate map" and rec["keyframes"] == 16
    assert rec["data"] == str(small_world) and rec["split"] == "all"
    assert set(rec["iou_things"]) == set(MAP_THING_CLASSES) and 0.0 <= rec["iou_stuff"] <= 1.0
    Runtime(models, threads=1, provider="cpu")  # the runtime reads the written block


def test_a_split_without_scenes_or_a_missing_dataroot_is_a_message(
    nano_export, small_world, tmp_path: Path, capsys
) -> None:
    root = tmp_path / "data"  # the small world with a split that names no scene
    root.mkdir()
    for entry in small_world.iterdir():
        if entry.name != "splits.json":
            (root / entry.name).symlink_to(entry)
    splits = json.loads((small_world / "splits.json").read_text())
    (root / "splits.json").write_text(json.dumps({**splits, "calib": []}))
    before = (nano_export[0] / "manifest.json").read_text()
    argv = ["calibrate", "map", "--models", str(nano_export[0]), "--write", "--data"]
    assert main([*argv, str(root), "--split", "calib"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("uniad calibrate map: split 'calib' of") and "has no scenes" in err
    assert "Traceback" not in err
    assert main([*argv, str(tmp_path / "none")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert (nano_export[0] / "manifest.json").read_text() == before

"""scripts/calibrate_tracks.py: per-class logit offsets of the track scores, written only when better."""

from __future__ import annotations

import json
import math
import shutil
import sys
from pathlib import Path

import pytest


def test_pick_takes_each_class_its_best_offset(load_script) -> None:
    ct = load_script("calibrate_tracks")
    table = {
        -0.3: {"car": 0.20, "truck": 0.10, "bus": 0.0, "pedestrian": 0.05},
        0.0: {"car": 0.15, "truck": 0.10, "bus": 0.0, "pedestrian": 0.01},
        0.3: {"car": 0.10, "truck": 0.02, "bus": 0.0, "pedestrian": math.nan},
    }
    current = {"car": 0.0, "truck": 0.0, "bus": 0.3, "pedestrian": 0.0}
    got = ct.pick(table, ["car", "truck", "bus", "pedestrian"], current)
    # car's best; truck: a tie, the current offset wins; bus scores nothing: it keeps its own
    assert got == {"car": -0.3, "truck": 0.0, "bus": 0.3, "pedestrian": -0.3}


def test_current_offsets_read_the_manifest_value(load_script) -> None:
    ct = load_script("calibrate_tracks")
    cur = ct.current_offsets({"track_logit_offset": {"detection": {"car": -0.25}, "track": 0.1}})
    assert cur["detection"]["car"] == pytest.approx(-0.25) and cur["detection"]["truck"] == 0.0
    assert all(v == pytest.approx(0.1) for v in cur["track"].values())
    assert set(cur["detection"]) == set(cur["track"])


def test_the_tracks_only_backend_reports_the_served_tracks(
    load_script, nano_export, small_world
) -> None:
    from tests.fixtures.models import scene_frames
    from uniad.runtime.orchestrator import Runtime

    ct = load_script("calibrate_tracks")
    frames, calib = scene_frames(small_world, 4)
    full, fast = Runtime(nano_export[0], threads=1), Runtime(nano_export[0], threads=1)
    fast.backend = ct.TracksOnly(fast.backend, fast.specs)
    calls = []
    inner_run = fast.backend.inner.run
    fast.backend.inner.run = lambda g, x: calls.append(g) or inner_run(g, x)
    s_full, s_fast = full.new_state(calib), fast.new_state(calib)
    reported = 0
    for f in frames:
        s_full, r_full = full.step(s_full, f)
        s_fast, r_fast = fast.step(s_fast, f)
        assert r_fast["tracks"] == r_full["tracks"]
        reported += len(r_full["tracks"])
    assert reported > 0  # the comparison had tracks to compare
    assert set(calls) == set(ct.TRACK_GRAPHS)  # motion, occupancy, map, planner never ran


def test_the_script_replays_each_offset_and_writes_only_a_better_pick(
    load_script, nano_export, small_world, tmp_path: Path, monkeypatch, capsys
) -> None:
    models = tmp_path / "model"
    shutil.copytree(nano_export[0], models)
    before = (models / "manifest.json").read_text()
    ct = load_script("calibrate_tracks")
    argv = ["calibrate_tracks", "--models", str(models), "--data", str(small_world)]
    argv += ["--split", "all", "--max-scenes", "1", "--threads", "1"]
    argv += ["--offsets", "0,-40", "--track-offsets", "0", "--write"]
    monkeypatch.setattr(sys, "argv", argv)
    runs = []
    real = ct.Sweep.run

    def counted(self, offsets):
        out = real(self, offsets)
        runs.append(json.dumps(offsets, sort_keys=True))
        return out

    monkeypatch.setattr(ct.Sweep, "run", counted)
    # the random model tracks nothing (AMOTA 0) at any offset: the manifest stays as it was
    assert ct.main() == 0
    out = capsys.readouterr().out
    assert "detection -40.00" in out and "left as it is" in out
    assert (models / "manifest.json").read_text() == before
    assert len(runs) == 5  # current, two detection offsets, one track offset, the pick


def test_a_better_pick_is_written_with_its_record(
    load_script, nano_export, small_world, tmp_path: Path, monkeypatch, capsys
) -> None:
    models = tmp_path / "model"
    shutil.copytree(nano_export[0], models)
    ct = load_script("calibrate_tracks")

    def fake(self, offsets):  # car tracks best with stricter births, truck with looser slots
        det, trk = offsets["detection"], offsets["track"]
        car = 0.2 - abs(det["car"] + 0.3)
        truck = 0.1 - abs(trk["truck"] - 0.15)
        self.keyframes = 7
        per = {"car": {"amota": car}, "truck": {"amota": truck}}
        return {"amota": (car + truck) / 2, "ids": 0, "classes": ["car", "truck"], "per_class": per}

    monkeypatch.setattr(ct.Sweep, "run", fake)
    argv = ["calibrate_tracks", "--models", str(models), "--data", str(small_world)]
    argv += ["--split", "all", "--offsets=-0.3,0", "--track-offsets=0,0.15", "--write"]
    monkeypatch.setattr(sys, "argv", argv)
    assert ct.main() == 0
    assert "wrote the offsets" in capsys.readouterr().out
    rt = json.loads((models / "manifest.json").read_text())["runtime"]
    assert rt["track_logit_offset"] == {"detection": {"car": -0.3}, "track": {"truck": 0.15}}
    rec = rt["track_calibration"]
    assert rec["keyframes"] == 7 and rec["amota"] > rec["amota_before"]
    assert rec["script"] == "scripts/calibrate_tracks.py"

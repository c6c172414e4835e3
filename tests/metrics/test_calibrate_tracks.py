"""``uniad calibrate tracks``: per-class logit offsets of the track scores, written only when
better."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from uniad.cli import main
from uniad.metrics.calibrate_tracks import TRACK_GRAPHS, Sweep, TracksOnly, current_offsets, pick


def test_pick_takes_each_class_its_best_offset() -> None:
    table = {
        -0.3: {"car": 0.20, "truck": 0.10, "bus": 0.0, "pedestrian": 0.05},
        0.0: {"car": 0.15, "truck": 0.10, "bus": 0.0, "pedestrian": 0.01},
        0.3: {"car": 0.10, "truck": 0.02, "bus": 0.0, "pedestrian": math.nan},
    }
    current = {"car": 0.0, "truck": 0.0, "bus": 0.3, "pedestrian": 0.0}
    got = pick(table, ["car", "truck", "bus", "pedestrian"], current)
    # car's best; truck: a tie, the current offset wins; bus scores nothing: it keeps its own
    assert got == {"car": -0.3, "truck": 0.0, "bus": 0.3, "pedestrian": -0.3}


def test_current_offsets_read_the_manifest_value() -> None:
    cur = current_offsets({"track_logit_offset": {"detection": {"car": -0.25}, "track": 0.1}})
    assert cur["detection"]["car"] == pytest.approx(-0.25) and cur["detection"]["truck"] == 0.0
    assert all(v == pytest.approx(0.1) for v in cur["track"].values())
    assert set(cur["detection"]) == set(cur["track"])


def test_the_tracks_only_backend_reports_the_served_tracks(nano_export, small_world) -> None:
    from tests.fixtures.models import scene_frames
    from uniad.runtime.orchestrator import Runtime

    frames, calib = scene_frames(small_world, 4)
    full = Runtime(nano_export[0], threads=1, provider="cpu")
    fast = Runtime(nano_export[0], threads=1, provider="cpu")
    fast.backend = TracksOnly(fast.backend, fast.specs)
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
    assert set(calls) == set(TRACK_GRAPHS)  # motion, occupancy, map, planner never ran


def _argv(models: Path, data: Path, *extra: str) -> list[str]:
    """``uniad calibrate tracks`` of ``models`` on ``data`` (cpu provider: it starts fastest)."""
    head = ["calibrate", "tracks", "--models", str(models), "--data", str(data)]
    return [*head, "--provider", "cpu", *extra]


def test_the_command_replays_each_offset_and_writes_only_a_better_pick(
    nano_export, small_world, tmp_path: Path, monkeypatch, capsys
) -> None:
    models = tmp_path / "model"
    shutil.copytree(nano_export[0], models)
    before = (models / "manifest.json").read_text()
    runs = []
    real = Sweep.run

    def counted(self, offsets):
        out = real(self, offsets)
        runs.append(json.dumps(offsets, sort_keys=True))
        return out

    monkeypatch.setattr(Sweep, "run", counted)
    argv = _argv(models, small_world, "--split", "all", "--max-scenes", "1", "--threads", "1")
    # the random model tracks nothing (AMOTA 0) at any offset: the manifest stays as it was
    assert main([*argv, "--offsets", "0,-40", "--track-offsets", "0", "--write"]) == 0
    out = capsys.readouterr().out
    assert "detection -40.00" in out and "left as it is" in out
    assert (models / "manifest.json").read_text() == before
    assert len(runs) == 5  # current, two detection offsets, one track offset, the pick


def test_a_better_pick_is_written_with_its_record(
    nano_export, small_world, tmp_path: Path, monkeypatch, capsys
) -> None:
    models = tmp_path / "model"
    shutil.copytree(nano_export[0], models)

    def fake(self, offsets):  # car tracks best with stricter births, truck with looser slots
        det, trk = offsets["detection"], offsets["track"]
        car = 0.2 - abs(det["car"] + 0.3)
        truck = 0.1 - abs(trk["truck"] - 0.15)
        self.keyframes = 7
        per = {"car": {"amota": car}, "truck": {"amota": truck}}
        return {"amota": (car + truck) / 2, "ids": 0, "classes": ["car", "truck"], "per_class": per}

    monkeypatch.setattr(Sweep, "run", fake)
    argv = _argv(models, small_world, "--split", "all", "--offsets=-0.3,0")
    assert main([*argv, "--track-offsets=0,0.15", "--write"]) == 0
    assert "wrote the offsets" in capsys.readouterr().out
    rt = json.loads((models / "manifest.json").read_text())["runtime"]
    assert rt["track_logit_offset"] == {"detection": {"car": -0.3}, "track": {"truck": 0.15}}
    rec = rt["track_calibration"]
    assert rec["keyframes"] == 7 and rec["amota"] > rec["amota_before"]
    assert rec["command"] == "uniad calibrate tracks" and rec["split"] == "all"


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--offsets", "0,x"], "--offsets takes comma-separated numbers"),
        (["--track-offsets", ","], "--track-offsets is empty"),
        (["--max-scenes", "0"], "--max-scenes must be >= 1"),
    ],
)
def test_bad_flags_are_a_message_and_exit_2(
    nano_export, small_world, flags, message, capsys
) -> None:
    assert main([*_argv(nano_export[0], small_world, "--split", "all"), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("uniad calibrate tracks: ") and message in err

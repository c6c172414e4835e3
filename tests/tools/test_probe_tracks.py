"""tools/probe_tracks.py: every reported track in one of four bins, and tracks by age."""

from __future__ import annotations


def test_replays_and_bins_every_track(load_tool, small_world, capsys) -> None:
    pt = load_tool("probe_tracks")
    assert pt.main(["--data", str(small_world), "--scenes", "1", "--frames", "3"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("3 keyframes of 1 scenes of")
    assert [ln.split()[0] for ln in out[1:5]] == ["tp", "dup", "other_class", "far"]
    assert any(ln.startswith("tracks born within 2 m of a GT box, by age") for ln in out)

"""``uniad replay`` against the live service: results.jsonl, a PNG per frame and an MP4."""

from __future__ import annotations

import json

import cv2
import pytest

from tests.fixtures.service import SHORT, strip_timing
from uniad.cli import main
from uniad.dataset import NuScenesDataset


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_replay_writes_results_png_and_mp4(
    live_service, small_world, reference_results, tmp_path, transport: str
) -> None:
    scene = NuScenesDataset(small_world).scene_names()[0]
    target = live_service.url if transport == "http" else live_service.settings.zenoh_listen[0]
    out = tmp_path / transport
    rc = main([
        "replay", "--data", str(small_world), "--scene", scene, f"--{transport}", target,
        "--out", str(out), "--max-frames", str(SHORT), "--stream-id", f"replay-{transport}",
    ])  # fmt: skip
    assert rc == 0
    lines = (out / "results.jsonl").read_text().splitlines()
    results = [json.loads(line) for line in lines]
    assert [strip_timing(r) for r in results] == [
        strip_timing(r) for r in reference_results[:SHORT]
    ]
    assert all(r["stream_id"] == f"replay-{transport}" for r in results)
    pngs = sorted((out / "bev").glob("*.png"))
    assert [p.name for p in pngs] == [f"{i:06d}.png" for i in range(SHORT)]
    assert cv2.imread(str(pngs[0])).shape == (512, 512, 3)
    cap = cv2.VideoCapture(str(out / "bev.mp4"))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (512, 512, 3)
        n += 1
    cap.release()
    assert n == SHORT


def test_replay_names_a_missing_scene(live_service, small_world, tmp_path, capsys) -> None:
    rc = main([
        "replay", "--data", str(small_world), "--scene", "scene-9999", "--http", live_service.url,
        "--out", str(tmp_path / "x"),
    ])  # fmt: skip
    assert rc == 1
    err = capsys.readouterr().err
    assert "scene-9999" in err and "scene-0000" in err


def test_replay_reports_the_service_error(live_service, small_world, tmp_path, capsys) -> None:
    rc = main([
        "replay", "--data", str(small_world), "--scene", "scene-0000", "--http", live_service.url,
        "--out", str(tmp_path / "y"), "--stream-id", "bad/id", "--max-frames", "1",
    ])  # fmt: skip
    assert rc == 1
    assert "HTTP" in capsys.readouterr().err

"""The README's Usage examples work as written: the curl commands and the zenoh snippet run
against a live service (the README's addresses replaced by the test service's)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
USAGE = README[README.index("## Usage") :]


def _blocks(lang: str, section: str) -> list[str]:
    text = USAGE[USAGE.index(section) :]
    text = text[: text.find("\n### ", 1)] if "\n### " in text[1:] else text
    return re.findall(rf"```{lang}\n(.*?)```", text, re.S)


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_readme_curl_example(live_service) -> None:
    (script,) = _blocks("bash", "### HTTP (curl)")
    assert "http://127.0.0.1:8000" in script
    commands = [c for c in re.split(r"\n(?=curl )", script.strip()) if c.strip()]
    assert len(commands) == 2
    outputs = []
    for cmd in commands:
        cmd = cmd.replace("http://127.0.0.1:8000", live_service.url)
        res = subprocess.run(
            ["bash", "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=120
        )
        assert res.returncode == 0, res.stderr
        outputs.append(json.loads(res.stdout))
    status, result = outputs
    assert status["stream_id"] == "car-1" and status["frames_processed"] == 0
    meta = json.loads((ROOT / "examples/frame/meta.json").read_text())
    assert result["stream_id"] == "car-1" and result["frame_index"] == 0
    assert result["timestamp"] == meta["timestamp"]
    assert len(result["plan"]["trajectory"]) == 6


def test_readme_zenoh_example(live_service) -> None:
    (code,) = _blocks("python", "### Zenoh (Python)")
    assert '"tcp/127.0.0.1:7447"' in code
    code = code.replace("tcp/127.0.0.1:7447", live_service.settings.zenoh_listen[0])
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    frame_index, n_tracks, first_waypoint = res.stdout.split(" ", 2)
    assert frame_index == "0" and int(n_tracks) >= 0
    assert len(json.loads(first_waypoint)) == 2


def test_example_calibration_is_the_default_rig_at_the_example_size() -> None:
    import cv2

    from uniad.conventions import CAMERAS, default_rig

    cal = json.loads((ROOT / "examples/calibration.json").read_text())["cameras"]
    h, w = cv2.imread(str(ROOT / "examples/frame/CAM_FRONT.jpg")).shape[:2]
    rig = default_rig((w, h))
    assert list(cal) == list(CAMERAS)
    for cam in CAMERAS:
        assert cal[cam] == json.loads(json.dumps(rig[cam].to_json()))
        assert (ROOT / f"examples/frame/{cam}.jpg").read_bytes()[:3] == b"\xff\xd8\xff"

"""The web viewer in headless Chromium: the page polls the service and shows the stream's
latest BEV rendering and camera images (skipped, with the reason, where Chromium is absent)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from uniad.clients.http_client import HttpClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: Offline, sandbox-free flags (the browser must stay off the network; see docs/SERVICE.md).
FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
    "--disable-default-apps", "--disable-extensions", "--hide-scrollbars",
]  # fmt: skip


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile-{len(list(tmp_path.iterdir()))}"
    cmd = [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=15000", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.fixture()
def viewed_stream(live_service, service_scene) -> str:
    calibration, frames = service_scene
    with HttpClient(live_service.url, "viewer-1") as c:
        c.register_stream(calibration)
        for fr in frames[:2]:
            c.send_frame(fr.images, fr.meta)
    return "viewer-1"


def test_bev_and_camera_endpoints(live_service, viewed_stream, service_scene) -> None:
    _, frames = service_scene
    url = f"{live_service.url}/v1/streams/{viewed_stream}"
    r = httpx.get(f"{url}/bev.png", params={"size": 256})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (256, 256, 3)
    cam = httpx.get(f"{url}/cameras/CAM_FRONT")
    assert cam.status_code == 200 and cam.headers["content-type"] == "image/jpeg"
    assert cam.content == frames[1].images["CAM_FRONT"]  # the latest frame, as it was sent
    assert httpx.get(f"{url}/cameras/CAM_TOP").json()["error"]["code"] == "unknown_camera"


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_viewer_shows_the_latest_frame_in_chromium(live_service, viewed_stream, tmp_path) -> None:
    page = f"{live_service.url}/viewer?stream={viewed_stream}"
    dom = _chromium(tmp_path, "--dump-dom", page)
    assert dom.returncode == 0, dom.stderr[-2000:]
    html = dom.stdout
    assert re.search(r'<body[^>]*data-rendered="2"', html), html[:3000]
    assert re.search(r'<img id="bev"[^>]*src="blob:', html), html[:3000]
    assert re.search(r'<img id="cam-CAM_FRONT"[^>]*src="blob:', html)
    assert f"{viewed_stream}: 2 frames" in html

    shot = tmp_path / "viewer.png"
    res = _chromium(tmp_path, f"--screenshot={shot}", "--window-size=1300,700", page)
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    # the BEV's plan is drawn in pure green (uniad/render.py): visible only if the image loaded
    green = (img[:, :, 1] > 200) & (img[:, :, 0] < 120) & (img[:, :, 2] < 120)
    assert green.sum() > 20, "no rendered BEV plan visible in the screenshot"

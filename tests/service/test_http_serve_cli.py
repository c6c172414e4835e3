"""``uniad serve`` as a user starts it: a subprocess on 127.0.0.1 ports that becomes ready with
the exported model, answers over HTTP and zenoh, never imports torch, and stops on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from tests.fixtures.service import free_port
from uniad.clients.zenoh_client import ZenohClient

pytestmark = pytest.mark.slow

#: Runs the CLI and reports at exit whether torch (or onnx, the exporter's) was ever imported
#: (the dispatcher imports every package's light ``cli`` module, so ``model`` itself may load).
_LAUNCH = (
    "import atexit, json, sys\n"
    "atexit.register(lambda: print('IMPORTED', json.dumps(sorted(m for m in ('torch', 'onnx') "
    "if m in sys.modules)), flush=True))\n"
    "from uniad.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def test_uniad_serve_subprocess(nano_export, service_scene) -> None:
    models_dir = nano_export[0]
    port, zport = free_port(), free_port()
    zenoh_ep = f"tcp/127.0.0.1:{zport}"
    cmd = [sys.executable, "-c", _LAUNCH, "serve", "--models", str(models_dir), "--port", str(port),
           "--zenoh-listen", zenoh_ep, "--threads", "1", "--log-level", "warning"]  # fmt: skip
    env = {**os.environ, "UNIAD_API_KEY": ""}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        ready = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ready = httpx.get(f"{url}/readyz", timeout=2)
                if ready.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        assert ready is not None and ready.status_code == 200, (
            proc.stderr.read() if proc.poll() is not None else ready
        )
        assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
        calibration, frames = service_scene
        with ZenohClient(zenoh_ep, "cli") as z:
            z.register_stream(calibration)
            assert z.send_frame(frames[0].images, frames[0].meta)["frame_index"] == 0
        assert httpx.get(f"{url}/v1/streams/cli").json()["frames_processed"] == 1
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    imported = [line for line in out.splitlines() if line.startswith("IMPORTED")]
    assert imported and json.loads(imported[-1].split(" ", 1)[1]) == [], imported


def test_serve_exits_when_the_models_cannot_be_loaded(tmp_path) -> None:
    missing = tmp_path / "no-such-export"
    res = subprocess.run(
        [sys.executable, "-m", "uniad.cli", "serve", "--models", str(missing), "--port", "0",
         "--no-zenoh", "--log-level", "warning"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr[-2000:]
    assert "could not load the models" in res.stderr and str(missing) in res.stderr


def test_serve_refuses_invalid_settings() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "uniad.cli", "serve", "--zenoh-listen", "127.0.0.1:7447"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode != 0
    assert "zenoh_listen" in res.stderr and "tcp/127.0.0.1:7447" in res.stderr


def test_service_and_clients_never_import_torch() -> None:
    code = (
        "import sys\n"
        "import uniad.service.server, uniad.service.app, uniad.service.engine\n"
        "import uniad.service.zenoh_server, uniad.service.cli, uniad.render, uniad.wire\n"
        "import uniad.clients.http_client, uniad.clients.zenoh_client, uniad.clients.replay\n"
        "import uniad.clients.cli, uniad.runtime.orchestrator\n"
        "bad = [m for m in ('torch', 'uniad.model', 'uniad.export') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr

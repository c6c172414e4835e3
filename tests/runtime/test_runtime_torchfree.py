"""The runtime imports and runs with torch made unimportable (a fresh interpreter)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys

class NoTorch:
    "A meta-path finder that makes torch (and anything below it) unimportable."
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError(f"{name} is blocked: the runtime must not need torch")
        return None

sys.meta_path.insert(0, NoTorch())
sys.path.insert(0, sys.argv[2])

import numpy as np
from uniad.runtime.orchestrator import Frame, Runtime
from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import yaw_to_quat

rt = Runtime(sys.argv[1], threads=1)
state = rt.new_state({k: v.to_json() for k, v in default_rig((320, 180)).items()})
rng = np.random.default_rng(0)
indices = []
for i in range(2):
    frame = Frame(
        images={c: rng.integers(0, 255, (180, 320, 3), dtype=np.uint8) for c in CAMERAS},
        timestamp_us=1_600_000_000_000_000 + i * 500_000,
        command="left",
        ego_translation=[2.5 * i, 0.0, 0.0],
        ego_rotation=yaw_to_quat(0.01 * i),
    )
    state, result = rt.step(state, frame)
    indices.append(result["frame_index"])
try:
    import torch  # noqa: F401
    blocked = False
except ImportError:
    blocked = True
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "model", "export"))
print(json.dumps({"frames": indices, "blocked": blocked, "loaded": loaded,
                  "plan": result["plan"]["trajectory"]}))
"""


def test_runtime_runs_without_torch(nano_export) -> None:
    models_dir, _ = nano_export
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(models_dir), str(REPO)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["blocked"], "the finder did not block torch"
    assert out["frames"] == [0, 1]
    assert out["loaded"] == [], f"torch-side modules were imported: {out['loaded']}"
    assert len(out["plan"]) == 6

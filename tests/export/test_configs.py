"""The ``tiny`` and ``base`` configs export with random weights and run one frame.

The export runs ``uniad export --random-init`` in a subprocess (its memory is returned to the
system before onnxruntime loads the graphs); the runtime opens every graph (its inputs and
outputs named and shaped as the graph contract says) and steps one frame of 1600 x 900 images.
Both are exported at a reduced network input (``--image-size``): the same network, weights and
BEV grid as at the default size. At ``base``'s 200 x 200 BEV the cost is the grid, not the
image: the export traces one eager forward pass, which takes most of the test.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import yaw_to_quat
from uniad.graph_spec import GRAPHS, graph_specs
from uniad.model.config import get_config
from uniad.runtime.orchestrator import Frame, Runtime
from uniad.wire import rle_decode

REPO = Path(__file__).resolve().parents[2]


SIZES = {"tiny": (128, 224), "base": (256, 448)}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tiny", "base"])
def test_config_exports_and_runs_one_frame(name: str, tmp_path: Path) -> None:
    out = tmp_path / f"uniad-{name}"
    size = ["--image-size", "{}x{}".format(*SIZES[name])]
    proc = subprocess.run(
        [sys.executable, "-m", "uniad.cli", "export", "--config", name, "--random-init",
         "--seed", "0", "--out", str(out), *size],
        capture_output=True, text=True, timeout=1800, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    cfg = get_config(name)
    rt = Runtime(out, threads=2, memory_arena=False)  # the true peak, not arena-rounded
    assert rt.model_name == f"uniad-{name}"
    assert tuple(rt.config["image_size_hw"]) == SIZES[name]
    # the same network apart from the input size
    assert rt.config["bev"] == json.loads(json.dumps(cfg.to_dict()["bev"]))
    specs = graph_specs(rt.config)
    for graph in GRAPHS:  # the graph contract's names and shapes, as onnxruntime reads them
        sess = rt.backend.sessions[graph]
        want = {n: list(shape) for n, shape, _ in specs[graph]["inputs"]}
        assert {i.name: i.shape for i in sess.get_inputs()} == want, graph
        outs = [o.shape for o in sess.get_outputs()]
        assert outs == [list(shape) for _, shape, _ in specs[graph]["outputs"]], graph
    rng = np.random.default_rng(0)
    state = rt.new_state({k: v.to_json() for k, v in default_rig((1600, 900)).items()})
    frame = Frame(
        images={c: rng.integers(0, 255, (900, 1600, 3), dtype=np.uint8) for c in CAMERAS},
        timestamp_us=1_600_000_000_000_000,
        command="straight",
        ego_translation=[0.0, 0.0, 0.0],
        ego_rotation=yaw_to_quat(0.0),
    )
    state, res = rt.step(state, frame)
    h, w = cfg.bev.bev_h, cfg.bev.bev_w
    assert res["occupancy"]["shape"] == [5, h, w]
    assert rle_decode(res["occupancy"]["data"], res["occupancy"]["shape"]).shape == (5, h, w)
    plan = np.asarray(res["plan"]["trajectory"])
    assert plan.shape == (6, 2) and np.all(np.isfinite(plan))
    assert state.prev_bev.shape == (h * w, cfg.embed_dims) and state.prev_bev_valid
    assert np.all(np.isfinite(state.prev_bev))

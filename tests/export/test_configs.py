"""The larger configs export with random weights and run: ``tiny`` whole, ``base`` where it is base.

``tiny``: ``uniad export --config tiny --random-init`` in a subprocess (its memory is returned
to the system before onnxruntime loads the graphs), then the runtime steps one frame of six
1600 x 900 images through all seven graphs.

``base``: its BEV encoder graph alone (``uniad.export.exporter.export_graph``, every check of a
full export), in a subprocess, then run in onnxruntime (the served provider, fp32) on the graph's example inputs. That graph
holds what only base has (200 x 200 BEV queries through ``QUERY_CHUNK``-sized ``grid_sample``
calls, four feature levels, ResNet-101 at 928 x 1600) and the export's peak memory; it is also
about 80 % of the time of a full base export, which the other six graphs would double with the
runtime step (their code is the one tiny runs).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import yaw_to_quat
from uniad.graph_spec import graph_specs
from uniad.model.config import get_config
from uniad.runtime.orchestrator import Frame, Runtime
from uniad.wire import rle_decode

REPO = Path(__file__).resolve().parents[2]

#: The subprocess that exports one graph of a random-init config: argv config, graph, out dir.
_EXPORT_ONE_GRAPH = """
import sys
from uniad.export.exporter import export_graph
from uniad.model.checkpoint import load_model
from uniad.model.graphs import build_graphs

model, cfg, _ = load_model(None, sys.argv[1], seed=0)
print(export_graph(build_graphs(model)[sys.argv[2]], cfg, sys.argv[2], sys.argv[3]))
"""


@pytest.mark.slow
def test_tiny_exports_and_runs_one_frame(tmp_path: Path) -> None:
    name = "tiny"
    out = tmp_path / f"uniad-{name}"
    proc = subprocess.run(
        [sys.executable, "-m", "uniad.cli", "export", "--config", name, "--random-init",
         "--seed", "0", "--out", str(out)],
        capture_output=True, text=True, timeout=1800, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    cfg = get_config(name)
    rt = Runtime(out, threads=2, memory_arena=False)  # the true peak, not arena-rounded
    assert rt.model_name == f"uniad-{name}"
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


@pytest.mark.slow
def test_base_bev_encoder_exports_and_runs(tmp_path: Path) -> None:
    import onnx
    import onnxruntime as ort

    from uniad.model.graphs import example_inputs
    from uniad.runtime.providers import resolve_provider, session_providers

    graph = "bev_encoder"
    proc = subprocess.run(
        [sys.executable, "-c", _EXPORT_ONE_GRAPH, "base", graph, str(tmp_path)],
        capture_output=True, text=True, timeout=1800, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    cfg = get_config("base")
    spec = graph_specs(cfg.to_dict())[graph]
    path = tmp_path / f"{graph}.onnx"
    meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    assert meta["uniad_config"] == "base" and meta["uniad_graph"] == graph
    opts = ort.SessionOptions()
    opts.enable_cpu_mem_arena = opts.enable_mem_pattern = False  # the true peak, as the runtime's
    opts.intra_op_num_threads = 2
    # the provider and precision uniad serve runs a base export with on a CPU without AMX
    providers = session_providers(resolve_provider("auto"), 2, "fp32")
    sess = ort.InferenceSession(str(path), opts, providers=providers)
    assert [i.name for i in sess.get_inputs()] == [n for n, _, _ in spec["inputs"]]
    feeds = {
        n: t.numpy()
        for (n, _, _), t in zip(spec["inputs"], example_inputs(cfg, graph), strict=True)
    }
    outs = sess.run(None, feeds)
    assert [o.name for o in sess.get_outputs()] == [n for n, _, _ in spec["outputs"]]
    for (n, shape, _), v in zip(spec["outputs"], outs, strict=True):
        assert v.shape == tuple(shape), n
        assert np.all(np.isfinite(v)), n
    h, w = cfg.bev.bev_h, cfg.bev.bev_w
    assert (h, w) == (200, 200) and outs[0].shape[-2:] == (h * w, cfg.embed_dims)

"""scripts/ship_model.py: a checkpoint becomes a servable export; --bf16-graphs names graphs."""

from __future__ import annotations

import json
import sys

import pytest


def test_ship_writes_a_servable_export_with_its_bf16_graphs(
    load_script, nano_export, tmp_path, monkeypatch
) -> None:
    from uniad.graph_spec import GRAPHS
    from uniad.runtime.orchestrator import Runtime
    from uniad.runtime.providers import graph_precisions

    ship = load_script("ship_model")
    _, ckpt = nano_export
    out = tmp_path / "shipped"
    argv = ["ship_model.py", "--checkpoint", str(ckpt), "--out", str(out)]
    monkeypatch.setattr(sys, "argv", [*argv, "--bf16-graphs", "occ, planner"])
    assert ship.main() == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["runtime"]["graph_precision"] == {"occ": "bf16", "planner": "bf16"}
    assert (out / "checkpoint.pt").is_file()
    rt = Runtime(out, threads=1, provider="cpu")  # loads: files and manifest agree
    assert set(rt.backend.graph_precision.values()) == {"fp32"}  # no bf16 on the CPU provider
    auto = graph_precisions(man, "openvino", "auto", GRAPHS, amx_bf16=True)
    assert [g for g, p in auto.items() if p == "bf16"] == ["occ", "planner"]
    # not given: the config's graphs (export.exporter.DEFAULT_BF16_GRAPHS); none: no graph
    monkeypatch.setattr(sys, "argv", argv)
    assert ship.main() == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["runtime"]["graph_precision"] == {"occ": "bf16", "planner": "bf16"}
    monkeypatch.setattr(sys, "argv", [*argv, "--bf16-graphs", "none"])
    assert ship.main() == 0
    assert "graph_precision" not in json.loads((out / "manifest.json").read_text())["runtime"]
    monkeypatch.setattr(sys, "argv", [*argv, "--bf16-graphs", "occ,lidar"])
    with pytest.raises(SystemExit):
        ship.main()

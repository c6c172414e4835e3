"""tools/profile_openvino.py: records every graph's runtime inputs; profiles them with the
openvino package where it is installed, and says how to get it where it is not."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest


def test_record_saves_each_graphs_inputs_and_profile_needs_openvino(
    nano_export, small_world, tmp_path, capsys, load_tool
) -> None:
    models, _ = nano_export
    po = load_tool("profile_openvino")
    out = tmp_path / "inputs"
    assert po.main(["record", "--models", str(models), "--data", str(small_world), "--out",
                    str(out), "--frames", "2"]) == 0  # fmt: skip
    manifest = json.loads((models / "manifest.json").read_text())
    for graph in manifest["graph_order"]:
        with np.load(out / f"{graph}.npz") as saved:
            spec = {e["name"]: tuple(e["shape"]) for e in manifest["graphs"][graph]["inputs"]}
            assert {k: saved[k].shape for k in saved.files} == spec
    args = ["profile", "--models", str(models), "--inputs", str(out), "--graph", "track"]
    if importlib.util.find_spec("openvino") is None:
        with pytest.raises(SystemExit, match="pip install openvino"):
            po.main(args)
    else:
        assert po.main([*args, "--repeats", "2"]) == 0
        assert "== track: median" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="run `record` first"):
        po.main(["profile", "--models", str(models), "--inputs", str(tmp_path / "none")])

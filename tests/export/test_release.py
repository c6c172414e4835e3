"""``uniad release``: a training checkpoint becomes a servable bundled model (graphs, manifest,
a checkpoint without the optimizer state); ``--bf16-graphs`` and ``--sca-max-queries`` reach
the export."""

from __future__ import annotations

import json
import stat
from pathlib import Path
from typing import Any

import pytest

from uniad.cli import main


def test_release_writes_a_servable_model_and_a_stripped_checkpoint(
    nano_export, tmp_path: Path, capsys
) -> None:
    import torch

    from uniad.graph_spec import GRAPHS
    from uniad.model.checkpoint import load_checkpoint
    from uniad.runtime.orchestrator import Runtime
    from uniad.runtime.providers import graph_precisions

    trained = tmp_path / "final.pt"  # a training checkpoint: weights, record, optimizer state
    ckpt = torch.load(nano_export[1], weights_only=False)
    record = {"steps": 3, "data": "data/train"}
    torch.save({**ckpt, "train_info": record, "optimizer": {"state": {}, "lr": 1e-4}}, trained)
    out = tmp_path / "uniad-nano"
    assert main(["release", "--checkpoint", str(trained), "--out", str(out)]) == 0
    assert f"-> {out}" in capsys.readouterr().out
    man = json.loads((out / "manifest.json").read_text())
    # not given: the config's graphs (export.exporter.DEFAULT_BF16_GRAPHS)
    assert man["runtime"]["graph_precision"] == {"occ": "bf16", "planner": "bf16"}
    assert man["source"]["checkpoint"] == "final.pt"
    shipped = load_checkpoint(out / "checkpoint.pt")
    assert "optimizer" not in shipped and shipped["train_info"] == record
    assert shipped["config"]["bev"]["sca_max_queries"] == man["config"]["bev"]["sca_max_queries"]
    assert stat.S_IMODE((out / "checkpoint.pt").stat().st_mode) == 0o644
    rt = Runtime(out, threads=1, provider="cpu")  # loads: files and manifest agree
    assert set(rt.backend.graph_precision.values()) == {"fp32"}  # no bf16 on the CPU provider
    auto = graph_precisions(man, "openvino", "auto", GRAPHS, amx_bf16=True)
    assert [g for g, p in auto.items() if p == "bf16"] == ["occ", "planner"]


def test_the_flags_reach_the_export(nano_export, tmp_path: Path, monkeypatch, capsys) -> None:
    import uniad.export.exporter as exporter

    seen: list[dict[str, Any]] = []

    def fake_export(model, cfg, out, **kw):  # the real one: test above and tests/export
        Path(out).mkdir(parents=True, exist_ok=True)
        layers = model.bev_encoder.encoder.layers
        seen.append(
            {
                **kw,
                "sca": cfg.bev.sca_max_queries,
                "layers": {layer.attentions[1].max_queries for layer in layers},
            }
        )
        return {"model": {"name": cfg.name, "version": "test"}}

    monkeypatch.setattr(exporter, "export_model", fake_export)
    argv = ["release", "--checkpoint", str(nano_export[1]), "--out", str(tmp_path / "m")]
    assert main([*argv, "--bf16-graphs", "planner, occ", "--sca-max-queries", "640"]) == 0
    assert main([*argv, "--bf16-graphs", "none"]) == 0
    assert [s["bf16_graphs"] for s in seen] == [("occ", "planner"), ()]
    assert seen[0]["sca"] == 640 and seen[0]["layers"] == {640}
    from uniad.model.config import nano

    default = nano().bev.sca_max_queries  # not given: the current config's value
    assert seen[1]["sca"] == default and seen[1]["layers"] == {default}
    assert (tmp_path / "m" / "checkpoint.pt").is_file()
    capsys.readouterr()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--bf16-graphs", "occ,lidar"], "lidar"),
        (["--sca-max-queries", "-1"], "--sca-max-queries must be >= 0"),
        (["--checkpoint", "missing.pt"], "no checkpoint at missing.pt"),
    ],
)
def test_a_bad_release_is_a_message_and_exit_2(
    nano_export, tmp_path: Path, flags, message, capsys
) -> None:
    argv = ["release", "--checkpoint", str(nano_export[1]), "--out", str(tmp_path / "m")]
    assert main([*argv, *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("uniad release: ") and message in err
    assert not (tmp_path / "m").exists()

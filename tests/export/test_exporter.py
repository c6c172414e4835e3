"""The exported files: standard ONNX, the graph contract's I/O, metadata, and the manifest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper

from uniad.cli import main
from uniad.conventions import BEVGrid, conventions_dict
from uniad.export.exporter import ExportError, _export_one, conform_io, non_standard_ops
from uniad.graph_spec import GRAPHS, graph_specs
from uniad.model.config import nano
from uniad.runtime.backend import OnnxBackend
from uniad.runtime.manifest import load_manifest, sha256_file
from uniad.runtime.orchestrator import Runtime
from uniad.runtime.providers import ProviderError, available_providers

_DT = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64}


@pytest.mark.parametrize("graph", GRAPHS)
def test_each_file_is_checked_standard_onnx_with_the_contract_io(nano_export, graph: str) -> None:
    path = nano_export[0] / f"{graph}.onnx"
    onnx.checker.check_model(str(path), full_check=True)
    m = onnx.load(str(path))
    assert non_standard_ops(m) == []
    assert {o.domain for o in m.opset_import} <= {"", "ai.onnx"}
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= 17
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["uniad_model"] == "uniad-nano" and meta["uniad_config"] == "nano"
    assert meta["uniad_graph"] == graph
    spec = graph_specs(nano().to_dict())[graph]
    for values, kind in ((m.graph.input, "inputs"), (m.graph.output, "outputs")):
        got = [
            (
                v.name,
                [d.dim_value for d in v.type.tensor_type.shape.dim],
                v.type.tensor_type.elem_type,
            )
            for v in values
        ]
        assert got == [(n, list(s), _DT[d]) for n, s, d in spec[kind]]


def test_manifest_records_what_the_runtime_needs(nano_export) -> None:
    d = nano_export[0]
    m = json.loads((d / "manifest.json").read_text())
    assert m["format"] == "uniad-manifest" and m["format_version"] == 1
    assert m["model"]["name"] == "uniad-nano" and "+" in m["model"]["version"]
    assert m["config_name"] == "nano"
    assert m["config"] == json.loads(json.dumps(nano().to_dict()))
    assert m["graph_order"] == list(GRAPHS)
    assert m["opset"] >= 17 and m["exporter"].startswith("torch.onnx")
    for g in m["graphs"].values():
        assert g["sha256"] == sha256_file(d / g["file"])
        assert g["size_bytes"] == (d / g["file"]).stat().st_size
    assert m["classes"][0] == "car" and "drivable_area" in m["map_classes"]
    assert m["commands"] == ["right", "left", "straight"]
    assert BEVGrid.from_dict(m["grid"]) == nano().grid()
    assert m["conventions"] == json.loads(json.dumps(conventions_dict()))
    assert m["source"]["random_init_seed"] == 0
    load_manifest(d)  # the runtime's validation accepts it


def test_non_standard_ops_are_found() -> None:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    node = helper.make_node("MultiScaleDeformableAttn", ["x"], ["y"], domain="mmcv")
    m = helper.make_model(helper.make_graph([node], "g", [x], [y]))
    assert non_standard_ops(m) == ["mmcv::MultiScaleDeformableAttn"]
    ok = helper.make_model(
        helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y])
    )
    assert non_standard_ops(ok) == []


def test_unused_inputs_are_restored_and_mismatches_raise(tmp_path: Path) -> None:
    class Toy(torch.nn.Module):
        def forward(self, a, unused):
            return (a * 2.0,)

    path = tmp_path / "toy.onnx"
    args = (torch.ones(1, 3), torch.zeros(1, dtype=torch.int64))
    _export_one(Toy(), args, path, ["a", "unused"], ["b"], 17)
    m = onnx.load(str(path))
    assert [i.name for i in m.graph.input] == ["a"]  # the tracer dropped it
    spec = {"inputs": [("a", (1, 3), "float32"), ("unused", (1,), "int64")],
            "outputs": [("b", (1, 3), "float32")]}  # fmt: skip
    conform_io(m, spec)
    assert [i.name for i in m.graph.input] == ["a", "unused"]
    onnx.checker.check_model(m, full_check=True)
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    (b,) = sess.run(None, {"a": np.ones((1, 3), np.float32), "unused": np.zeros(1, np.int64)})
    np.testing.assert_array_equal(b, 2.0)
    bad = {**spec, "outputs": [("b", (1, 4), "float32")]}
    with pytest.raises(ExportError, match="differ from uniad/graph_spec.py"):
        conform_io(onnx.load(str(path)), bad)


@pytest.mark.slow  # a second full export (about 20-30 s on 2 idle cores)
def test_cli_export_from_checkpoint_with_simplify(nano_export, tmp_path: Path) -> None:
    """``uniad export --checkpoint CKPT --simplify --parity-frames 2`` gives graphs that compute
    what the fixture's plain export computes (same weights) and a parity report."""
    from uniad.model.graphs import example_inputs

    models_dir, ckpt = nano_export
    out = tmp_path / "simplified"
    rc = main(["export", "--config", "nano", "--checkpoint", str(ckpt), "--out", str(out),
               "--simplify", "--parity-frames", "2", "--bf16-graphs", "planner"])  # fmt: skip
    assert rc == 0
    assert load_manifest(out)["runtime"]["graph_precision"] == {"planner": "bf16"}
    parity = json.loads((out / "parity.json").read_text())["summary"]
    assert parity["frames"] == 2 and parity["same_track_ids_all_frames"]
    assert parity["plan_max_m"] <= 1e-3
    m = load_manifest(out)
    assert m["simplified"] is True and m["source"]["checkpoint"] == str(ckpt)
    specs = graph_specs(m["config"])
    # simplified exports run on the CPU provider (uniad.runtime.providers.default_provider)
    assert Runtime(out, threads=1).backend.provider == "cpu"
    if "openvino" in available_providers():
        with pytest.raises(ProviderError, match="--simplify"):
            Runtime(out, threads=1, provider="openvino")
    backends = {
        kind: OnnxBackend(d, load_manifest(d), 1, "cpu")
        for kind, d in (("plain", models_dir), ("simplified", out))
    }
    for graph in GRAPHS:
        feeds = {
            n: a.numpy()
            for (n, _, _), a in zip(
                specs[graph]["inputs"], example_inputs(nano(), graph), strict=True
            )
        }
        # as the runtime opens them (OnnxBackend: no ConstantFolding for simplified graphs)
        a, b = backends["plain"].run(graph, feeds), backends["simplified"].run(graph, feeds)
        for k, x in a.items():
            tol = 1e-4 * max(1.0, float(np.abs(x).max()))
            assert float(np.abs(x - b[k]).max()) <= tol, (graph, k)
    Runtime(out, threads=1)


def test_cli_refuses_a_checkpoint_of_another_config(nano_export, tmp_path: Path, capsys) -> None:
    rc = main(["export", "--config", "tiny", "--checkpoint", str(nano_export[1]), "--out",
               str(tmp_path / "x")])  # fmt: skip
    assert rc == 2
    assert "holds a 'nano' model" in capsys.readouterr().err
    rc = main(["export", "--config", "nano", "--checkpoint", str(tmp_path / "none.pt"), "--out",
               str(tmp_path / "x")])  # fmt: skip
    assert rc == 2
    rc = main(["export", "--config", "nano", "--checkpoint", str(nano_export[1]), "--out",
               str(tmp_path / "x"), "--bf16-graphs", "occ,lidar"])  # fmt: skip
    assert rc == 2
    assert "lidar" in capsys.readouterr().err
    rc = main(["export", "--config", "nano", "--random-init", "--out", str(tmp_path / "x"),
               "--image-size", "130x224"])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "--image-size" in err and "multiple of 32" in err and "160x224" in err


def test_plan_only_planner_exports_with_the_contract_inputs(tmp_path: Path) -> None:
    # the ablation's planner ignores its two query inputs; the file still takes all four, so
    # the runtime serves it unchanged
    from uniad.model.graphs import build_graph, example_inputs
    from uniad.model.uniad import build_uniad

    cfg = nano()
    cfg.planner.plan_only = True
    torch.manual_seed(0)
    model = build_uniad(cfg).eval()
    spec = graph_specs(cfg.to_dict())["planner"]
    args = tuple(example_inputs(cfg, "planner"))
    names = [n for n, _, _ in spec["inputs"]]
    path = tmp_path / "planner.onnx"
    _export_one(build_graph(model, "planner"), args, path, names, ["plan"], 17)
    m = onnx.load(str(path))
    conform_io(m, spec)
    assert [i.name for i in m.graph.input] == names
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = {n: a.numpy() for n, a in zip(names, args, strict=True)}
    (a,) = sess.run(None, feeds)
    feeds["sdc_query"] = feeds["sdc_query"] + 5.0
    feeds["sdc_motion_queries"] = feeds["sdc_motion_queries"] - 3.0
    (b,) = sess.run(None, feeds)
    np.testing.assert_array_equal(a, b)


def test_the_manifest_says_whether_side_by_side_graphs_split_the_threads(nano_export) -> None:
    from uniad.export.exporter import overlap_split_threads
    from uniad.model.config import tiny

    # nano's graphs are overhead-bound (< 1 GFLOP each), tiny's are not (docs/BENCHMARKS.md)
    assert overlap_split_threads(nano()) is True and overlap_split_threads(tiny()) is False
    manifest = json.loads((Path(nano_export[0]) / "manifest.json").read_text())
    assert manifest["runtime"]["overlap_split_threads"] is True


def test_each_config_names_its_bf16_graphs_and_the_flag_overrides_them() -> None:
    """nano: occ + planner (its other graphs are no faster in bf16); tiny and base: every
    graph (docs/BENCHMARKS.md); a config without an entry: none."""
    from uniad.export.exporter import default_bf16_graphs, parse_bf16_graphs

    assert default_bf16_graphs("nano") == ("occ", "planner")
    assert default_bf16_graphs("tiny") == default_bf16_graphs("base") == GRAPHS
    assert default_bf16_graphs("custom") == ()
    assert parse_bf16_graphs(None) is None
    assert parse_bf16_graphs("none") == parse_bf16_graphs("") == ()
    assert parse_bf16_graphs("planner, occ") == ("occ", "planner")  # GRAPHS order
    with pytest.raises(ExportError, match="lidar"):
        parse_bf16_graphs("occ,lidar")


def test_the_export_manifest_names_the_configs_bf16_graphs(nano_export) -> None:
    m = json.loads((nano_export[0] / "manifest.json").read_text())
    assert m["runtime"]["graph_precision"] == {"occ": "bf16", "planner": "bf16"}

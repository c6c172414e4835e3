"""``uniad.export.quantize`` / ``uniad quantize``: the int8 variant of an export."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from tests.fixtures.models import scene_frames


@pytest.fixture(scope="module")
def int8_export(nano_export, small_world, tmp_path_factory):
    from uniad.cli import main

    out = tmp_path_factory.mktemp("int8") / "uniad-nano-int8"
    rc = main(
        [
            "quantize",
            "--models",
            str(nano_export[0]),
            "--out",
            str(out),
            "--data",
            str(small_world),
            "--frames",
            "3",
            "--threads",
            "1",
        ]
    )
    assert rc == 0
    return out


def test_int8_export_has_int8_kernels_and_only_standard_operators(int8_export):
    from uniad.runtime.manifest import load_manifest

    m = load_manifest(int8_export)  # verifies every file's sha256 and size
    on_disk = json.loads((int8_export / "manifest.json").read_text())
    assert m["precision"]["name"] == "int8" == on_disk["precision"]["name"]
    assert m["precision"]["schemes"] == {"Conv": "static", "MatMul": "dynamic"}
    assert m["precision"]["calibration"]["frames"] == 3
    ops: dict[str, set[str]] = {}
    for name, g in m["graphs"].items():
        model = onnx.load(str(int8_export / g["file"]))
        onnx.checker.check_model(model)
        assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}, name
        ops[name] = {n.op_type for n in model.graph.node}
    # the BEV encoder's backbone convolutions become static QDQ, every graph's MatMul dynamic
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops["bev_encoder"]
    assert "Conv" in m["precision"]["graphs"]["bev_encoder"]
    for name in ("track", "map", "motion", "planner"):
        assert "MatMulInteger" in ops[name], name
        assert "MatMul" in m["precision"]["graphs"][name]


def test_int8_export_serves_and_stays_close_to_fp32(int8_export, nano_export, small_world):
    from uniad.runtime.manifest import load_manifest
    from uniad.runtime.orchestrator import Runtime

    frames, calib = scene_frames(small_world, 4)
    fp32 = Runtime(nano_export[0], threads=1, overlap=False)
    int8 = Runtime(int8_export, threads=1, overlap=False)
    assert int8.model_version != fp32.model_version
    assert load_manifest(int8_export)["precision"]["source_model_version"] == fp32.model_version
    sa, sb = fp32.new_state(calib), int8.new_state(calib)
    for fr in frames:
        sa, ra = fp32.step(sa, fr)
        sb, rb = int8.step(sb, fr)
        # the planner graph's own output: the collision optimizer after it is a discontinuous
        # function of the occupancy, and this random model's near-threshold tracks (32 vs 37
        # on the first frame) can send it around an obstacle the other way (1.1 m once)
        pa = np.asarray(ra["plan"]["trajectory_raw"])
        pb = np.asarray(rb["plan"]["trajectory_raw"])
        # same model, 8-bit arithmetic: the plan moves by centimetres, not metres
        assert np.abs(pa - pb).max() < 0.5
        assert not np.array_equal(pa, pb)  # it really ran other kernels


def test_quantize_rejects_bad_requests(nano_export, tmp_path):
    from uniad.export.quantize import quantize_export

    with pytest.raises(ValueError, match="supported operator types"):
        quantize_export(nano_export[0], tmp_path / "q", {}, [], ops=["Gemm"])
    with pytest.raises(ValueError, match="its own directory"):
        quantize_export(nano_export[0], nano_export[0], {}, [])

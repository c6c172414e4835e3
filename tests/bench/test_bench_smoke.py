"""CI smoke run of ``uniad bench``: it runs end to end and writes its report (no timing assert)."""

from __future__ import annotations

import json

import pytest

from uniad.cli import main
from uniad.runtime.providers import available_providers, resolve_provider


@pytest.mark.slow
def test_bench_writes_report(nano_export, small_world, tmp_path):
    import shutil

    src, ckpt = nano_export
    # an export that names a graph for bf16, as the bundled one does (precision auto)
    models_dir = tmp_path / "models"
    shutil.copytree(src, models_dir)
    man = json.loads((models_dir / "manifest.json").read_text())
    man.setdefault("runtime", {})["graph_precision"] = {"planner": "bf16"}
    (models_dir / "manifest.json").write_text(json.dumps(man))
    out = tmp_path / "bench"
    rc = main(
        [
            "bench",
            "--out",
            str(out),
            "--models",
            str(models_dir),
            "--checkpoint",
            str(ckpt),
            "--data",
            str(small_world),
            "--frames",
            "2",
            "--warmup",
            "1",
            "--threads",
            "1",
            "--no-full-size",
            "--streams",
            "1,2",
            "--service-frames",
            "2",
            "--int8",
            *(["--bf16"] if "openvino" in available_providers() else []),
        ]
    )
    assert rc == 0
    report = json.loads((out / "bench.json").read_text())
    for key in (
        "machine",
        "config",
        "onnxruntime",
        "torch",
        "speedup_onnxruntime_over_torch",
        "service",
    ):
        assert key in report
    assert report["config"] == "nano"
    for backend in ("onnxruntime", "torch"):
        e2e = report[backend]["end_to_end_ms"]
        assert set(e2e) >= {"p50", "p90", "p99"} and e2e["n"] == 2
        assert {"bev_encoder", "track", "planner"} <= set(report[backend]["modules_ms"])
    assert report["speedup_onnxruntime_over_torch"] > 0
    # the paired pass: both runtimes on the same frames, alternating
    pr = report["paired"]
    assert pr["onnxruntime_end_to_end_ms"]["n"] == 2 and pr["torch_end_to_end_ms"]["n"] == 2
    assert pr["speedup_onnxruntime_over_torch"] > 0 and pr["median_frame_speedup"] > 0
    # the provider uniad serve would pick; with openvino the CPU provider is timed beside it
    assert report["provider"] == resolve_provider("auto") and report["precision"] == "auto"
    gp = report["graph_precision"]
    assert set(gp) == {"bev_encoder", "track", "track_update", "map", "motion", "occ", "planner"}
    if gp["planner"] == "bf16":  # openvino on an AMX CPU: the all-fp32 pass beside it
        f = report["onnxruntime_fp32"]
        assert f["end_to_end_ms"]["n"] == 2 and report["speedup_onnxruntime_fp32_over_torch"] > 0
        assert report["onnxruntime"]["versus_fp32"]["plan_max_abs_m"] >= 0
        assert "The same export with every graph in fp32" in (out / "bench.md").read_text()
    else:
        assert report["onnxruntime_fp32"] is None and set(gp.values()) == {"fp32"}
    if report["provider"] != "cpu":
        c = report["onnxruntime_cpu"]
        assert c["end_to_end_ms"]["n"] == 2 and "bev_encoder" in c["modules_ms"]
        assert c[f"versus_{report['provider']}"]["plan_max_abs_m"] < 1e-2
        assert report["speedup_onnxruntime_cpu_over_torch"] > 0
    if "openvino" in available_providers():  # --bf16: openvino's bf16 pass beside fp32
        b = report["onnxruntime_bf16"]
        assert b["end_to_end_ms"]["n"] == 2 and b["versus_fp32"]["plan_max_abs_m"] >= 0
        assert report["speedup_onnxruntime_bf16_over_torch"] > 0
        assert "### openvino bf16" in (out / "bench.md").read_text()
        # and its eager counterpart: the same modules under bf16 autocast
        tb = report["torch_bf16"]
        assert tb["end_to_end_ms"]["n"] == 2 and tb["versus_fp32"]["plan_max_abs_m"] >= 0
        assert report["speedup_onnxruntime_bf16_over_torch_bf16"] > 0
    best = report["best_versus_best"]
    assert best["speedup"] > 0 and best["torch"] in ("torch", "torch_bf16")
    # --int8: the quantized export timed in the same run, with its distance from fp32
    q = report["onnxruntime_int8"]
    assert q["end_to_end_ms"]["n"] == 2 and {"bev_encoder", "occ"} <= set(q["modules_ms"])
    assert q["calibration_frames"] >= 1 and q["versus_fp32"]["plan_max_abs_m"] >= 0
    assert report["speedup_onnxruntime_int8_over_torch"] > 0
    assert set(report["gflops"]) >= {"bev_encoder", "track", "map", "motion", "occ", "planner"}
    # the machine's limit: matmul peaks (on the provider under test too) and the fp32 floor
    peaks, prov = report["peaks"], report["provider"]
    assert peaks["torch_fp32_gflops"] > 0 and peaks["ort_fp32_gflops"] > 0
    if prov != "cpu":
        assert peaks[f"ort_{prov}_fp32_gflops"] > 0 and peaks[f"ort_{prov}_bf16_gflops"] > 0
        assert report["grid_sample_ms"][f"onnxruntime_{prov}"] > 0
    fl = report["fp32_floor"]
    assert fl["peak_gflops"] == max(v for k, v in peaks.items() if "fp32" in k)
    assert 0 < fl["end_to_end_ms"] < report["onnxruntime"]["end_to_end_ms"]["p50"]
    assert fl["torch_over_floor"] > report["speedup_onnxruntime_over_torch"]
    runs = report["service"]["runs"]
    assert {(r["transport"], r["streams"]) for r in runs} == {
        ("http", 1),
        ("http", 2),
        ("zenoh", 1),
        ("zenoh", 2),
    }
    assert all(r["lost"] == 0 and r["frames"] == 2 * r["streams"] for r in runs)
    md = (out / "bench.md").read_text()
    assert md.startswith("# uniad bench") and "### onnxruntime int8" in md
    assert "Floor at the machine's fp32 limit" in md
    assert (out / "latency_breakdown.png").stat().st_size > 1000


@pytest.mark.slow
def test_bench_does_not_time_bf16_twice_when_every_graph_is_served_in_bf16(
    nano_export, small_world, tmp_path
):
    """tiny and base exports name every graph for bf16: with ``--bf16`` the served pass is the
    bf16 pass (not timed again), set against the all-fp32 pass."""
    import shutil

    from uniad.graph_spec import GRAPHS
    from uniad.runtime.providers import cpu_has_amx_bf16

    if "openvino" not in available_providers() or not cpu_has_amx_bf16():
        pytest.skip("precision auto serves bf16 graphs only on openvino with AMX bf16")
    models_dir = tmp_path / "models"
    shutil.copytree(nano_export[0], models_dir)
    man = json.loads((models_dir / "manifest.json").read_text())
    man["runtime"]["graph_precision"] = dict.fromkeys(GRAPHS, "bf16")
    (models_dir / "manifest.json").write_text(json.dumps(man))
    out = tmp_path / "bench"
    rc = main(["bench", "--out", str(out), "--models", str(models_dir), "--data",
               str(small_world), "--frames", "2", "--warmup", "1", "--threads", "1",
               "--no-torch", "--no-service", "--no-cpu-provider", "--no-overlap",
               "--bf16"])  # fmt: skip
    assert rc == 0
    report = json.loads((out / "bench.json").read_text())
    assert set(report["graph_precision"].values()) == {"bf16"}
    bf = report["onnxruntime_bf16"]
    assert bf["same_as"] == "onnxruntime"
    assert bf["end_to_end_ms"] == report["onnxruntime"]["end_to_end_ms"]
    assert report["onnxruntime_fp32"]["end_to_end_ms"]["n"] == 2
    assert bf["versus_fp32"]["plan_max_abs_m"] >= 0

"""bench.report: the fp32 floor is the FLOP count at the best measured peak plus the other stages."""

from __future__ import annotations

import pytest

from bench.report import fp32_floor, markdown


def _report() -> dict:
    ms = lambda p50: {"p50": p50, "p90": p50, "p99": p50, "mean": p50, "n": 1}  # noqa: E731
    return {
        "config": "nano",
        "machine": {"cpu": "test", "logical_cores": 2, "memory_gib": 1, "isa": []},
        "provider": "openvino",
        "peaks": {
            "torch_fp32_gflops": 200.0,
            "torch_bf16_gflops": 900.0,  # not fp32: never the floor's peak
            "ort_fp32_gflops": 150.0,
            "ort_openvino_fp32_gflops": 250.0,
        },
        "gflops": {"bev_encoder": 2.5, "planner": 0.5},
        "onnxruntime": {
            "modules_ms": {
                "preprocess": ms(1.0),
                "bev_encoder": ms(20.0),
                "planner": ms(4.0),
                "optimizer": ms(0.5),
            },
            "end_to_end_ms": ms(26.0),
        },
        "torch": {"modules_ms": {}, "end_to_end_ms": ms(52.0)},
    }


def test_floor_runs_every_graph_at_the_best_fp32_peak() -> None:
    fl = fp32_floor(_report())
    # graphs: 3 GFLOP at 250 GFLOP/s = 12 ms; other stages: preprocess 1 + optimizer 0.5
    assert fl["peak_gflops"] == 250.0
    assert fl["graphs_ms"] == pytest.approx(12.0)
    assert fl["other_stages_ms"] == pytest.approx(1.5)
    assert fl["end_to_end_ms"] == pytest.approx(13.5)
    assert fl["torch_over_floor"] == pytest.approx(52.0 / 13.5, abs=1e-3)
    assert fl["onnxruntime_over_floor"] == pytest.approx(26.0 / 13.5, abs=1e-3)
    md = markdown(_report())
    assert "Floor at the machine's fp32 limit: every graph at 250.0 GFLOP/s" in md
    assert "% of openvino fp32 peak" in md


def test_no_floor_without_flop_counts_or_peaks() -> None:
    r = _report()
    r["gflops"] = {}
    assert fp32_floor(r) is None
    r = _report()
    r["peaks"] = {}
    assert fp32_floor(r) is None
    assert "Floor at" not in markdown(r)

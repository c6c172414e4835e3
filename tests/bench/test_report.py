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


def test_paired_pass_alternates_the_runtimes_and_keeps_their_states(monkeypatch) -> None:
    import bench.runner as runner

    clock = [0.0]
    calls: list[tuple[str, int]] = []

    class _Rt:
        def __init__(self, name: str, seconds: float) -> None:
            self.name, self.seconds = name, seconds

        def new_state(self, cal: dict) -> int:
            return 0

        def step(self, state: int, frame: int) -> tuple[int, dict]:
            calls.append((self.name, state))
            clock[0] += self.seconds * (1 + frame)  # later frames are slower on both sides
            return state + 1, {}

    monkeypatch.setattr(runner.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(runner.time, "sleep", lambda s: None)
    out = runner.time_paired(_Rt("a", 0.01), _Rt("b", 0.03), {}, [0, 1, 2, 3], 1, "test")
    assert [n for n, _ in calls] == ["a", "b", "b", "a", "a", "b", "b", "a"]
    # each runtime steps its own stream: its state counts its own frames only
    assert [s for n, s in calls if n == "a"] == [0, 1, 2, 3]
    assert out["a_end_to_end_ms"]["n"] == 3 and out["b_end_to_end_ms"]["n"] == 3
    assert out["ratio_of_p50"] == pytest.approx(3.0)
    assert out["median_frame_ratio"] == pytest.approx(3.0)
    md = markdown(
        {
            **_report(),
            "paired": {
                "onnxruntime_end_to_end_ms": out["a_end_to_end_ms"],
                "torch_end_to_end_ms": out["b_end_to_end_ms"],
                "speedup_onnxruntime_over_torch": out["ratio_of_p50"],
                "median_frame_speedup": out["median_frame_ratio"],
            },
        }
    )
    assert "Paired pass" in md and "3.00x" in md
    # the paired figures against the separate passes' (26 and 52 ms in _report)
    a50, b50 = out["a_end_to_end_ms"]["p50"], out["b_end_to_end_ms"]["p50"]
    assert f"{100 * (a50 / 26.0 - 1):.1f} % and {100 * (b50 / 52.0 - 1):.1f} % slower" in md


def test_the_heap_is_frozen_after_the_warm_up_on_both_timed_paths() -> None:
    import gc

    import bench.runner as runner

    seen: list[int] = []

    class _Rt:
        def new_state(self, cal: dict) -> int:
            return 0

        def step(self, state: int, frame: int) -> tuple[int, dict]:
            seen.append(gc.get_freeze_count())
            return state + 1, {}

    try:
        gc.unfreeze()
        runner.time_runtime(_Rt(), {}, [0, 1, 2, 3], 2, "test")
        assert seen[:2] == [0, 0] and min(seen[2:]) > 0  # warm-up frames unfrozen, timed frozen
        gc.unfreeze()
        seen.clear()
        runner.time_paired(_Rt(), _Rt(), {}, [0, 1, 2], 1, "test", pause_s=0)
        assert seen[:2] == [0, 0] and min(seen[2:]) > 0
    finally:
        gc.unfreeze()

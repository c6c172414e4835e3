"""bench.report: the fp32 floor is the FLOP count at the best measured peak plus the other stages."""

from __future__ import annotations

import pytest

from uniad.bench.report import fp32_floor, markdown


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
    assert "% of openvino peak (fp32, or bf16 for a bf16 graph)" in md


def test_a_served_bf16_graph_is_measured_against_bf16_and_the_floor_against_fp32() -> None:
    ms = lambda p50: {"p50": p50, "p90": p50, "p99": p50, "mean": p50, "n": 1}  # noqa: E731
    r = _report()
    r["peaks"]["ort_openvino_bf16_gflops"] = 1000.0
    r["graph_precision"] = {"bev_encoder": "bf16", "planner": "fp32"}
    fp32_pass = {k: dict(v) for k, v in r["onnxruntime"]["modules_ms"].items()}
    fp32_pass["bev_encoder"] = ms(40.0)
    r["onnxruntime_fp32"] = {"modules_ms": fp32_pass, "end_to_end_ms": ms(46.0)}
    fl = fp32_floor(r)
    assert fl["onnxruntime_over_floor"] == pytest.approx(46.0 / 13.5, abs=1e-3)  # the fp32 pass
    assert "onnxruntime openvino with every graph fp32 is 3.41x the floor" in markdown(r)
    rows = {ln.split(" | ")[0]: ln for ln in markdown(r).splitlines() if ln.startswith("| ")}
    # bev_encoder: 2.5 GFLOP in 20 ms = 125 GFLOP/s, 12.5 % of the bf16 peak (not 50 % of fp32)
    assert rows["| bev_encoder"].rstrip(" |").endswith("125.0 | 12.5")
    assert rows["| planner"].rstrip(" |").endswith("125.0 | 50.0")  # 0.5 GFLOP in 4 ms, fp32


def test_no_floor_without_flop_counts_or_peaks() -> None:
    r = _report()
    r["gflops"] = {}
    assert fp32_floor(r) is None
    r = _report()
    r["peaks"] = {}
    assert fp32_floor(r) is None
    assert "Floor at" not in markdown(r)


def test_paired_pass_alternates_the_runtimes_and_keeps_their_states(monkeypatch) -> None:
    import uniad.bench.timing as runner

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

    import uniad.bench.timing as runner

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


def test_the_report_names_every_scene_of_the_stream() -> None:
    r = _report()
    r["scenes"] = ["scene-0000", "scene-0001"]
    md = markdown(r)
    assert "scenes `scene-0000`, `scene-0001` (one stream" in md
    r["scenes"] = ["scene-0000"]
    assert "of scene `scene-0000`." in markdown(r)


def test_results_are_kept_as_digests_and_compared() -> None:
    import numpy as np

    from uniad.bench.compare import compare_results, result_digest

    def res(plan_y: float, centers: list[list[float]]) -> dict:
        tracks = [{"center": [x, y, 0.5], "id": i} for i, (x, y) in enumerate(centers)]
        return {"plan": {"trajectory": [[1.0, plan_y], [2.0, plan_y]]}, "tracks": tracks}

    a = [result_digest(res(0.0, [[0, 0], [10, 0]])), result_digest(res(0.0, []))]
    b = [result_digest(res(0.5, [[0, 1]])), result_digest(res(-0.25, [[3, 4]]))]
    assert a[0]["plan"].shape == (2, 2) and a[1]["centers"].shape == (0, 2)
    assert all(isinstance(v, np.ndarray) for d in a + b for v in d.values())
    out = compare_results(a, b, ("x", "y"))
    assert out["plan_max_abs_m"] == 0.5
    assert (out["tracks_x"], out["tracks_y"]) == (2, 2)
    # frame 0: a's tracks are 1 m and about 10.05 m from b's one; frame 1: a has none
    assert out["track_nearest_median_m"] == pytest.approx((1.0 + np.hypot(10, 1)) / 2, abs=1e-4)


def test_bf16_rows_set_each_precision_against_its_eager_counterpart() -> None:
    from uniad.bench.compare import best_versus_best

    ms = lambda p50: {"p50": p50, "p90": p50, "p99": p50, "mean": p50, "n": 1}  # noqa: E731
    r = _report()  # onnxruntime openvino fp32 26 ms, torch fp32 52 ms
    assert best_versus_best(r) == {
        "onnxruntime": "onnxruntime",
        "torch": "torch",
        "onnxruntime_ms": 26.0,
        "torch_ms": 52.0,
        "speedup": 2.0,
    }
    r["onnxruntime_bf16"] = {"modules_ms": {"planner": ms(1.0)}, "end_to_end_ms": ms(13.0)}
    r["torch_bf16"] = {
        "modules_ms": {"planner": ms(3.0)},
        "end_to_end_ms": ms(39.0),
        "versus_fp32": {"plan_max_abs_m": 0.02, "tracks_fp32": 5, "tracks_bf16": 4},
    }
    r["torch"]["modules_ms"] = {"planner": ms(8.0)}
    r["best_versus_best"] = best = best_versus_best(r)
    # each side's fastest pass: openvino bf16 (13 ms) against torch bf16 (39 ms)
    assert (best["onnxruntime"], best["torch"], best["speedup"]) == (
        "onnxruntime_bf16",
        "torch_bf16",
        3.0,
    )
    md = markdown(r)
    assert "| torch eager bf16 p50 ms | bf16 over torch bf16 |" in md
    # planner: bf16 1.0 ms, fp32 4.0, torch fp32 8.0 (8.00x), torch bf16 3.0 (3.00x)
    assert "| planner | 1.0 | 4.0 | 8.0 | 8.00x | 3.0 | 3.00x |" in md
    assert "| end_to_end | 13.0 | 26.0 | 52.0 | 4.00x | 39.0 | 3.00x |" in md
    assert "against torch fp32: plan max |difference| 0.020 m, tracks 4 (fp32 5)" in md
    assert (
        "Each side at its fastest pass of this run: onnxruntime openvino bf16 13.0 ms against "
        "torch eager bf16 autocast 39.0 ms end to end (p50): 3.00x; torch eager bf16 "
        "autocast's results against fp32: plan max |difference| 0.020 m, tracks 4 (fp32 5)." in md
    )
    # torch fastest in fp32 (as nano's eager is): that pass is the one compared
    r["torch_bf16"]["end_to_end_ms"] = ms(60.0)
    best = best_versus_best(r)
    assert (best["torch"], best["speedup"]) == ("torch", 4.0)
    assert best_versus_best({**r, "torch": None, "torch_bf16": None}) is None


def test_a_served_pass_with_bf16_graphs_is_set_beside_the_all_fp32_one() -> None:
    from uniad.bench.compare import best_versus_best

    ms = lambda p50: {"p50": p50, "p90": p50, "p99": p50, "mean": p50, "n": 1}  # noqa: E731
    r = _report()  # the served pass: 26 ms; torch fp32 52 ms
    r["precision"] = "auto"
    r["graph_precision"] = {"bev_encoder": "fp32", "occ": "bf16", "planner": "bf16"}
    r["onnxruntime"]["versus_fp32"] = {
        "plan_max_abs_m": 0.001,
        "tracks_fp32": 7,
        "tracks_served": 7,
    }
    r["onnxruntime_fp32"] = {"modules_ms": {}, "end_to_end_ms": ms(32.5)}
    r["speedup_onnxruntime_fp32_over_torch"] = 1.6
    r["best_versus_best"] = best_versus_best(r)
    assert r["best_versus_best"]["onnxruntime"] == "onnxruntime"  # 26 < 32.5
    md = markdown(r)
    assert "precision auto (occ, planner in bf16, the other graphs fp32)" in md
    assert (
        "The same export with every graph in fp32 (the rows above run occ, planner in bf16, the "
        "other graphs fp32, the export's `graph_precision`), one graph after another: p50 / p90 / "
        "p99 32.5 / 32.5 / 32.5 ms, 1.60x torch eager; the rows' results against it: plan max "
        "|difference| 0.001 m, tracks 7 (fp32 7)." in md
    )
    assert (
        "onnxruntime openvino auto (occ, planner in bf16, the other graphs fp32) 26.0 ms against "
        "torch eager fp32 52.0 ms end to end (p50): 2.00x; onnxruntime openvino auto" in md
    )
    r["graph_precision"] = dict.fromkeys(r["graph_precision"], "fp32")
    assert "precision auto (every graph fp32)" in markdown(r)

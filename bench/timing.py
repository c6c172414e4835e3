"""Timing of a runtime stream, one backend or two interleaved (``uniad bench``).

Each figure is the runtime's own ``timing_ms`` stages over the frames after a warm-up, with the
heap frozen as ``uniad serve`` freezes it. Measures; asserts nothing.
"""

from __future__ import annotations

import gc
import statistics
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from uniad.bench.compare import compare_results, result_digest
from uniad.bench.report import percentiles


def time_runtime(
    rt: Any,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    desc: str,
    results: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Step a stream through ``frames``; percentiles of every timing stage after ``warmup``
    (``results``, when given, receives each timed frame's ``result_digest``). The heap is
    frozen after the warm-up (``uniad.runtime.backend.freeze_heap``, as ``uniad serve`` does once
    loaded)."""
    from uniad.runtime.backend import freeze_heap

    state = rt.new_state(cal)
    stages: dict[str, list[float]] = {}
    e2e: list[float] = []
    tracks: list[int] = []
    for i, fr in enumerate(tqdm(frames, desc=desc, unit="frame", leave=False)):
        if i == warmup:
            freeze_heap()  # as `uniad serve` after loading: no full-collection pauses
        t0 = time.perf_counter()
        state, res = rt.step(state, fr)
        wall = (time.perf_counter() - t0) * 1000.0
        if i < warmup:
            continue
        e2e.append(wall)
        if results is not None:
            results.append(result_digest(res))
        tracks.append(len(res.get("tracks") or []))
        for k, v in (res.get("timing_ms") or {}).items():
            if k != "total":
                stages.setdefault(k, []).append(float(v))
    return {
        "end_to_end_ms": percentiles(e2e),
        "modules_ms": {k: percentiles(v) for k, v in stages.items()},
        "tracks_per_frame": {"min": min(tracks, default=0), "max": max(tracks, default=0)},
    }


def time_paired(
    rt_a: Any,
    rt_b: Any,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    desc: str,
    pause_s: float = 0.2,
) -> dict[str, Any]:
    """Step two runtimes through the same frames alternately (a then b on even frames, b then
    a on odd ones), each with its own stream state: the two end-to-end times of a frame are
    measured seconds apart, so a drift of the shared host's speed during the run reaches both
    sides alike. ``pause_s`` before every step lets the other side's worker threads go idle
    (OpenMP and TBB workers spin for a while after a parallel region). Returns both sides'
    percentiles, the ratio of their p50s (b over a) and the median of the per-frame ratios."""
    from uniad.runtime.backend import freeze_heap

    states = [rt_a.new_state(cal), rt_b.new_state(cal)]
    rts = (rt_a, rt_b)
    times: tuple[list[float], list[float]] = ([], [])
    for i, fr in enumerate(tqdm(frames, desc=desc, unit="frame", leave=False)):
        if i == warmup:
            freeze_heap()
        for j in (0, 1) if i % 2 == 0 else (1, 0):
            if pause_s > 0:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            states[j], _ = rts[j].step(states[j], fr)
            if i >= warmup:
                times[j].append((time.perf_counter() - t0) * 1000.0)
    a, b = percentiles(times[0]), percentiles(times[1])
    ratios = [tb / ta for ta, tb in zip(times[0], times[1], strict=True) if ta > 0]
    return {
        "a_end_to_end_ms": a,
        "b_end_to_end_ms": b,
        "ratio_of_p50": round(b["p50"] / a["p50"], 3) if a["p50"] and b["p50"] else None,
        "median_frame_ratio": round(statistics.median(ratios), 3) if ratios else None,
    }


def graph_gflops(backend: Any, cfg: Any) -> dict[str, float]:
    """FLOPs of every task graph (torch's FlopCounterMode on the graph modules), GFLOPs."""
    from torch.utils.flop_counter import FlopCounterMode

    from uniad.model.graphs import example_inputs

    out = {}
    for name, module in backend.graphs.items():
        inputs = example_inputs(cfg, name)
        # requires_grad off instead of torch.no_grad(): the counter's module tracker trips
        # over parameter views made under no_grad
        for p in module.parameters():
            p.requires_grad_(False)
        with FlopCounterMode(display=False) as fc:
            module(*inputs)
        out[name] = round(fc.get_total_flops() / 1e9, 3)
    return out


def time_sequential_and_overlapped(
    models_dir: Path,
    threads: int,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    label: str,
    results: list[dict[str, Any]] | None = None,
    overlap: bool = True,
    provider: str = "cpu",
    precision: str = "fp32",
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Time an export twice, each with its own runtime: with the graphs one after another and
    ``threads`` for every graph (the per-module figures, comparable with eager), then as
    overlapped as ``uniad serve`` runs them on the cpu provider (``Runtime(models_dir,
    threads)``: independent graphs side by side, ``uniad.runtime.backend.overlap_threads``; on
    openvino the service runs them one after another, the first pass). The sessions are freed after each pass (their arenas
    keep the peak activations; base's torch pass reached 20-22 GB RSS with them alive).
    ``provider`` / ``precision``: the execution provider of both passes (uniad.runtime.providers)."""
    from uniad.runtime.orchestrator import Runtime

    kw = {"provider": provider, "precision": precision}
    rt = Runtime(models_dir, threads=threads, overlap=False, **kw)
    seq = time_runtime(rt, cal, frames, warmup, label, results)
    rt.close()
    del rt
    gc.collect()
    ovl = None
    if overlap:
        rt = Runtime(models_dir, threads=threads, overlap=True, **kw)
        ovl = time_runtime(rt, cal, frames, warmup, f"{label}, overlapped")
        ovl["graph_threads"] = dict(rt.backend.graph_threads)
        rt.close()
        del rt
        gc.collect()
    return seq, ovl


def int8_bench(
    models_dir: Path,
    tmp: Path,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    threads: int,
    fp32_results: list[dict[str, Any]],
    overlap: bool = True,
    calibration_frames: int = 4,
) -> dict[str, Any]:
    """Quantize the export (``uniad.export.quantize``, calibrated on the scene's first frames) and
    time it like the fp32 one on onnxruntime's CPU provider (its int8 kernels; OpenVINO ran
    the nano int8 graphs no faster than its fp32 ones); keys ``onnxruntime_int8`` (+
    ``_overlapped``)."""
    from uniad.export.quantize import SCHEMES, quantize_export

    qdir = tmp / "int8"
    calib = frames[: max(1, min(calibration_frames, len(frames)))]
    print(f"quantizing to int8 (calibration: {len(calib)} frames) ...")
    quantize_export(models_dir, qdir, cal, calib, threads=threads, describe_frames="bench scene")
    res: list[dict[str, Any]] = []
    seq, ovl = time_sequential_and_overlapped(
        qdir, threads, cal, frames, warmup, "onnxruntime int8", res, overlap
    )
    out: dict[str, Any] = {"onnxruntime_int8": seq, "onnxruntime_int8_overlapped": ovl}
    out["onnxruntime_int8"].update(
        {
            "schemes": dict(SCHEMES),
            "calibration_frames": len(calib),
            "versus_fp32": compare_results(fp32_results, res),
        }
    )
    return out

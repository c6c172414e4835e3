"""Parity of the exported ONNX graphs with the PyTorch model, through the same orchestrator.

Two levels (both used by the tests and by ``uniad export --parity-frames N``):

- **per graph**: the inputs the orchestrator fed to each graph on every frame (recorded with
  ``Runtime.step(trace=...)`` on the ONNX run) are fed to both backends; the report gives the
  max absolute difference of every output;
- **end to end**: the same frames run through ``Runtime(backend=TorchBackend)`` and
  ``Runtime()`` (onnxruntime), each keeping its own state; the report gives, per frame,
  whether the reported track ids are equal and the max differences of box centres,
  forecasts and plans (metres), and the fraction of equal occupancy cells.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import yaw_to_quat
from uniad.graph_spec import GRAPHS
from uniad.runtime.backend import Backend
from uniad.runtime.orchestrator import Frame, Runtime
from uniad.wire import rle_decode


def max_abs_diff(a: np.ndarray, b: np.ndarray) -> float:
    """Max |a - b| (0.0 for empty arrays); int arrays compare exactly."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"shape mismatch {a.shape} vs {b.shape}")
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))


def graph_parity(
    traces: Iterable[dict[str, dict[str, dict[str, np.ndarray]]]],
    reference: Backend,
    other: Backend,
) -> dict[str, dict[str, dict[str, float]]]:
    """``{graph: {output: {"max_abs_diff", "max_abs_ref"}}}`` over all recorded frames, both
    backends fed the same inputs (``max_abs_ref``: the reference output's largest magnitude,
    to judge the difference against)."""
    worst: dict[str, dict[str, dict[str, float]]] = {}
    for trace in traces:
        for graph, io in trace.items():
            if graph not in GRAPHS:  # the runtime's own stages (prepare, tracker)
                continue
            a = reference.run(graph, io["inputs"])
            b = other.run(graph, io["inputs"])
            w = worst.setdefault(graph, {})
            for name in a:
                e = w.setdefault(name, {"max_abs_diff": 0.0, "max_abs_ref": 0.0})
                e["max_abs_diff"] = max(e["max_abs_diff"], max_abs_diff(a[name], b[name]))
                ref = np.abs(np.asarray(a[name], np.float64))
                e["max_abs_ref"] = max(e["max_abs_ref"], float(ref.max()) if ref.size else 0.0)
    return worst


def _xy(items: list[dict[str, Any]], key: str) -> np.ndarray:
    return np.asarray([it[key] for it in items], dtype=np.float64)


def result_parity(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Compare two results of the same frame: ids, centres, forecasts, plan, occupancy."""
    ids_a = [t["id"] for t in a["tracks"]]
    ids_b = [t["id"] for t in b["tracks"]]
    same = ids_a == ids_b
    out: dict[str, Any] = {"same_track_ids": same, "num_tracks": len(ids_a)}
    if same:
        out["center_max_m"] = max_abs_diff(_xy(a["tracks"], "center"), _xy(b["tracks"], "center"))
        fa = np.asarray([[m["trajectory"] for m in f["modes"]] for f in a["forecasts"]])
        fb = np.asarray([[m["trajectory"] for m in f["modes"]] for f in b["forecasts"]])
        out["forecast_max_m"] = max_abs_diff(fa, fb)
    out["plan_max_m"] = max_abs_diff(
        np.asarray(a["plan"]["trajectory"]), np.asarray(b["plan"]["trajectory"])
    )
    out["plan_raw_max_m"] = max_abs_diff(
        np.asarray(a["plan"]["trajectory_raw"]), np.asarray(b["plan"]["trajectory_raw"])
    )
    if a.get("occupancy") is not None and b.get("occupancy") is not None:
        oa = rle_decode(a["occupancy"]["data"], a["occupancy"]["shape"])
        ob = rle_decode(b["occupancy"]["data"], b["occupancy"]["shape"])
        out["occupancy_equal_fraction"] = float((oa == ob).mean())
        out["occupied_cells"] = int(oa.sum())
    return out


def run_stream(
    rt: Runtime, frames: Sequence[Frame], calibration: Any, trace: bool = False
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Step ``frames`` through one stream; returns (results, per-frame traces or [])."""
    state = rt.new_state(calibration)
    results, traces = [], []
    for f in frames:
        tr: dict[str, Any] | None = {} if trace else None
        state, res = rt.step(state, f, include_map=True, trace=tr)
        results.append(res)
        if tr is not None:
            traces.append(tr)
    return results, traces


def compare_runs(
    onnx_rt: Runtime, torch_rt: Runtime, frames: Sequence[Frame], calibration: Any
) -> dict[str, Any]:
    """End-to-end and per-graph parity of two runtimes over one stream of ``frames``."""
    res_o, traces = run_stream(onnx_rt, frames, calibration, trace=True)
    res_t, _ = run_stream(torch_rt, frames, calibration)
    per_frame = [result_parity(t, o) for t, o in zip(res_t, res_o, strict=True)]
    per_graph = graph_parity(traces, torch_rt.backend, onnx_rt.backend)

    def worst(key: str, fn: Any = max) -> Any:
        vals = [p[key] for p in per_frame if key in p]
        return fn(vals) if vals else None

    summary = {
        "frames": len(frames),
        "same_track_ids_all_frames": all(p["same_track_ids"] for p in per_frame),
        "tracks_per_frame": [p["num_tracks"] for p in per_frame],
        "center_max_m": worst("center_max_m"),
        "forecast_max_m": worst("forecast_max_m"),
        "plan_max_m": worst("plan_max_m"),
        "plan_raw_max_m": worst("plan_raw_max_m"),
        "occupancy_equal_fraction_min": worst("occupancy_equal_fraction", min),
        "per_graph_max_abs_diff": {
            g: max(e["max_abs_diff"] for e in v.values()) for g, v in per_graph.items()
        },
    }
    return {
        "summary": summary,
        "per_frame": per_frame,
        "per_graph": per_graph,
        "results_torch": res_t,
        "results_onnx": res_o,
    }


def synthetic_frames(
    n: int, image_size_wh: tuple[int, int] = (224, 128), seed: int = 0
) -> list[Frame]:
    """``n`` frames of a stream without a dataset: smooth random images that change slowly,
    the default rig, the ego driving 2.5 m per 0.5 s along +x with a slight turn."""
    rng = np.random.default_rng(seed)
    w, h = image_size_wh
    base = {
        c: rng.integers(0, 255, (h // 8 + 1, w // 8 + 1, 3)).astype(np.float32) for c in CAMERAS
    }
    frames = []
    for i in range(n):
        images = {}
        for c in CAMERAS:
            noise = rng.normal(0.0, 12.0, base[c].shape)
            small = np.clip(base[c] + noise, 0, 255).astype(np.uint8)
            images[c] = np.asarray(
                np.kron(small, np.ones((8, 8, 1)))[:h, :w], dtype=np.uint8
            ).copy()
        yaw = 0.02 * i
        frames.append(
            Frame(
                images=images,
                timestamp_us=1_600_000_000_000_000 + i * 500_000,
                command=("straight", "left", "right")[i % 3],
                ego_translation=[2.5 * i, 0.05 * i * i, 0.0],
                ego_rotation=yaw_to_quat(yaw),
                scene="synthetic",
            )
        )
    return frames


def synthetic_parity(
    models_dir: str | Path, torch_backend: Backend, frames: int = 10, threads: int | None = None
) -> dict[str, Any]:
    """``uniad export --parity-frames``: compare_runs over ``synthetic_frames(frames)``."""
    onnx_rt = Runtime(models_dir, threads=threads, precision="fp32")  # the export, not bf16
    torch_rt = Runtime(models_dir, backend=torch_backend)
    calib = {k: v.to_json() for k, v in default_rig((224, 128)).items()}
    report = compare_runs(onnx_rt, torch_rt, synthetic_frames(frames), calib)
    report.pop("results_torch")
    report.pop("results_onnx")
    return report

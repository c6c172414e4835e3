"""int8 variant of an export: the same graphs with int8 convolutions and matrix products.

The quantized graphs use standard ONNX operators only (``QuantizeLinear``, ``DequantizeLinear``,
``DynamicQuantizeLinear``, ``MatMulInteger``), so the runtime serves them unchanged; onnxruntime
fuses the quantize / dequantize pairs into its int8 kernels (VNNI / AMX on this project's build
machine) when it loads them. Two schemes, chosen per operator type:

* ``Conv``: static QDQ: int8 weights per output channel (symmetric), uint8 activations whose
  ranges (MinMax) are calibrated on the inputs each graph sees when real frames run through the
  fp32 runtime. Convolutions are where the large configs spend their time (the ResNet backbone,
  the occupancy decoder), and their activations have stable ranges.
* ``MatMul``: dynamic: int8 weights per tensor, activations quantized per call from their own
  range. Attention activations vary with the scene (agents, map elements), which a static range
  calibrated on a few frames would clip (measured on tiny: static int8 for the BEV encoder's
  MatMul products gave a relative BEV error of 0.45, against 2e-4 with the convolutions alone).

Quantization pays where the arithmetic dominates (tiny: 1.46x over fp32 end to end at 2
threads); the small ``nano`` graphs are bound by per-operator overhead, the int8 ones are not
faster and forecast worse (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from uniad.graph_spec import GRAPHS
from uniad.runtime.manifest import load_manifest, sha256_file

#: operator types that can be quantized and the scheme each gets
SCHEMES = {"Conv": "static", "MatMul": "dynamic"}


def record_graph_inputs(
    models_dir: str | Path,
    calibration: dict[str, Any],
    frames: Iterable[Any],
    threads: int | None = None,
) -> dict[str, list[dict[str, np.ndarray]]]:
    """Run ``frames`` (``uniad.frame.Frame``) through the fp32 runtime as one stream and
    return, per graph, the inputs it was called with (one dict per call)."""
    from uniad.runtime.orchestrator import Runtime

    rt = Runtime(models_dir, threads=threads, overlap=False, precision="fp32")
    seen: dict[str, list[dict[str, np.ndarray]]] = {g: [] for g in GRAPHS}
    run = rt.backend.run

    def recording_run(graph: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        seen[graph].append({k: np.array(v, copy=True) for k, v in inputs.items()})
        return run(graph, inputs)

    rt.backend.run = recording_run  # type: ignore[method-assign]
    state = rt.new_state(calibration)
    for fr in frames:
        state, _ = rt.step(state, fr)
    return seen


class _Reader:
    """onnxruntime.quantization CalibrationDataReader over recorded feeds."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self._it = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:  # pragma: no cover - only some calibrators call it
        pass


def _op_types(path: Path) -> set[str]:
    import onnx

    return {n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node}


def _typed_feeds(path: Path, feeds: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """The recorded feeds cast to the graph's declared input types."""
    import onnx
    from onnx import helper

    m = onnx.load(str(path), load_external_data=False)
    types = {
        i.name: helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type) for i in m.graph.input
    }
    return [{k: np.asarray(v, dtype=types[k]) for k, v in f.items() if k in types} for f in feeds]


def quantize_graph(
    src: Path, dst: Path, feeds: list[dict[str, np.ndarray]], ops: Iterable[str]
) -> list[str]:
    """Quantize one ONNX file; returns the operator types it quantized (others are copied)."""
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    present = _op_types(src)
    todo = [op for op in ops if op in present]
    if not todo:
        shutil.copyfile(src, dst)
        return []
    with tempfile.TemporaryDirectory(prefix="uniad-quant-") as tmp:
        # onnxruntime's recommended pre-processing: its graph optimisations (e.g. batch-norm
        # folded into the convolution) before the quantize / dequantize pairs are placed, so
        # the int8 kernels see the fused operators
        cur = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(cur), skip_symbolic_shape=True)
        if "Conv" in todo:
            if not feeds:
                raise ValueError(f"{src.name}: no calibration inputs were recorded")
            out = Path(tmp) / "static.onnx"
            quantize_static(
                str(cur),
                str(out),
                _Reader(_typed_feeds(src, feeds)),
                quant_format=QuantFormat.QDQ,
                op_types_to_quantize=["Conv"],
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.MinMax,
                extra_options={"WeightSymmetric": True, "ActivationSymmetric": False},
            )
            cur = out
        if "MatMul" in todo:
            out = Path(tmp) / "dynamic.onnx"
            quantize_dynamic(
                str(cur), str(out), op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8
            )
            cur = out
        shutil.copyfile(cur, dst)
    return todo


def quantize_export(
    src_dir: str | Path,
    out_dir: str | Path,
    calibration: dict[str, Any],
    frames: list[Any],
    ops: Iterable[str] = ("Conv", "MatMul"),
    threads: int | None = None,
    progress: bool = True,
    describe_frames: str = "",
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Write the int8 variant of the export in ``src_dir`` to ``out_dir``; returns its manifest.

    ``calibration`` and ``frames`` (``uniad.frame.Frame``) are one stream of real frames
    whose graph inputs calibrate the static ranges; ``ops`` picks the operator types (keys of
    ``SCHEMES``). The manifest is the source's with new file hashes, a new model version and a
    ``precision`` block naming what was quantized and how.
    """
    from uniad.export.manifest import content_version, write_manifest

    ops = list(ops)
    bad = [op for op in ops if op not in SCHEMES]
    if bad:
        raise ValueError(f"cannot quantize {bad}; supported operator types: {sorted(SCHEMES)}")
    src, out = Path(src_dir), Path(out_dir)
    if src.resolve() == out.resolve():
        raise ValueError("the int8 export needs its own directory (--out differs from --models)")
    manifest = load_manifest(src)
    source_version = manifest["model"]["version"]
    out.mkdir(parents=True, exist_ok=True)
    feeds = record_graph_inputs(src, calibration, frames, threads)
    done: dict[str, list[str]] = {}
    for name in tqdm(GRAPHS, desc="quantizing graphs", unit="graph", disable=not progress):
        g = manifest["graphs"][name]
        dst = out / g["file"]
        done[name] = quantize_graph(src / g["file"], dst, feeds[name], ops)
        g["sha256"] = sha256_file(dst)
        g["size_bytes"] = dst.stat().st_size
        if log:
            log(f"  {g['file']:<22} {g['size_bytes'] / 1e6:9.2f} MB  int8: {done[name] or '-'}")
    manifest["model"]["version"] = content_version(manifest["graphs"])
    manifest["precision"] = {
        "name": "int8",
        "source_model_version": source_version,
        "schemes": {op: SCHEMES[op] for op in ops},
        "graphs": done,
        "calibration": {"frames": len(frames), "data": describe_frames},
        "weights": "int8 (Conv per output channel, MatMul per tensor), symmetric",
        "activations": "uint8 (Conv: MinMax-calibrated static ranges; MatMul: per call)",
    }
    write_manifest(out, manifest)
    return manifest

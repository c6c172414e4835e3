"""What the machine is and what it can do: CPU facts and measured matmul peaks.

The peaks are what the achieved GFLOP/s of each module is compared against. fp32 and bf16 are
measured with torch's CPU matmul (oneDNN, AMX for bf16 where the CPU has it), int8 with an
onnxruntime ``MatMulInteger`` graph (VNNI / AMX-int8 kernels where present) and fp32 with
onnxruntime ``MatMul`` too, since onnxruntime is what the service runs: on the CPU provider and
on the provider under test (OpenVINO: fp32 and its bf16 hint).
"""

from __future__ import annotations

import os
import platform
import resource
import time
from typing import Any

import numpy as np


def cpu_info() -> dict[str, Any]:
    """CPU model, core count, ISA extensions that matter for inference."""
    model, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and model in ("", "unknown", platform.machine()):
                    model = line.split(":", 1)[1].strip()
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    isa = [
        f
        for f in (
            "avx2",
            "avx512f",
            "avx512_vnni",
            "avx512_bf16",
            "amx_bf16",
            "amx_int8",
            "amx_tile",
        )
        if f in flags
    ]
    mem_gib = None
    try:
        with open("/proc/meminfo") as f:
            mem_gib = round(int(f.readline().split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return {
        "cpu": model,
        "machine": platform.machine(),
        "logical_cores": os.cpu_count(),
        "affinity_cores": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else None,
        "memory_gib": mem_gib,
        "isa": isa,
        "python": platform.python_version(),
        "os": platform.platform(),
    }


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _time_best(fn, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _one_graph_session(
    graph: Any, threads: int | None, provider: str = "cpu", precision: str = "fp32"
) -> Any:
    """An onnxruntime session over a small ``onnx.helper`` graph (opset 17) on ``provider``
    (``uniad.runtime.providers``: "cpu" or "openvino", whose bf16 ``precision`` it honours)."""
    import onnxruntime as ort
    from onnx import helper

    from uniad.runtime.providers import session_providers

    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = threads
    return ort.InferenceSession(
        m.SerializeToString(), so, providers=session_providers(provider, threads, precision)
    )


def _with_relu(node: Any, out: str) -> list[Any]:
    """``node`` then a Relu into ``out``: onnxruntime's OpenVINO provider leaves a graph of a
    single node to the CPU provider, so the timed graphs get a second (cheap) node."""
    from onnx import helper

    node.output[0] = f"{out}_pre"
    return [node, helper.make_node("Relu", [f"{out}_pre"], [out])]


def _relu_first(node: Any, index: int = 0) -> list[Any]:
    """A Relu on input ``index`` of ``node``, then ``node``: OpenVINO also leaves a GridSample
    that reads a graph input directly to the CPU provider (a Relu after it is not enough)."""
    from onnx import helper

    src = node.input[index]
    node.input[index] = f"{src}_relu"
    return [helper.make_node("Relu", [src], [f"{src}_relu"]), node]


#: Longest time one matmul of a torch peak measurement may take, seconds. A dtype without
#: hardware support (bf16 on a CPU without AVX512-BF16 or AMX: well under 1 GFLOP/s, where one
#: 2048^3 matmul takes over a minute) is measured on a smaller square matrix instead. Such a
#: path runs a smaller matrix at least as fast (AMD EPYC, 1 thread, torch bf16: 0.8-1.0 GFLOP/s
#: at 256-448, 0.55 at 1024, about 0.2 at 2048), so the figure is still its best rate.
PEAK_MATMUL_BUDGET_S = 1.0
#: Size of the probe matmul that predicts the time of the full one, and the smallest size used.
PEAK_MATMUL_MIN_N = 256


def peak_matmul_size(n: int, probe_gflops: float, budget_s: float = PEAK_MATMUL_BUDGET_S) -> int:
    """The size (multiple of 64, ``PEAK_MATMUL_MIN_N`` .. ``n``) of the square matmul a peak is
    measured on: ``n`` where one ``n x n x n`` matmul at ``probe_gflops`` takes at most
    ``budget_s``, else the largest size that does."""
    if probe_gflops <= 0 or 2.0 * n**3 / (probe_gflops * 1e9) <= budget_s:
        return n
    fit = int((budget_s * probe_gflops * 1e9 / 2.0) ** (1.0 / 3.0))
    return max(PEAK_MATMUL_MIN_N, min(n, fit // 64 * 64))


def torch_matmul_peak(
    dtype: str, n: int = 2048, threads: int | None = None, repeats: int = 5
) -> float | None:
    """GFLOP/s of an n x n x n torch CPU matmul in ``dtype`` ("float32" or "bfloat16"); a
    ``PEAK_MATMUL_MIN_N`` matmul first predicts its time, and a dtype too slow for ``n`` within
    ``PEAK_MATMUL_BUDGET_S`` is measured at the size ``peak_matmul_size`` picks."""
    try:
        import torch
    except ImportError:
        return None
    if threads:
        torch.set_num_threads(threads)
    dt = getattr(torch, dtype)
    m = min(n, PEAK_MATMUL_MIN_N)
    pa, pb = torch.randn(m, m).to(dt), torch.randn(m, m).to(dt)
    probe = _time_best(lambda: pa @ pb, 1)
    n = peak_matmul_size(n, 2.0 * m**3 / probe / 1e9 if probe > 0 else 0.0)
    a = torch.randn(n, n).to(dt)
    b = torch.randn(n, n).to(dt)
    sec = _time_best(lambda: a @ b, repeats)
    return 2.0 * n**3 / sec / 1e9


def ort_matmul_peak(
    kind: str,
    n: int = 1024,
    threads: int | None = None,
    repeats: int = 5,
    provider: str = "cpu",
    precision: str = "fp32",
) -> float | None:
    """GFLOP/s (int8: GOP/s) of an onnxruntime MatMul ("float32") or MatMulInteger ("int8")
    on ``provider`` (``precision`` "bf16": OpenVINO's bf16 inference hint on the fp32 graph)."""
    try:
        import onnx
        import onnxruntime  # noqa: F401 - None below when it is missing
        from onnx import TensorProto, helper
    except ImportError:
        return None
    if kind == "int8":
        a_t, b_t, out_t, op = (
            TensorProto.UINT8,
            TensorProto.INT8,
            TensorProto.INT32,
            "MatMulInteger",
        )
        a = np.random.randint(0, 255, (n, n), dtype=np.uint8)
        b = np.random.randint(-127, 127, (n, n), dtype=np.int8)
        nodes = [helper.make_node(op, ["a", "b"], ["y"])]
    else:
        a_t = b_t = out_t = TensorProto.FLOAT
        op = "MatMul"
        a = np.random.randn(n, n).astype(np.float32)
        b = np.random.randn(n, n).astype(np.float32)
        nodes = _with_relu(helper.make_node(op, ["a", "b"], ["y"]), "y")
    graph = helper.make_graph(
        nodes,
        "peak",
        [
            helper.make_tensor_value_info("a", a_t, [n, n]),
            helper.make_tensor_value_info("b", b_t, [n, n]),
        ],
        [helper.make_tensor_value_info("y", out_t, [n, n])],
    )
    sess = _one_graph_session(graph, threads, provider, precision)
    sec = _time_best(lambda: sess.run(None, {"a": a, "b": b}), repeats)
    del onnx
    return 2.0 * n**3 / sec / 1e9


def measure_peaks(threads: int | None = None, provider: str = "cpu") -> dict[str, float | None]:
    """Measured matmul peaks of this machine, GFLOP/s (int8 in GOP/s): torch, onnxruntime's CPU
    provider and, when ``provider`` is another, that provider in fp32 and bf16."""
    out = {
        "torch_fp32_gflops": _round(torch_matmul_peak("float32", threads=threads)),
        "torch_bf16_gflops": _round(torch_matmul_peak("bfloat16", threads=threads)),
        "ort_fp32_gflops": _round(ort_matmul_peak("float32", threads=threads)),
        "ort_int8_gops": _round(ort_matmul_peak("int8", threads=threads)),
    }
    if provider != "cpu":
        for prec in ("fp32", "bf16"):
            out[f"ort_{provider}_{prec}_gflops"] = _round(
                ort_matmul_peak("float32", threads=threads, provider=provider, precision=prec)
            )
    return out


def fp32_peak(peaks: dict[str, float | None]) -> float | None:
    """The highest fp32 matmul rate measured in ``peaks`` (any library): the machine's limit
    that the latency floor of ``uniad.bench.report`` is computed at."""
    vals = [v for k, v in peaks.items() if "fp32" in k and v]
    return max(vals) if vals else None


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 1)


#: The nano temporal self-attention's sampling: (B*nH*queues, Dh, H, W) values, (.., P, Q, 2) grid.
GRID_SAMPLE_SHAPE = {"value": (8, 16, 50, 50), "grid": (8, 4, 2500, 2)}


def grid_sample_ms(
    threads: int | None = None, repeats: int = 10, provider: str = "cpu"
) -> dict[str, float | None]:
    """Best-of time (ms) of one bilinear grid sample of ``GRID_SAMPLE_SHAPE``: torch
    ``F.grid_sample`` and an onnxruntime ``GridSample`` graph on the CPU provider and, when
    ``provider`` is another, on that one too (key ``onnxruntime_<provider>``); the deformable
    attention of every graph is built on it, so it bounds what onnxruntime can gain over torch
    there. The graph is Relu + GridSample (see ``_relu_first``)."""
    rng = np.random.default_rng(0)
    value = rng.standard_normal(GRID_SAMPLE_SHAPE["value"]).astype(np.float32)
    grid = (rng.random(GRID_SAMPLE_SHAPE["grid"]) * 2.0 - 1.0).astype(np.float32)
    out: dict[str, float | None] = {"torch": None, "onnxruntime": None}
    try:
        import torch
        import torch.nn.functional as F

        if threads:
            torch.set_num_threads(threads)
        v, g = torch.from_numpy(value), torch.from_numpy(grid)
        out["torch"] = 1000.0 * _time_best(
            lambda: F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False),
            repeats,
        )
    except ImportError:
        pass
    try:
        import onnxruntime  # noqa: F401 - None below when it is missing
        from onnx import TensorProto, helper
    except ImportError:
        return out
    n, c, h, w = value.shape
    _, p, q, _ = grid.shape
    node = helper.make_node(
        "GridSample", ["v", "g"], ["y"], mode="bilinear", padding_mode="zeros", align_corners=0
    )
    graph = helper.make_graph(
        _relu_first(node),  # the values through a Relu: the sampling pattern is the same
        "grid_sample",
        [
            helper.make_tensor_value_info("v", TensorProto.FLOAT, list(value.shape)),
            helper.make_tensor_value_info("g", TensorProto.FLOAT, list(grid.shape)),
        ],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, c, p, q])],
    )
    runs = [("onnxruntime", "cpu")] + (
        [(f"onnxruntime_{provider}", provider)] if provider != "cpu" else []
    )
    for key, prov in runs:
        sess = _one_graph_session(graph, threads, prov)
        out[key] = 1000.0 * _time_best(lambda s=sess: s.run(None, {"v": value, "g": grid}), repeats)
    return {k: _round(v) if v is None else round(v, 2) for k, v in out.items()}

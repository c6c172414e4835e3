"""How a runtime runs one task graph: the ``Backend`` interface and the onnxruntime backend.

A backend maps ``(graph, {input name: array})`` to ``{output name: array}`` with the names and
shapes of ``uniad.graph_spec``. ``OnnxBackend`` is what is served; the torch backend of
``uniad.export.torch_backend`` has the same interface (parity checks, the benchmark's eager side).
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from uniad.graph_spec import GRAPHS
from uniad.runtime.manifest import ManifestError
from uniad.runtime.providers import (
    check_precision,
    default_provider,
    disabled_optimizers,
    graph_precisions,
    session_providers,
)


class Backend(Protocol):
    """Runs one task graph: ``run(graph, {input name: array}) -> {output name: array}``.

    Inputs and outputs are named and shaped as in ``uniad.graph_spec`` (batch 1, float32
    unless marked int64).
    """

    def run(self, graph: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...


#: Graphs that run beside another one with ``overlap``: ``map`` beside ``track`` and
#: ``track_update``, ``planner`` beside ``occ`` (which runs on alone after the short planner).
SIDE_BY_SIDE = ("track", "track_update", "map", "planner")
#: ``Runtime._run`` bound to a step: (graph, inputs) -> outputs
RunGraph = Callable[[str, dict[str, np.ndarray]], dict[str, np.ndarray]]
#: ``Runtime._submit`` bound to a step: (graph, inputs) -> a call that returns the outputs
SubmitGraph = Callable[[str, dict[str, np.ndarray]], Callable[[], dict[str, np.ndarray]]]


def freeze_heap() -> int:
    """Collect garbage, then move every object alive now into the cyclic collector's permanent
    generation (``gc.freeze``); returns how many. Called once the models are loaded (``uniad
    serve``) and after the benchmark's warm-up (both backends): a full collection walks every
    tracked object, and with the runtime's ~110 000 of them it paused a frame by 20 ms (measured
    on nano: one such pause in 80 frames, the p99 57 ms against a p50 of 43; frozen: 0.1 ms,
    p99 46). Objects made later are collected as usual; frozen ones are still freed by
    reference counting."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def overlap_threads(threads: int) -> dict[str, int]:
    """Per-graph intra-op threads for the overlapped runtime: half of ``threads`` for each of
    the graphs that run side by side, so two of them do not oversubscribe the cores.

    Measured on the build machine (nano graphs, 2 threads, scratch script): ``track`` beside
    ``map`` took 11.1 ms at one thread each against 15.7 ms at two each (20.2 one after the
    other); ``occ`` beside ``planner`` 24.4 ms either way.
    """
    half = max(1, threads // 2)
    return {g: half for g in SIDE_BY_SIDE}


class OnnxBackend:
    """One onnxruntime ``InferenceSession`` per graph of an exported model directory.

    ``threads`` sets the intra-op thread count of every session (None: onnxruntime's default,
    all cores), ``graph_threads`` overrides it per graph (``{"map": 1}``); ``provider`` the
    execution provider (``uniad.runtime.providers``: "auto", "cpu", "openvino") and ``precision``
    ("auto": each graph at the export's ``runtime.graph_precision`` where it applies, else fp32;
    "fp32"; or "bf16" with openvino; ``uniad.runtime.providers.graph_precisions``).
    ``memory_arena=False`` turns off onnxruntime's CPU arena and memory pattern: the peak memory
    is then the graph's true peak (the arena can round a large request up to the next power of
    two), at about 5 % more latency on nano; meant for the large configs.
    """

    name = "onnxruntime"

    def __init__(
        self,
        models_dir: str | Path,
        manifest: dict[str, Any],
        threads: int | None = None,
        provider: str | None = None,
        memory_arena: bool = True,
        graph_threads: Mapping[str, int] | None = None,
        precision: str = "auto",
    ) -> None:
        import onnxruntime as ort

        self.provider = default_provider(manifest, provider)
        self.precision = check_precision(self.provider, precision)
        #: what each graph runs at ("auto": the manifest's choice where it applies)
        self.graph_precision = graph_precisions(manifest, self.provider, self.precision, GRAPHS)
        self.models_dir = Path(models_dir)
        self.sessions: dict[str, Any] = {}
        self.output_names: dict[str, list[str]] = {}
        self.input_names: dict[str, list[str]] = {}
        self.input_dtypes: dict[str, dict[str, np.dtype]] = {}
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        opts.enable_cpu_mem_arena = memory_arena
        opts.enable_mem_pattern = memory_arena
        # Seven sessions run one after another; spinning worker threads of the session that
        # just finished would steal the cores from the next one (measured: 2 threads were
        # slower than 1 with spinning on), so idle workers sleep instead.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        unknown = sorted(set(graph_threads or {}) - set(GRAPHS))
        if unknown:
            raise ValueError(f"graph_threads names unknown graphs {unknown}; graphs: {GRAPHS}")
        self.graph_threads: dict[str, int | None] = {}
        for name in GRAPHS:
            g = manifest["graphs"][name]
            path = self.models_dir / g["file"]
            n = (graph_threads or {}).get(name, threads)
            if n is not None and n < 1:
                raise ValueError(f"graph_threads[{name!r}] must be >= 1, got {n}")
            self.graph_threads[name] = n
            opts.intra_op_num_threads = int(n) if n is not None else 0  # 0: onnxruntime's default
            try:
                sess = ort.InferenceSession(
                    str(path),
                    sess_options=opts,
                    providers=session_providers(self.provider, n, self.graph_precision[name]),
                    disabled_optimizers=disabled_optimizers(manifest),
                )
            except Exception as e:  # noqa: BLE001 - onnxruntime raises several types
                raise ManifestError(
                    f"onnxruntime ({self.provider} provider) cannot load graph {name!r} from "
                    f"{path}: {e}"
                ) from None
            ins = [i.name for i in sess.get_inputs()]
            outs = [o.name for o in sess.get_outputs()]
            want_in = [e["name"] for e in g["inputs"]]
            want_out = [e["name"] for e in g["outputs"]]
            if sorted(ins) != sorted(want_in) or outs != want_out:
                raise ManifestError(
                    f"{path}: the ONNX graph has inputs {ins} / outputs {outs}, the manifest says "
                    f"{want_in} / {want_out}; re-export the model"
                )
            self.sessions[name] = sess
            self.input_names[name] = ins
            self.output_names[name] = outs
            self.input_dtypes[name] = {e["name"]: np.dtype(e["dtype"]) for e in g["inputs"]}

    def run(
        self, graph: str, inputs: dict[str, np.ndarray], outputs: list[str] | None = None
    ) -> dict[str, np.ndarray]:
        """``outputs``: fetch only these (default all; an official model's image features
        are fetched only for a trace)."""
        dtypes = self.input_dtypes[graph]
        feeds = {n: np.asarray(inputs[n], dtype=dtypes[n]) for n in self.input_names[graph]}
        names = self.output_names[graph] if outputs is None else outputs
        outs = self.sessions[graph].run(names, feeds)
        return dict(zip(names, outs, strict=True))

"""The PyTorch backend of the runtime: runs ``model/graphs.py`` modules with the Backend interface.

``TorchBackend.run(graph, {input name: np.ndarray}) -> {output name: np.ndarray}`` is the same
call as ``uniad.runtime.backend.OnnxBackend.run``, so ``Runtime(models_dir, backend=TorchBackend...)``
runs the PyTorch model (eval mode, no grad) through exactly the orchestration that serves the
ONNX graphs. Used by the parity checks and the torch side of ``uniad bench``; ``precision="bf16"``
runs it under CPU autocast (``torch.autocast("cpu", dtype=torch.bfloat16)``: matmuls and
convolutions in bf16, AMX where the CPU has it), the eager counterpart of OpenVINO's bf16 hint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from uniad.graph_spec import GRAPHS, graph_specs


class TorchBackend:
    """One eval-mode ``nn.Module`` per task graph (``uniad.model.graphs.build_graphs``).

    ``config`` is the model's config dict (``UniADConfig.to_dict()``); the runtime checks it
    against the manifest. ``threads`` sets ``torch.set_num_threads`` when given. ``precision``:
    "fp32" or "bf16" (autocast; outputs still come back as float32 arrays).
    """

    name = "torch"
    PRECISIONS = ("fp32", "bf16")

    def __init__(
        self,
        graphs: dict[str, torch.nn.Module],
        config: dict[str, Any],
        threads: int | None = None,
        precision: str = "fp32",
    ) -> None:
        missing = [g for g in GRAPHS if g not in graphs]
        if missing:
            raise ValueError(f"torch backend lacks graphs {missing}")
        if precision not in self.PRECISIONS:
            raise ValueError(
                f"torch backend precision {precision!r} is not one of {list(self.PRECISIONS)}"
            )
        self.precision = precision
        self.graphs = {k: m.eval() for k, m in graphs.items()}
        self.config = config
        self.specs = graph_specs(config)
        if threads is not None:
            torch.set_num_threads(int(threads))

    @classmethod
    def from_model(
        cls, model: torch.nn.Module, cfg: Any, threads: int | None = None
    ) -> TorchBackend:
        """Wrap an assembled model (``uniad.model.uniad.build_uniad``) and its UniADConfig."""
        from uniad.model.graphs import build_graphs

        model.eval()
        return cls(build_graphs(model), cfg.to_dict(), threads)

    @classmethod
    def from_checkpoint(cls, path: str | Path, threads: int | None = None) -> TorchBackend:
        """Load a training checkpoint (``uniad.model.checkpoint.load_checkpoint``) and wrap it."""
        from uniad.model.checkpoint import load_model

        model, cfg, _ = load_model(checkpoint=Path(path))
        return cls.from_model(model, cfg, threads)

    def with_precision(self, precision: str) -> TorchBackend:
        """The same modules (shared weights, no copy) run at another ``precision``."""
        return TorchBackend(self.graphs, self.config, None, precision)

    def run(self, graph: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        spec = self.specs[graph]
        args = [torch.from_numpy(np.ascontiguousarray(inputs[n])) for n, _, _ in spec["inputs"]]
        with (
            torch.inference_mode(),
            torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "bf16"),
        ):
            out = self.graphs[graph](*args)
        if isinstance(out, torch.Tensor):
            out = (out,)
        names = [n for n, _, _ in spec["outputs"]]
        if len(out) != len(names):
            raise ValueError(
                f"graph {graph!r} returned {len(out)} outputs, the contract has {names}"
            )
        return {n: _numpy(o) for n, o in zip(names, out, strict=True)}


def _numpy(t: torch.Tensor) -> np.ndarray:
    """An output as the ONNX graph gives it: float32 where autocast left bf16."""
    t = t.detach().cpu()
    return (t.float() if t.dtype == torch.bfloat16 else t).numpy()

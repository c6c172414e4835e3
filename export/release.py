"""``uniad release``: ship a trained checkpoint as a bundled model (ONNX graphs + manifest + a
stripped checkpoint)::

    uniad release --checkpoint CKPT --out models/uniad-nano

The shipped ``checkpoint.pt`` keeps the config, the weights and the training record (settings,
progress, data info) but not the optimizer state, so the bundled model stays small; it is what
``uniad bench`` uses for the PyTorch eager side of its comparison.

``sca_max_queries`` (default: the value of the current ``uniad.model.config`` for the
checkpoint's config name) sets the inference-only ``bev.sca_max_queries`` of the shipped model:
it changes which BEV queries the spatial cross-attention computes, not the weights, so a
checkpoint trained before the field existed ships with the current deployment setting.

``bf16_graphs`` (default: the config's, ``uniad.export.exporter.DEFAULT_BF16_GRAPHS``; ``()``
for no graph) writes the manifest's ``runtime.graph_precision``: the graphs that the runtime's
default precision ``auto`` runs in bf16 on OpenVINO with AMX (``uniad.runtime.providers``).
Name only graphs measured to be faster in bf16 with held-out metrics that stay within the
model's own noise (the bundled nano: occ and planner, docs/RUNTIME.md).

The runtime thresholds and offsets are the exporter's defaults; pick the model's own on
calibration scenes afterwards (``uniad calibrate tracks``, then ``map`` and ``occ``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any


def release(
    checkpoint: str | Path,
    out: str | Path,
    sca_max_queries: int | None = None,
    bf16_graphs: Sequence[str] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Export ``checkpoint`` to ``out`` and write the stripped ``out/checkpoint.pt`` beside the
    graphs (module docstring); returns the manifest. Raises ``FileNotFoundError`` /
    ``ValueError`` (with the fix) for a checkpoint that cannot be loaded."""
    from uniad.export.exporter import export_model
    from uniad.model.checkpoint import load_checkpoint, load_model, save_checkpoint
    from uniad.model.config import CONFIGS

    checkpoint, out = Path(checkpoint), Path(out)
    model, cfg, info = load_model(checkpoint)
    k = sca_max_queries
    if k is None:
        k = CONFIGS[cfg.name]().bev.sca_max_queries if cfg.name in CONFIGS else 0
    cfg.bev.sca_max_queries = int(k)
    for layer in model.bev_encoder.encoder.layers:
        layer.attentions[1].max_queries = int(k)
    manifest = export_model(
        model,
        cfg,
        out,
        training=info,
        source={"checkpoint": checkpoint.name},
        progress=progress,
        bf16_graphs=bf16_graphs,
    )
    ckpt = load_checkpoint(checkpoint)  # the training record as saved, not its JSON copy
    keep = {key: ckpt[key] for key in ("train_info", "progress", "train_settings") if key in ckpt}
    save_checkpoint(out / "checkpoint.pt", model, cfg, extra=keep)
    (out / "checkpoint.pt").chmod(0o644)  # readable by the container's non-root user
    return manifest

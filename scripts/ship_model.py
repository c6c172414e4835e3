"""Ship a trained checkpoint as the bundled model: ONNX graphs + manifest + a stripped checkpoint.

    .venv/bin/python scripts/ship_model.py --checkpoint runs/nano/final.pt --out models/uniad-nano

The shipped ``checkpoint.pt`` keeps the config, the weights and the training record (settings,
progress, data info) but not the optimizer state, so the bundled model stays small; it is what
``uniad bench`` uses for the PyTorch eager side of its comparison.

``--sca-max-queries`` (default: the value in the current ``model/config.py`` for the
checkpoint's config name) sets the inference-only ``bev.sca_max_queries`` of the shipped
model: it changes which BEV queries the spatial cross-attention computes, not the weights, so a
checkpoint trained before the field existed ships with the current deployment setting.

``--bf16-graphs occ,planner`` (default: the config's, ``export.exporter.DEFAULT_BF16_GRAPHS``;
``none`` for no graph) writes the manifest's ``runtime.graph_precision``: the graphs that the
runtime's default precision ``auto`` runs in bf16 on OpenVINO with AMX (``service.providers``).
Name only graphs measured to be faster in bf16 with held-out metrics that stay within the
model's own noise (the bundled nano: occ and planner, docs/RUNTIME.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--out", default=Path("models/uniad-nano"), type=Path)
    ap.add_argument("--sca-max-queries", dest="sca_max_queries", type=int, default=None)
    ap.add_argument(
        "--bf16-graphs",
        default=None,
        help="comma-separated graphs for bf16 under precision auto, or none (default: the "
        "config's)",
    )
    args = ap.parse_args()
    from uniad.export.exporter import ExportError, export_model, parse_bf16_graphs

    try:
        bf16 = parse_bf16_graphs(args.bf16_graphs)
    except ExportError as e:
        ap.error(f"--bf16-graphs: {e}")

    from uniad.model.checkpoint import load_checkpoint, load_model, save_checkpoint
    from uniad.model.config import CONFIGS

    model, cfg, info = load_model(args.checkpoint)
    ckpt = load_checkpoint(args.checkpoint)
    k = args.sca_max_queries
    if k is None:
        k = CONFIGS[cfg.name]().bev.sca_max_queries if cfg.name in CONFIGS else 0
    cfg.bev.sca_max_queries = int(k)
    for layer in model.bev_encoder.encoder.layers:
        layer.attentions[1].max_queries = int(k)
    export_model(
        model,
        cfg,
        args.out,
        training=info,
        source={"checkpoint": args.checkpoint.name},
        bf16_graphs=bf16,
    )
    keep = {k: ckpt[k] for k in ("train_info", "progress", "train_settings") if k in ckpt}
    save_checkpoint(args.out / "checkpoint.pt", model, cfg, extra=keep)
    (args.out / "checkpoint.pt").chmod(0o644)  # readable by the container's non-root user
    size = sum(p.stat().st_size for p in args.out.iterdir() if p.is_file())
    print(f"shipped {args.checkpoint} -> {args.out} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

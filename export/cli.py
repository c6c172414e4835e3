"""``uniad export``, ``uniad quantize`` and ``uniad release``.

::

    uniad export --config NAME (--checkpoint CKPT | --random-init [--seed S]) --out DIR
                 [--image-size HxW] [--opset 17] [--simplify] [--parity-frames N]
    uniad quantize [--models DIR] --out DIR [--data ROOT] [--frames N]
    uniad release --checkpoint CKPT --out DIR [--sca-max-queries N] [--bf16-graphs G1,G2|none]
    uniad convert --official PTH --anchors PKL [--image-size HxW] --out DIR

Heavy modules (torch, onnx, the model) are imported inside the command function only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export",
        help="export the model to one ONNX graph per task + manifest.json",
        description="Export every task graph of uniad.graph_spec.GRAPHS to standard-operator "
        "ONNX (onnx.checker clean, no custom ops) and write manifest.json beside them.",
    )
    p.add_argument("--config", required=True, help="model config: nano, tiny or base")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="training checkpoint (.pt) to export")
    src.add_argument("--random-init", action="store_true", help="export seeded random weights")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-init (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--image-size",
        default=None,
        metavar="HxW",
        help="network input size, each side a multiple of 32 (default: the config's, e.g. "
        "928x1600 for base); the weights do not depend on it, a smaller size is faster and "
        "sees less",
    )
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17, default 17)")
    p.add_argument("--simplify", action="store_true", help="run onnxscript's optimizer per graph")
    p.add_argument(
        "--bf16-graphs",
        default=None,
        metavar="G1,G2|none",
        help="graphs that precision auto runs in bf16 on OpenVINO with AMX (manifest "
        "runtime.graph_precision; default: the config's, export.exporter.DEFAULT_BF16_GRAPHS)",
    )
    p.add_argument(
        "--parity-frames",
        type=int,
        default=0,
        metavar="N",
        help="after export, run N synthetic frames through torch and onnxruntime with the same "
        "orchestrator and write DIR/parity.json (0: skip)",
    )
    p.set_defaults(func=run_export)

    c = subparsers.add_parser(
        "convert",
        help="convert the official uniad_base_e2e.pth into a servable model directory",
        description="Read an official UniAD checkpoint (uniad_base_e2e.pth or the one-level "
        "seg variant) and its motion anchors, and write DIR/checkpoint.pt, one standard-operator "
        "ONNX graph per task and manifest.json; the model keeps the official conventions "
        "(docs/OFFICIAL.md). Then: uniad serve --models DIR.",
    )
    c.add_argument("--official", type=Path, required=True, help="official checkpoint (.pth)")
    c.add_argument(
        "--anchors",
        type=Path,
        required=True,
        help="official motion anchors, motion_anchor_infos_mode6.pkl "
        "({'anchors_all': [4 arrays of (6, 12, 2)]})",
    )
    c.add_argument(
        "--image-size",
        default="900x1600",
        metavar="HxW",
        help="resize the camera images to HxW before padding to a multiple of 32 (default "
        "900x1600, the official size: network input 928x1600); smaller is faster, less exact",
    )
    c.add_argument("--out", type=Path, required=True, help="output model directory")
    c.set_defaults(func=run_convert)

    q = subparsers.add_parser(
        "quantize",
        help="write the int8 variant of an export (int8 Conv and MatMul, standard ONNX ops)",
        description="Quantize an export directory to int8 (export.quantize): Conv static QDQ "
        "calibrated on real frames through the runtime, MatMul dynamic. Pays off where the "
        "arithmetic dominates (tiny: 1.46x), not on nano; see docs/BENCHMARKS.md.",
    )
    q.add_argument("--models", type=Path, help="source export (default: the bundled model)")
    q.add_argument("--out", type=Path, required=True, help="output directory")
    q.add_argument(
        "--data", help="nuScenes-format dataroot of the calibration frames (default: generate one)"
    )
    q.add_argument("--scene", help="scene of --data (default: the first)")
    q.add_argument("--frames", type=int, default=8, help="calibration frames (default 8)")
    q.add_argument(
        "--ops", default="Conv,MatMul", help="operator types to quantize (default Conv,MatMul)"
    )
    q.add_argument("--seed", type=int, default=1, help="seed of a generated calibration scene")
    q.add_argument("--threads", type=int, default=None, help="onnxruntime threads")
    q.set_defaults(func=run_quantize)

    r = subparsers.add_parser(
        "release",
        help="ship a trained checkpoint as a bundled model: graphs, manifest, stripped checkpoint",
        description="Export a training checkpoint to DIR (every task graph, manifest.json) and "
        "write DIR/checkpoint.pt without the optimizer state (config, weights and training "
        "record: what uniad bench runs eagerly). The runtime thresholds are the exporter's "
        "defaults: calibrate them next (uniad calibrate tracks, then map and occ).",
    )
    r.add_argument(
        "--checkpoint", type=Path, required=True, metavar="CKPT", help="training checkpoint (.pt)"
    )
    r.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="model directory to write (e.g. models/uniad-nano)",
    )
    r.add_argument(
        "--sca-max-queries",
        type=int,
        default=None,
        metavar="N",
        help="the inference-only bev.sca_max_queries of the shipped model: how many BEV queries "
        "the spatial cross-attention computes; changes no weight (default: the current config's "
        "value for the checkpoint's config name)",
    )
    r.add_argument(
        "--bf16-graphs",
        default=None,
        metavar="G1,G2|none",
        help="graphs that precision auto runs in bf16 on OpenVINO with AMX (manifest "
        "runtime.graph_precision); name only graphs measured faster in bf16 with held-out "
        "metrics within the model's noise (default: the config's, "
        "export.exporter.DEFAULT_BF16_GRAPHS; none: no graph)",
    )
    r.set_defaults(func=run_release)


def run_export(args: argparse.Namespace) -> int:
    from uniad.export.exporter import ExportError, export_model, parse_bf16_graphs
    from uniad.model.checkpoint import load_model

    t0 = time.perf_counter()
    try:
        hw = parse_hw(args.image_size, multiple=32) if args.image_size else None
    except ValueError as e:
        print(f"uniad export: --image-size: {e}", file=sys.stderr)
        return 2
    try:
        bf16 = parse_bf16_graphs(args.bf16_graphs)
        model, cfg, info = load_model(
            args.checkpoint, args.config, args.seed if args.random_init else 0
        )
    except (FileNotFoundError, ValueError, ExportError) as e:
        print(f"uniad export: {e}", file=sys.stderr)
        return 2
    if hw is not None and tuple(cfg.image_size_hw) != hw:
        model, cfg = with_image_size(model, cfg, hw)
    source = {
        "checkpoint": str(args.checkpoint) if args.checkpoint else None,
        "random_init_seed": args.seed if args.random_init else None,
    }
    manifest = export_model(
        model,
        cfg,
        args.out,
        opset=args.opset,
        simplify=args.simplify,
        training=info,
        source=source,
        bf16_graphs=bf16,
    )
    total = sum(g["size_bytes"] for g in manifest["graphs"].values())
    print(
        f"exported {manifest['model']['name']} {manifest['model']['version']}: "
        f"{len(manifest['graphs'])} graphs, {total / 1e6:.1f} MB, "
        f"{time.perf_counter() - t0:.1f} s -> {args.out}"
    )
    for g in manifest["graphs"].values():
        print(f"  {g['file']:<22} {g['size_bytes'] / 1e6:9.2f} MB  sha256 {g['sha256'][:12]}")
    if args.parity_frames > 0:
        from uniad.export.parity import synthetic_parity
        from uniad.export.torch_backend import TorchBackend

        report = synthetic_parity(
            args.out, TorchBackend.from_model(model, cfg), frames=args.parity_frames
        )
        (Path(args.out) / "parity.json").write_text(json.dumps(report, indent=2))
        print(json.dumps(report["summary"], indent=2))
    return 0


def run_quantize(args: argparse.Namespace) -> int:
    import tempfile

    from uniad.export.quantize import quantize_export
    from uniad.frame import scene_frames
    from uniad.runtime.manifest import ManifestError, bundled_models_dir, load_manifest
    from uniad.world.generate import open_scene

    src = args.models or bundled_models_dir()
    try:
        cfg = load_manifest(src)["config"]
    except (ManifestError, FileNotFoundError) as e:
        print(f"uniad quantize: {e}", file=sys.stderr)
        return 2
    if args.frames < 1:
        print("uniad quantize: --frames must be >= 1", file=sys.stderr)
        return 2
    hi, wi = cfg["image_size_hw"]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="uniad-quantize-") as tmp:
        ds, scene = open_scene(
            args.data, args.scene, args.frames, (int(wi), int(hi)), args.seed, Path(tmp)
        )
        cal, frames = scene_frames(ds, scene, args.frames)
        where = f"{args.data or 'generated'} {scene}" + ("" if args.data else f" seed {args.seed}")
        try:
            m = quantize_export(
                src,
                args.out,
                cal,
                frames,
                ops=[o.strip() for o in args.ops.split(",") if o.strip()],
                threads=args.threads,
                describe_frames=where,
                log=print,
            )
        except ValueError as e:
            print(f"uniad quantize: {e}", file=sys.stderr)
            return 2
    total = sum(g["size_bytes"] for g in m["graphs"].values())
    print(
        f"int8 {m['model']['name']} {m['model']['version']}: {total / 1e6:.1f} MB, "
        f"calibrated on {len(frames)} frames of {where}, {time.perf_counter() - t0:.1f} s "
        f"-> {args.out}"
    )
    return 0


def parse_hw(text: str, multiple: int = 1) -> tuple[int, int]:
    """``"HxW"`` -> (H, W) with both in [32, 4096] and multiples of ``multiple``; ValueError
    naming the expected form."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"expected HxW such as 448x800, got {text!r}") from None
    if not (32 <= h <= 4096 and 32 <= w <= 4096):
        raise ValueError(f"image size {h}x{w} out of range: each side in [32, 4096]")
    if h % multiple or w % multiple:
        up = (-(-h // multiple) * multiple, -(-w // multiple) * multiple)
        raise ValueError(
            f"image size {h}x{w}: each side must be a multiple of {multiple} (the backbone's "
            f"stride), e.g. {up[0]}x{up[1]}"
        )
    return h, w


def with_image_size(model: Any, cfg: Any, hw: tuple[int, int]) -> tuple[Any, Any]:
    """The same weights in a model built for network input ``hw`` (H, W): ``(model, cfg)``."""
    from uniad.model.uniad import build_uniad

    cfg.image_size_hw = (int(hw[0]), int(hw[1]))
    resized = build_uniad(cfg)
    resized.load_state_dict(model.state_dict())
    resized.eval()
    return resized, cfg


def run_convert(args: argparse.Namespace) -> int:
    from uniad.export.official import ConvertError, convert

    t0 = time.perf_counter()
    try:
        hw = parse_hw(args.image_size)
    except ValueError as e:
        print(f"uniad convert: --image-size: {e}", file=sys.stderr)
        return 2
    try:
        manifest = convert(args.official, args.anchors, args.out, hw)
    except ConvertError as e:
        print(f"uniad convert: {e}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in Path(args.out).iterdir() if p.is_file())
    print(
        f"converted {args.official} as {manifest['model']['name']} "
        f"{manifest['model']['version']} ({hw[0]}x{hw[1]} images, network input "
        f"{manifest['config']['image_size_hw'][0]}x{manifest['config']['image_size_hw'][1]}) "
        f"-> {args.out} ({size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s); serve it with "
        f"uniad serve --models {args.out}"
    )
    return 0


def run_release(args: argparse.Namespace) -> int:
    from uniad.export.exporter import ExportError, parse_bf16_graphs
    from uniad.export.release import release

    t0 = time.perf_counter()
    try:
        bf16 = parse_bf16_graphs(args.bf16_graphs)
    except ExportError as e:
        print(f"uniad release: --bf16-graphs: {e}", file=sys.stderr)
        return 2
    if args.sca_max_queries is not None and args.sca_max_queries < 0:
        n = args.sca_max_queries
        print(f"uniad release: --sca-max-queries must be >= 0 (got {n})", file=sys.stderr)
        return 2
    try:
        manifest = release(args.checkpoint, args.out, args.sca_max_queries, bf16)
    except (FileNotFoundError, ValueError) as e:  # a checkpoint that cannot be loaded: the fix
        print(f"uniad release: {e}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in Path(args.out).iterdir() if p.is_file())
    print(
        f"released {args.checkpoint} as {manifest['model']['name']} "
        f"{manifest['model']['version']} -> {args.out} ({size / 1e6:.1f} MB, "
        f"{time.perf_counter() - t0:.1f} s)"
    )
    return 0

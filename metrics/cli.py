"""``uniad eval``: the paper's metrics on a split, through the served runtime (docs/METRICS.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uniad.runtime.providers import add_provider_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval",
        help="replay a split through the runtime and compute the paper's metrics",
        description=(
            "Replays every scene of a split through service.runtime.Runtime (the ONNX path) and "
            "writes DIR/metrics.json, DIR/metrics.md and PNG plots of the error per horizon."
        ),
    )
    p.add_argument("--data", required=True, type=Path, help="nuScenes-format dataroot")
    p.add_argument("--split", required=True, choices=("train", "val", "all"))
    p.add_argument("--models", type=Path, default=None, help="export dir (default: bundled)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--max-scenes", type=int, default=None, help="only the first N scenes")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    add_provider_arguments(p, note=", as uniad serve")
    p.add_argument(
        "--image-noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="add Gaussian noise of SIGMA grey levels (0-255) to every camera image, rounded "
        "and clipped to uint8: how much the metrics move under an imperceptible change of the "
        "input, the yardstick for a precision change (docs/RUNTIME.md; default 0: none)",
    )
    p.add_argument("--noise-seed", type=int, default=0, help="seed of --image-noise (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from uniad.metrics.evaluate import evaluate_split, write_json
    from uniad.metrics.report import markdown_report, write_plots

    if not args.data.is_dir():
        print(
            f"error: --data {args.data} is not a directory; pass a nuScenes-format dataroot",
            file=sys.stderr,
        )
        return 2
    try:
        metrics = evaluate_split(
            args.data,
            args.split,
            args.out,
            models=args.models,
            max_scenes=args.max_scenes,
            threads=args.threads,
            provider=args.provider,
            precision=args.precision,
            progress=not args.no_progress,
            image_noise=args.image_noise,
            noise_seed=args.noise_seed,
        )
    except ValueError as e:  # DatasetError, ManifestError and bad arguments
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_json(metrics, args.out / "uniad.metrics.json")
    text = markdown_report(metrics)
    (args.out / "uniad.metrics.md").write_text(text)
    plots = write_plots(metrics, args.out)
    print(text)
    print(
        f"wrote {args.out / 'uniad.metrics.json'}, {args.out / 'uniad.metrics.md'}, "
        + ", ".join(p.name for p in plots)
    )
    return 0

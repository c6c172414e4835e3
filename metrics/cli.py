"""``uniad eval`` (the paper's metrics on a split, through the served runtime, docs/METRICS.md)
and ``uniad calibrate map|occ|tracks`` (the manifest's runtime thresholds and offsets, picked
on calibration scenes).

The commands' modules (``uniad.metrics.evaluate``, ``uniad.metrics.calibrate_*``) are imported
inside the command functions: ``uniad --help`` loads no numpy.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from uniad.metrics.calibrate import CalibrationError, add_calibration_arguments
from uniad.runtime.providers import add_provider_arguments

#: The default sweeps of ``uniad calibrate tracks`` (logit offsets, comma-separated).
TRACK_DET_OFFSETS = "-0.6,-0.45,-0.3,-0.15,0,0.15"
TRACK_SLOT_OFFSETS = "-0.15,0,0.15,0.3"


def register(subparsers: argparse._SubParsersAction) -> None:
    _register_eval(subparsers)
    _register_calibrate(subparsers)
    _register_trace(subparsers)


def _register_trace(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "trace",
        help="run a scene through a converted official model and write each stage's tensors",
        description="Run keyframes of a dataroot scene through the served runtime of a model "
        "converted with uniad convert, and write per keyframe fN/ the stage tensors under the "
        "official model's key names, shapes and frame (metrics/trace.py), to hold against a run "
        "of the official code (docs/OFFICIAL.md).",
    )
    p.add_argument("--models", type=Path, required=True, help="a uniad convert output directory")
    p.add_argument("--data", type=Path, required=True, help="nuScenes-format dataroot")
    p.add_argument("--scene", required=True, help="scene name, e.g. scene-0000")
    p.add_argument("--start", type=int, default=0, help="first keyframe (default 0)")
    p.add_argument("--frames", type=int, default=3, help="keyframes to run (default 3)")
    p.add_argument(
        "--precision", default="fp32", choices=["fp32", "bf16", "auto"], help="graph precision"
    )
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--out", type=Path, required=True, help="output .npz")
    p.set_defaults(func=_run_trace)


def _run_trace(args: argparse.Namespace) -> int:
    from uniad.metrics.trace import trace

    if args.frames < 1 or args.start < 0:
        print("uniad trace: --frames must be >= 1 and --start >= 0", file=sys.stderr)
        return 2
    try:
        info = trace(
            args.models, args.data, args.scene, args.frames, args.out, start=args.start,
            precision=args.precision, threads=args.threads,
        )  # fmt: skip
    except (ValueError, FileNotFoundError) as e:
        print(f"uniad trace: {e}", file=sys.stderr)
        return 2
    print(f"wrote {info['keys']} arrays of {info['frames']} keyframes to {info['path']}")
    return 0


def _register_eval(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval",
        help="replay a split through the runtime and compute the paper's metrics",
        description=(
            "Replays every scene of a split through uniad.runtime.orchestrator.Runtime (the ONNX "
            "path) and writes DIR/metrics.json, DIR/metrics.md and PNG plots of the error per "
            "horizon."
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


def _register_calibrate(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser(
        "calibrate",
        help="pick a model's runtime thresholds and offsets on calibration scenes",
        description="Replay calibration scenes through the runtime and pick the numbers of the "
        "manifest's runtime block that score best on them: the map thresholds (map), the "
        "track score offsets (tracks) and the occupancy threshold (occ). Prints the current and "
        "the picked figures; --write merges the pick into the manifest with a record of how it "
        "was picked. Calibrate tracks before occ, on scenes that are not the held-out scenes "
        "the metrics are reported on (docs/METRICS.md).",
    )
    sub = c.add_subparsers(dest="target", metavar="TARGET", required=True)
    m = sub.add_parser(
        "map",
        help="per thing class the map query score and mask threshold, and the stuff threshold",
        description="Replay the scenes once and pick, per map thing class, the (query score, "
        "mask threshold) pair and, for the drivable-area stuff class, the mask threshold with "
        "the best pooled IoU (as uniad eval scores the map): the manifest's runtime."
        "map_query_score, map_mask_threshold and map_stuff_threshold.",
    )
    add_calibration_arguments(m)
    m.set_defaults(func=run_calibrate)
    o = sub.add_parser(
        "occ",
        help="the occupancy threshold (one, or one per future step)",
        description="Replay the scenes once and pick the occupancy threshold with the best "
        "IoU-near (as uniad eval scores occupancy, keyframes with every step valid), beside "
        "the constant-velocity box extrapolation: the manifest's runtime.occ_threshold.",
    )
    add_calibration_arguments(o)
    o.add_argument(
        "--per-step",
        action="store_true",
        help="a threshold for each step (default: one for every step, best pooled over them)",
    )
    o.set_defaults(func=run_calibrate)
    t = sub.add_parser(
        "tracks",
        help="per class logit offsets of the detection and track scores",
        description="Replay the scenes once per offset (only the graphs the tracks depend on) "
        "and pick per class the detection-query offset, then the track-slot offset, with the "
        "best AMOTA (the devkit, as uniad eval); --write writes the pick only when it beats "
        "the current offsets: the manifest's runtime.track_logit_offset.",
    )
    add_calibration_arguments(t)
    t.add_argument(
        "--offsets",
        default=TRACK_DET_OFFSETS,
        metavar="O1,O2,...",
        help=f"detection-query logit offsets to try (default {TRACK_DET_OFFSETS})",
    )
    t.add_argument(
        "--track-offsets",
        default=TRACK_SLOT_OFFSETS,
        metavar="O1,O2,...",
        help=f"track-slot logit offsets to try (default {TRACK_SLOT_OFFSETS})",
    )
    t.set_defaults(func=run_calibrate)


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
    write_json(metrics, args.out / "metrics.json")
    text = markdown_report(metrics)
    (args.out / "metrics.md").write_text(text)
    plots = write_plots(metrics, args.out)
    print(text)
    print(
        f"wrote {args.out / 'metrics.json'}, {args.out / 'metrics.md'}, "
        + ", ".join(p.name for p in plots)
    )
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    """``uniad calibrate TARGET``: ``uniad.metrics.calibrate_TARGET.run``; a dataroot, model or
    flag it cannot work with is a message and exit status 2."""
    from uniad.dataset import DatasetError
    from uniad.runtime.manifest import ManifestError
    from uniad.runtime.providers import ProviderError

    name = f"uniad calibrate {args.target}"
    if not args.data.is_dir():
        print(
            f"{name}: --data {args.data} is not a directory; pass a nuScenes-format dataroot "
            "(generate one with `uniad world generate --out DIR`)",
            file=sys.stderr,
        )
        return 2
    mod = importlib.import_module(f"uniad.metrics.calibrate_{args.target}")
    try:
        return mod.run(args)
    except (CalibrationError, DatasetError, ManifestError, ProviderError) as e:
        print(f"{name}: {e}", file=sys.stderr)
        return 2

"""``uniad world generate`` and ``uniad world show``; heavy modules are imported inside the commands."""

from __future__ import annotations

import argparse
import sys


def _generate(args: argparse.Namespace) -> int:
    from uniad.world.generate import generate_world, parse_image_size

    try:
        size = parse_image_size(args.image_size)
        root = generate_world(
            args.out,
            scenes=args.scenes,
            seed=args.seed,
            image_size_wh=size,
            frames=args.frames,
            workers=args.workers,
            version=args.version,
            val_fraction=args.val_fraction,
            progress=True,
        )
    except ValueError as e:
        print(f"uniad world generate: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.scenes} scenes to {root} (version {args.version})")
    return 0


def _show(args: argparse.Namespace) -> int:
    from uniad.world.show import ShowError, show

    try:
        out = show(
            args.data,
            args.out,
            scene=args.scene,
            sample=args.sample,
            boxes=not args.no_boxes,
            width=args.width,
        )
    except ShowError as e:
        print(f"uniad world show: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from uniad.world.bench import main

    return main(args)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``world generate`` and ``world show`` to the ``uniad`` parser."""
    p = subparsers.add_parser("world", help="the synthetic nuScenes-format driving world")
    sub = p.add_subparsers(dest="world_command", metavar="WORLD_COMMAND")
    g = sub.add_parser("generate", help="generate a synthetic nuScenes-format dataroot")
    g.add_argument("--out", required=True, help="dataroot directory to write")
    g.add_argument("--scenes", type=int, required=True, help="number of scenes (>= 1)")
    g.add_argument("--seed", type=int, required=True, help="random seed (same seed, same bytes)")
    g.add_argument(
        "--image-size", default="1600x900", help="camera image size WxH (default 1600x900)"
    )
    g.add_argument(
        "--frames", type=int, default=40, help="keyframes per scene at 2 Hz (default 40)"
    )
    g.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    g.add_argument("--version", default="v1.0-synth", help="table folder name (default v1.0-synth)")
    g.add_argument(
        "--val-fraction", type=float, default=0.2, help="fraction of scenes in val (default 0.2)"
    )
    g.set_defaults(func=_generate)
    s = sub.add_parser(
        "show", help="render a sample: six cameras and a BEV picture of the ground truth"
    )
    s.add_argument("--data", required=True, help="dataroot written by 'uniad world generate'")
    s.add_argument("--scene", default=None, help="scene name (default: the first scene)")
    s.add_argument("--sample", type=int, default=0, help="keyframe index in the scene (default 0)")
    s.add_argument("--out", required=True, help="PNG file to write")
    s.add_argument(
        "--no-boxes", action="store_true", help="do not draw projected GT boxes on the images"
    )
    s.add_argument(
        "--width", type=int, default=1344, help="camera mosaic width in px (default 1344)"
    )
    s.set_defaults(func=_show)
    b = sub.add_parser(
        "bench", help="time the generator (N scenes per image size), print JSON figures"
    )
    b.add_argument("--scenes", type=int, default=4, help="scenes per size (default 4)")
    b.add_argument("--frames", type=int, default=40, help="keyframes per scene (default 40)")
    b.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    b.add_argument("--sizes", default="224x128,1600x900", help="comma-separated WxH list")
    b.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    b.add_argument("--out", default=None, help="also write the JSON figures to this file")
    b.set_defaults(func=_bench)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

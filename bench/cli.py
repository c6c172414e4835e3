"""``uniad bench``: CPU latency benchmark (see bench/runner.py)."""

from __future__ import annotations

import argparse
from typing import Any

from uniad.runtime.providers import add_provider_arguments


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "bench",
        help="CPU latency: per module and end to end, onnxruntime vs torch eager, service path",
        description="Benchmark (not a test): latency percentiles over a real synthetic scene, "
        "onnxruntime and PyTorch eager through the same runtime, FLOPs and achieved GFLOP/s "
        "against measured matmul peaks, and the HTTP / zenoh service path.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--models", metavar="DIR", help="export directory (default: bundled model)")
    src.add_argument("--config", metavar="NAME", help="benchmark a config with random weights")
    p.add_argument(
        "--checkpoint",
        metavar="CKPT",
        help="weights for the torch side (default: DIR/checkpoint.pt)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="writes bench.json, bench.md, latency_breakdown.png",
    )
    p.add_argument(
        "--data", metavar="DIR", help="nuScenes-format dataroot (default: generate one scene)"
    )
    p.add_argument("--scene", metavar="NAME", help="first scene of --data (default: the first)")
    p.add_argument(
        "--frames",
        type=int,
        default=20,
        help="timed frames (default 20); past the scene's keyframes the stream goes on into the "
        "next scenes of --data (a scene change resets it, as in a served stream), so that p99 "
        "rests on more than a scene's worth of frames",
    )
    p.add_argument("--warmup", type=int, default=3, help="warm-up frames (default 3)")
    p.add_argument("--threads", type=int, default=2, help="intra-op threads (default 2)")
    p.add_argument("--seed", type=int, default=0)
    add_provider_arguments(
        p, note=", as uniad serve; with another than cpu the CPU provider is timed too"
    )
    p.add_argument(
        "--bf16",
        action="store_true",
        help="also time the openvino provider with --precision bf16 (one graph after another) and "
        "torch eager under bf16 autocast",
    )
    p.add_argument(
        "--no-cpu-provider",
        action="store_true",
        help="do not also time onnxruntime's CPU provider when --provider is another",
    )
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch eager comparison")
    p.add_argument(
        "--no-paired",
        action="store_true",
        help="skip the paired pass (onnxruntime and torch eager frame by frame, alternating; "
        "both runtimes are alive at once)",
    )
    p.add_argument(
        "--no-overlap",
        action="store_true",
        help="time the graphs one after another only (halves the time of a large config)",
    )
    p.add_argument(
        "--int8",
        action="store_true",
        help="also quantize the export to int8 (export.quantize) and time it",
    )
    p.add_argument("--no-service", action="store_true", help="skip the HTTP / zenoh service path")
    p.add_argument(
        "--no-full-size", action="store_true", help="service path without 1600x900 images"
    )
    p.add_argument(
        "--streams", default="1,2,4,8", help="concurrent stream counts (default 1,2,4,8)"
    )
    p.add_argument("--service-frames", type=int, default=8, help="frames per stream (default 8)")
    p.add_argument(
        "--cluster",
        type=int,
        metavar="N",
        help="instead of the rest: the service over 1..N local cluster workers (Redis, uniad "
        "router, N uniad serve; --streams' largest count of streams, --service-frames each) "
        "and the failover pause (docs/SCALING.md); writes bench_cluster.json and .md",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.cluster:
        from uniad.bench.cluster import cluster_bench

        return cluster_bench(args)
    from uniad.bench.runner import run_bench

    return run_bench(args)

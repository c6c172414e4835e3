"""``uniad replay``: stream a scene of a nuScenes-format dataroot to a running service.

Imports nothing heavy at module level (and never torch).
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="replay a dataset scene through the service (HTTP or zenoh)",
        description="Send a scene's keyframes (the JPEGs as on disk, calibration, ego pose, "
        "command) to a running `uniad serve`; write OUT/results.jsonl, OUT/bev/*.png and "
        "OUT/bev.mp4.",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="nuScenes-format dataroot")
    p.add_argument("--scene", required=True, metavar="NAME", help="scene name, e.g. scene-0000")
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--http", metavar="URL", help="service URL, e.g. http://127.0.0.1:8000")
    target.add_argument(
        "--zenoh", metavar="ENDPOINT", help="zenoh endpoint, e.g. tcp/127.0.0.1:7447"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--realtime", action="store_true", help="pace frames by their timestamps")
    p.add_argument("--max-frames", type=int, metavar="N", help="replay only the first N keyframes")
    p.add_argument("--stream-id", metavar="ID", help="stream id (default: the scene name)")
    p.add_argument("--zenoh-prefix", default="uniad", metavar="PREFIX", help="zenoh key prefix")
    p.add_argument(
        "--zenoh-mode",
        choices=("infer", "pubsub"),
        default="infer",
        help="queryable (infer) or put + result subscription (pubsub)",
    )
    p.add_argument("--api-key", metavar="KEY", help="X-API-Key for HTTP (default: $UNIAD_API_KEY)")
    p.add_argument(
        "--zenoh-user",
        metavar="USER",
        help="zenoh login where the service authenticates (default: $UNIAD_ZENOH_USER; the "
        "password is read from $UNIAD_ZENOH_PASSWORD)",
    )
    p.add_argument(
        "--zenoh-tls-root-ca", metavar="PEM", help="CA of the service's certificate (tls/ endpoint)"
    )
    p.add_argument("--zenoh-tls-cert", metavar="PEM", help="client certificate (mTLS)")
    p.add_argument("--zenoh-tls-key", metavar="PEM", help="its private key")
    p.add_argument("--no-render", action="store_true", help="results.jsonl only (no PNG / MP4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    from uniad.clients.replay import StreamClient, replay
    from uniad.wire import ClientError

    stream_id = args.stream_id or args.scene
    try:
        if args.http:
            from uniad.clients.http_client import HttpClient

            client: StreamClient = HttpClient(
                args.http, stream_id, api_key=args.api_key or os.environ.get("UNIAD_API_KEY")
            )
        else:
            from uniad.clients.zenoh_client import ZenohClient
            from uniad.wire import check_endpoint

            user = args.zenoh_user or os.environ.get("UNIAD_ZENOH_USER") or None
            client = ZenohClient(
                check_endpoint(args.zenoh),
                stream_id,
                prefix=args.zenoh_prefix,
                mode=args.zenoh_mode,
                user=user,
                password=os.environ.get("UNIAD_ZENOH_PASSWORD") if user else None,
                tls_root_ca=args.zenoh_tls_root_ca,
                tls_cert=args.zenoh_tls_cert,
                tls_key=args.zenoh_tls_key,
            )
        try:
            results = replay(
                client,
                args.data,
                args.scene,
                args.out,
                realtime=args.realtime,
                max_frames=args.max_frames,
                render=not args.no_render,
            )
        finally:
            client.close()
    except ClientError as e:
        print(f"uniad replay: the service answered {e}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as e:
        print(f"uniad replay: {e}", file=sys.stderr)
        return 1
    print(
        f"{len(results)} results in {args.out}/results.jsonl"
        + ("" if args.no_render else f", BEV in {args.out}/bev.mp4")
    )
    return 0

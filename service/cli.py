"""``uniad serve``: the HTTP + zenoh service over the bundled (or a given) model.

Flags override ``UNIAD_*`` environment variables, which override the defaults of
``uniad.service.settings.Settings``. Imports nothing heavy at module level (no torch, ever).
"""

from __future__ import annotations

import argparse
import logging
import sys

from uniad.runtime.providers import add_provider_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="serve a model over HTTP and zenoh",
        description="Serve an exported model (default: the bundled one) over HTTP (FastAPI on "
        "uvicorn) and Eclipse Zenoh in one process. Environment: UNIAD_* (see docs/SERVICE.md).",
    )
    p.add_argument("--models", metavar="DIR", help="export directory (default: bundled model)")
    p.add_argument("--host", help="HTTP bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8000)")
    p.add_argument(
        "--zenoh-listen",
        metavar="ENDPOINT",
        action="append",
        help="zenoh listen endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-connect",
        metavar="ENDPOINT",
        action="append",
        help="zenoh endpoint to connect to (repeatable)",
    )
    p.add_argument("--zenoh-prefix", metavar="PREFIX", help="zenoh key prefix (default uniad)")
    p.add_argument("--no-zenoh", action="store_true", help="HTTP only")
    p.add_argument("--threads", type=int, help="onnxruntime threads per graph session")
    add_provider_arguments(p, defaults=False)
    p.add_argument(
        "--max-concurrent-streams",
        type=int,
        metavar="N",
        help="streams processed at the same time (default 2)",
    )
    p.add_argument("--stream-idle-s", type=float, metavar="S", help="expire idle streams after S s")
    p.add_argument("--max-body-bytes", type=int, metavar="N", help="largest request body")
    p.add_argument("--log-level", help="critical|error|warning|info|debug")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):  # -> Settings (imported lazily)
    """Settings from the environment, overridden by the flags that were given."""
    from pydantic import ValidationError

    from uniad.service.settings import Settings

    overrides = {
        "models_dir": args.models,
        "host": args.host,
        "port": args.port,
        "zenoh_listen": args.zenoh_listen,
        "zenoh_connect": args.zenoh_connect,
        "zenoh_prefix": args.zenoh_prefix,
        "threads": args.threads,
        "provider": args.provider,
        "precision": args.precision,
        "max_concurrent_streams": args.max_concurrent_streams,
        "stream_idle_s": args.stream_idle_s,
        "max_body_bytes": args.max_body_bytes,
        "log_level": args.log_level,
    }
    if args.no_zenoh:
        overrides["zenoh_enabled"] = False
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as e:
        lines = [f"  {'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors()]
        raise SystemExit("uniad serve: invalid settings\n" + "\n".join(lines)) from None


def run(args: argparse.Namespace) -> int:
    from uniad.service.server import Service

    settings = settings_from_args(args)
    logging.basicConfig(
        level=settings.log_level.upper() if settings.log_level != "trace" else "DEBUG",
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        Service(settings).run()
    except RuntimeError as e:
        print(f"uniad serve: {e}", file=sys.stderr)
        return 1
    return 0

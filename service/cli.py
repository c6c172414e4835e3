"""``uniad serve``: the HTTP + zenoh service over the bundled (or a given) model.

Flags override ``UNIAD_*`` environment variables, which override the defaults of
``uniad.service.settings.Settings``. Imports nothing heavy at module level (no torch, ever).
"""

from __future__ import annotations

import argparse
import logging
import os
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
    # issue 29 part D: zenoh access control (passwords only from $UNIAD_ZENOH_PASSWORD)
    p.add_argument(
        "--zenoh-auth-file",
        metavar="FILE",
        help="zenoh user/password dictionary ('user:password' lines): peers must log in",
    )
    p.add_argument(
        "--zenoh-acl-file",
        metavar="FILE",
        help="JSON5 zenoh access_control object (default: generated with --zenoh-auth-file)",
    )
    p.add_argument(
        "--zenoh-user",
        metavar="USER",
        help="the service's zenoh login on the links it opens (password: $UNIAD_ZENOH_PASSWORD)",
    )
    p.add_argument("--zenoh-tls-root-ca", metavar="PEM", help="CA for tls/ endpoints (mTLS)")
    p.add_argument("--zenoh-tls-cert", metavar="PEM", help="service certificate (tls/)")
    p.add_argument("--zenoh-tls-key", metavar="PEM", help="its private key")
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
    p.add_argument(
        "--allowed-hosts",
        metavar="NAMES",
        help="comma-separated Host header names HTTP answers (default localhost, 127.0.0.1, "
        "[::1] and --host; needed with --host 0.0.0.0 for clients that use another name)",
    )
    p.add_argument(
        "--allowed-origins",
        metavar="ORIGINS",
        help="comma-separated browser origins (scheme://host:port) that may POST/PUT/DELETE",
    )
    p.add_argument("--log-level", help="critical|error|warning|info|debug")
    # cluster (docs/SCALING.md)
    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        help="zenoh session mode (default peer; client: connect to a router, listen nowhere)",
    )
    p.add_argument(
        "--cluster-store",
        metavar="URL",
        help="Redis URL of the cluster's state store (redis://127.0.0.1:6379/0): run as a "
        "cluster worker (docs/SCALING.md)",
    )
    p.add_argument("--worker-id", metavar="ID", help="this worker's id (default HOSTNAME-PID)")
    p.set_defaults(func=run)

    r = subparsers.add_parser(
        "router",
        help="a zenoh router: the meeting point of cluster workers and clients",
        description="Run a zenoh router (zenoh-python in router mode, multicast and gossip "
        "scouting off) until SIGINT / SIGTERM. Cluster workers (uniad serve --zenoh-mode client "
        "--zenoh-connect ENDPOINT --cluster-store URL) and zenoh clients connect to it "
        "(docs/SCALING.md).",
    )
    r.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help="listen endpoint (repeatable; default tcp/127.0.0.1:7447)",
    )
    r.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="another router to link to (repeatable; routers on several machines)",
    )
    r.add_argument(
        "--auth-file",
        metavar="FILE",
        help="zenoh user/password dictionary ('user:password' lines): links need a login",
    )
    r.add_argument("--acl-file", metavar="FILE", help="JSON5 zenoh access_control object")
    r.add_argument(
        "--user",
        metavar="USER",
        help="this router's login on the links it opens (password: $UNIAD_ZENOH_PASSWORD)",
    )
    r.add_argument("--tls-root-ca", metavar="PEM", help="CA for tls/ endpoints (mTLS)")
    r.add_argument("--tls-cert", metavar="PEM", help="router certificate (tls/)")
    r.add_argument("--tls-key", metavar="PEM", help="its private key")
    r.add_argument("--log-level", default="info", help="critical|error|warning|info|debug")
    r.set_defaults(func=run_router)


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
        "zenoh_auth_file": args.zenoh_auth_file,
        "zenoh_acl_file": args.zenoh_acl_file,
        "zenoh_user": args.zenoh_user,
        "zenoh_tls_root_ca": args.zenoh_tls_root_ca,
        "zenoh_tls_cert": args.zenoh_tls_cert,
        "zenoh_tls_key": args.zenoh_tls_key,
        "threads": args.threads,
        "provider": args.provider,
        "precision": args.precision,
        "max_concurrent_streams": args.max_concurrent_streams,
        "stream_idle_s": args.stream_idle_s,
        "max_body_bytes": args.max_body_bytes,
        "allowed_hosts": args.allowed_hosts,
        "allowed_origins": args.allowed_origins,
        "log_level": args.log_level,
        "zenoh_mode": args.zenoh_mode,
        "cluster_store": args.cluster_store,
        "worker_id": args.worker_id,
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


def run_router(args: argparse.Namespace) -> int:
    """``uniad router``: a zenoh router on the given endpoints until SIGINT / SIGTERM."""
    from uniad.service.cluster import run_router as serve_router
    from uniad.wire import check_endpoint

    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        listen = [check_endpoint(e) for e in (args.listen or ["tcp/127.0.0.1:7447"])]
        connect = [check_endpoint(e) for e in (args.connect or [])]
        for path in (args.auth_file, args.acl_file, args.tls_root_ca, args.tls_cert, args.tls_key):
            if path is not None and not os.access(path, os.R_OK):
                raise ValueError(f"{path} cannot be read")
        serve_router(
            listen,
            connect,
            auth_file=args.auth_file,
            acl_file=args.acl_file,
            user=args.user,
            password=os.environ.get("UNIAD_ZENOH_PASSWORD"),
            tls_root_ca=args.tls_root_ca,
            tls_cert=args.tls_cert,
            tls_key=args.tls_key,
        )
    except Exception as e:  # an endpoint in use or malformed
        print(f"uniad router: {e}", file=sys.stderr)
        return 1
    return 0

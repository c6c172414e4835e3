"""The single entry point ``uniad``: one subcommand per stage of the life cycle.

The top of the import layers: it names each package's ``cli`` module as a string and imports it
when the parser is built; no package imports this one.

Each package owns its subcommands in its own ``cli.py`` with a ``register(subparsers)``
function. Those modules import nothing heavy at module level (no torch, no onnxruntime), so
``uniad serve`` never loads torch and ``uniad --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: Packages that register subcommands, in the order they appear in ``--help``.
_COMMAND_MODULES = (
    "uniad.world.cli",  # world generate, world show, world bench
    "uniad.model.cli",  # train, info
    "uniad.export.cli",  # export, quantize, release
    "uniad.metrics.cli",  # eval, calibrate map|occ|tracks
    "uniad.service.cli",  # serve, router
    "uniad.clients.cli",  # replay
    "uniad.bench.cli",  # bench
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uniad",
        description="UniAD inference service: world, train, info, export, quantize, release, "
        "eval, calibrate, serve, router, replay, bench.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # the package has no CLI yet
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())

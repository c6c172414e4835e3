"""What the probe scripts share: the ``--models`` / ``--data`` arguments and the replay objects.

The scripts put the repository root on ``sys.path`` before they import this module."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def probe_parser(doc: str, scenes: int | None = None) -> argparse.ArgumentParser:
    """A parser with ``--models`` (default: the bundled model) and ``--data`` (required); with
    ``scenes``, also ``--scenes`` (that default) and ``--frames`` (40 keyframes per scene)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--models", type=Path, default=None, help="export directory (default: bundled)")
    ap.add_argument("--data", type=Path, required=True, help="nuScenes-format dataroot")
    if scenes is not None:
        ap.add_argument("--scenes", type=int, default=scenes, help="first N scenes")
        ap.add_argument("--frames", type=int, default=40, help="keyframes per scene")
    return ap


def open_replay(args: argparse.Namespace) -> tuple[Any, Any]:
    """(dataset over every scene of ``args.data``, a one-thread Runtime of ``args.models``)."""
    from uniad.dataset import NuScenesDataset
    from uniad.runtime.orchestrator import Runtime

    return NuScenesDataset(args.data, split="all"), Runtime(args.models, threads=1)

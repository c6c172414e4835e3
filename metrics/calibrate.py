"""What ``uniad calibrate map|occ|tracks`` share: their flags, the replay and the record.

Each calibration replays scenes through the served runtime (``replay``), picks the numbers of
the manifest's ``runtime`` block that score best on them and, with ``--write``, merges its pick
into the manifest (``uniad.runtime.manifest.update_runtime``) together with a record of how it
was picked (``record``). The commands are ``uniad.metrics.calibrate_map``,
``uniad.metrics.calibrate_occ`` and ``uniad.metrics.calibrate_tracks``; ``uniad.metrics.cli``
registers them. Calibrate on scenes that are not the held-out scenes the metrics are reported
on (docs/METRICS.md).

Module level imports stay light (no numpy, no onnxruntime): ``uniad --help`` reads this
module.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uniad.runtime.providers import add_provider_arguments


class CalibrationError(ValueError):
    """Scenes, a model or flags a calibration cannot work with; the message says how to fix it."""


def add_calibration_arguments(p: argparse.ArgumentParser) -> None:
    """The flags every calibration takes: ``--models --data --split --max-scenes --threads
    --write``; each command adds its own."""
    p.add_argument(
        "--models",
        type=Path,
        default=None,
        metavar="DIR",
        help="export directory whose manifest is calibrated (default: the bundled model, "
        "$UNIAD_MODELS or models/uniad-nano)",
    )
    p.add_argument(
        "--data",
        type=Path,
        required=True,
        metavar="DIR",
        help="nuScenes-format dataroot of calibration scenes (not the scenes metrics are "
        "reported on)",
    )
    p.add_argument(
        "--split",
        default="val",
        metavar="NAME",
        help="split of --data to replay: train, val, all, ... (default val)",
    )
    p.add_argument(
        "--max-scenes", type=int, default=None, metavar="N", help="only the first N scenes"
    )
    p.add_argument(
        "--threads", type=int, default=None, metavar="N", help="onnxruntime intra-op threads"
    )
    add_provider_arguments(p, note=": calibrate on the provider the model is served with")
    p.add_argument(
        "--write",
        action="store_true",
        help="write the pick and its record into the manifest's runtime block (default: print "
        "only)",
    )


def models_dir(args: argparse.Namespace) -> Path:
    """``--models``, or the bundled model's directory when it is not given."""
    from uniad.runtime.manifest import bundled_models_dir

    return Path(args.models) if args.models is not None else bundled_models_dir()


def open_runtime(args: argparse.Namespace, overlap: bool | None = None) -> Any:
    """The ``Runtime`` of ``--models`` on ``--provider`` / ``--precision`` with ``--threads``."""
    from uniad.runtime.orchestrator import Runtime

    return Runtime(
        models_dir(args),
        threads=args.threads,
        provider=args.provider,
        precision=args.precision,
        overlap=overlap,
    )


@dataclass
class Scenes:
    """The scenes a calibration replays: the first ``max_scenes`` of ``split`` of ``data``."""

    data: Path
    split: str
    dataset: Any  # uniad.dataset.NuScenesDataset
    names: list[str]

    @classmethod
    def open(
        cls, data: str | os.PathLike[str], split: str, max_scenes: int | None = None
    ) -> Scenes:
        """Raises ``CalibrationError`` (or ``DatasetError``) when there are no such scenes."""
        from uniad.dataset import NuScenesDataset

        if max_scenes is not None and max_scenes < 1:
            raise CalibrationError(f"--max-scenes must be >= 1 (got {max_scenes})")
        ds = NuScenesDataset(data, split=split)
        names = ds.scene_names()[:max_scenes] if max_scenes else ds.scene_names()
        if not names:
            raise CalibrationError(
                f"split {split!r} of {data} has no scenes; pick another --split (or 'all')"
            )
        return cls(Path(data), split, ds, list(names))

    @property
    def keyframes(self) -> int:
        return sum(len(self.dataset.scene_samples(s)) for s in self.names)


def replay(
    rt: Any, scenes: Scenes, rasters: bool = True, progress: bool = True
) -> Iterator[tuple[Any, dict[str, Any], dict[str, Any]]]:
    """Every keyframe of ``scenes`` through the runtime ``rt``, one stream per scene: yields
    ``(sample, result, trace)`` in time order, the sample on ``rt.grid`` (without its map and
    occupancy rasters when ``rasters`` is False), the trace ``{graph: {"inputs", "outputs"}}``
    of the step, under a progress bar."""
    from tqdm import tqdm

    from uniad.frame import sample_calibration, sample_frame

    ds = scenes.dataset
    with tqdm(total=scenes.keyframes, desc="replay", unit="frame", disable=not progress) as bar:
        for scene in scenes.names:
            state = None
            for tok in ds.scene_samples(scene):
                sample = ds.load(tok, grid=rt.grid, with_rasters=rasters)
                if state is None:
                    state = rt.new_state(sample_calibration(sample))
                trace: dict[str, Any] = {}
                state, result = rt.step(state, sample_frame(sample), include_map=True, trace=trace)
                yield sample, result, trace
                bar.update(1)


def record(args: argparse.Namespace, target: str, **fields: Any) -> dict[str, Any]:
    """The calibration record written beside the pick: the scenes it was picked on, the figures
    of ``fields`` and the command that picked it (``uniad calibrate TARGET``)."""
    return {
        "data": str(args.data),
        "split": args.split,
        **fields,
        "command": f"uniad calibrate {target}",
    }

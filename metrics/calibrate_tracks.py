"""``uniad calibrate tracks``: per-class logit offsets of the track scores, picked on calibration
scenes.

The runtime turns the track graph's class logits (``cls_logits`` (1, Nd + Nt, C)) into scores
with a sigmoid, and the track lifecycle reads those scores at fixed values: a detection query
is born as a track at >= ``TRACK_NEW_SCORE`` (0.4), a live track is hit at >=
``TRACK_OUTPUT_SCORE`` (0.35) and ends after about 2 s without a hit (docs/RUNTIME.md). Where
a model's scores are not calibrated to those values, it births tracks of nothing or loses the
objects it tracks. ``runtime.track_logit_offset`` adds one logit offset per class to the
detection-query rows and one to the track-slot rows before the sigmoid (Platt scaling with a
slope of 1): the lifecycle's operating point moves, the model does not change, the reported
score is the calibrated one.

The lifecycle carries every score into the next frame, so each offset needs a replay of its
own. This command replays the scenes at the manifest's current offsets, then at each detection
offset of ``--offsets`` (for every class at once; each class's AMOTA read from the same
replay), picks per class the best, then each track offset of ``--track-offsets`` at those
detection offsets, picks again, and replays the pick once more to confirm it. Every replay is
scored by the devkit's tracking evaluation, as ``uniad eval`` scores it; only the graphs the
tracks depend on run (``TracksOnly``). ``--write`` writes the pick only when its AMOTA beats
the current offsets'. Calibrate before the occupancy threshold (``uniad calibrate occ``):
occupancy is drawn for the reported tracks.

Calibrate on scenes that are not the held-out scenes the metrics are reported on (the shipped
nano: ``data/calib``, seed 5000, docs/TRAINING.md)::

    uniad calibrate tracks --data data/calib --split all --write
"""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uniad.conventions import CLASSES
from uniad.metrics.calibrate import CalibrationError, Scenes, open_runtime, record, replay
from uniad.metrics.tracking import TrackingSubmission, evaluate_tracking
from uniad.runtime.manifest import TRACK_OFFSET_KINDS, track_logit_offset


def current_offsets(runtime: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """The manifest's offsets as ``{kind: {class: offset}}`` over every class of CLASSES."""
    rows = track_logit_offset(runtime, 1, 1)  # (2, C): the detection row, the track row
    return {
        k: dict(zip(CLASSES, map(float, rows[i]), strict=True))
        for i, k in enumerate(TRACK_OFFSET_KINDS)
    }


def pick(
    table: Mapping[float, Mapping[str, float]],
    classes: Sequence[str],
    current: Mapping[str, float],
) -> dict[str, float]:
    """Per class, the offset of ``table`` (``{offset: {class: AMOTA}}``) with the best AMOTA;
    among equal ones the closest to the class's ``current`` offset. A class that scores 0 (or
    NaN) at every offset keeps its current offset: the sweep says nothing about it."""
    out: dict[str, float] = {}
    for c in classes:
        scored = {o: r.get(c, math.nan) for o, r in table.items()}
        best = max((v for v in scored.values() if not math.isnan(v)), default=math.nan)
        if math.isnan(best) or best <= 0.0:
            out[c] = float(current[c])
            continue
        ties = [o for o, v in scored.items() if not math.isnan(v) and v >= best - 1e-9]
        out[c] = float(min(ties, key=lambda o: (abs(o - current[c]), o)))
    return out


#: The graphs the reported tracks depend on; the others feed forecasts, occupancy and the plan.
TRACK_GRAPHS = ("bev_encoder", "track", "track_update")


class TracksOnly:
    """A runtime backend that runs only ``TRACK_GRAPHS`` of ``inner`` and answers every other
    graph with zeros of its output shapes: the replay's tracks are the served ones (checked in
    tests/metrics/test_calibrate_tracks.py), in about half the time."""

    def __init__(self, inner: Any, specs: Mapping[str, Any]) -> None:
        self.inner = inner
        self.zeros = {
            g: {n: np.zeros(shape, dtype) for n, shape, dtype in spec["outputs"]}
            for g, spec in specs.items()
            if g not in TRACK_GRAPHS
        }

    def run(self, graph: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if graph in TRACK_GRAPHS:
            return self.inner.run(graph, inputs)
        return {n: a.copy() for n, a in self.zeros[graph].items()}

    def __getattr__(self, name: str) -> Any:  # provider, precision, ... of the real backend
        return getattr(self.inner, name)


class Sweep:
    """Replays of one scene set through one runtime, each at given offsets, cached by them."""

    def __init__(self, rt: Any, scenes: Scenes) -> None:
        self.rt, self.scenes = rt, scenes
        self.keyframes = 0
        self._cache: dict[bytes, dict[str, Any]] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="uniad-calibrate-tracks-")

    def run(self, offsets: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
        """The devkit's tracking metrics (``evaluate_tracking``) of a replay at ``offsets``
        (``{kind: {class: offset}}``)."""
        nd, nt = self.rt.sym["Nd"], self.rt.sym["Nt"]
        table = track_logit_offset({"track_logit_offset": offsets}, nd, nt)
        key = table[[0, nd]].tobytes()
        if key not in self._cache:
            self.rt.settings.track_logit_offset = table
            sub = TrackingSubmission()
            for sample, result, _ in replay(self.rt, self.scenes, rasters=False):
                sub.add(sample.sample_token, result.get("tracks") or [], sample.ego2global)
            self.keyframes = len(sub.results)
            d = Path(self._tmp.name) / str(len(self._cache))
            path = sub.write(d / "tracking_submission.json")
            self._cache[key] = evaluate_tracking(
                self.scenes.data, path, self.scenes.names, d / "tracking"
            )
        return self._cache[key]


def _amota(metrics: Mapping[str, Any]) -> dict[str, float]:
    return {c: float(v["amota"]) for c, v in metrics.get("per_class", {}).items()}


def _row(label: str, metrics: Mapping[str, Any], classes: Sequence[str]) -> str:
    per = _amota(metrics)
    cells = "  ".join(f"{c} {per.get(c, math.nan):.3f}" for c in classes)
    return f"  {label:>22s}: AMOTA {metrics['amota']:.4f} ({cells}), IDS {metrics['ids']:.0f}"


def parse_offsets(text: str, flag: str) -> list[float]:
    """A comma-separated list of offsets (``--offsets``, ``--track-offsets``), at least one."""
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise CalibrationError(
            f"{flag} takes comma-separated numbers (logit offsets), got {text!r}"
        ) from None
    if not out:
        raise CalibrationError(f"{flag} is empty; give at least one offset, e.g. {flag} 0")
    return out


def run(args: argparse.Namespace) -> int:
    """``uniad calibrate tracks`` (module docstring); returns the exit status."""
    from uniad.runtime.manifest import update_runtime

    det_grid = parse_offsets(args.offsets, "--offsets")
    trk_grid = parse_offsets(args.track_offsets, "--track-offsets")
    scenes = Scenes.open(args.data, args.split, args.max_scenes)
    rt = open_runtime(args)
    rt.backend = TracksOnly(rt.backend, rt.specs)
    sweep = Sweep(rt, scenes)
    cur = current_offsets(rt.manifest.get("runtime", {}))
    base = sweep.run(cur)
    classes = list(base.get("classes", []))
    if not classes:
        raise CalibrationError(
            f"no scene of {args.data} split {args.split} has trackable GT boxes; pick scenes "
            "with objects of the tracking classes"
        )

    print(
        f"{len(scenes.names)} scenes ({sweep.keyframes} keyframes) of {args.data} split {args.split}"
    )
    print(_row("current", base, classes))
    table_det = {}
    for o in det_grid:
        m = sweep.run({"detection": {c: o for c in classes}, "track": cur["track"]})
        table_det[o] = _amota(m)
        print(_row(f"detection {o:+.2f}", m, classes))
    det = {**cur["detection"], **pick(table_det, classes, cur["detection"])}
    table_trk = {}
    for o in trk_grid:
        m = sweep.run({"detection": det, "track": {c: o for c in classes}})
        table_trk[o] = _amota(m)
        print(_row(f"track {o:+.2f}", m, classes))
    trk = {**cur["track"], **pick(table_trk, classes, cur["track"])}
    chosen = {"detection": det, "track": trk}
    final = sweep.run(chosen)
    print("picked per class: " + ", ".join(f"{c} {det[c]:+.2f} / {trk[c]:+.2f}" for c in classes))
    print(_row("picked", final, classes))

    if args.write:
        if not final["amota"] > base["amota"]:
            print("the pick does not beat the current offsets: the manifest is left as it is")
            return 0
        value = {k: {c: round(v[c], 4) for c in CLASSES if v[c] != 0.0} for k, v in chosen.items()}
        path = update_runtime(
            rt.models_dir,
            {"track_logit_offset": value},
            {
                "track_calibration": record(
                    args,
                    "tracks",
                    keyframes=sweep.keyframes,
                    amota=float(final["amota"]),
                    amota_before=float(base["amota"]),
                    amota_per_class=_amota(final),
                    detection_sweep={f"{o:+.2f}": v for o, v in table_det.items()},
                    track_sweep={f"{o:+.2f}": v for o, v in table_trk.items()},
                )
            },
        )
        print(f"wrote the offsets into {path}")
    return 0

"""The export manifest (``manifest.json``): format, reading and validation (torch-free).

``export/manifest.py`` writes it; the runtime reads it here. A manifest describes one exported
model: one ONNX file per task graph of ``uniad.graph_spec.GRAPHS`` beside it. Format
(``format: "uniad-manifest"``, ``format_version: 1``)::

    {
      "format": "uniad-manifest", "format_version": 1,
      "model": {"name": "uniad-nano", "version": "0.1.0+1a2b3c4d"},
      "created": "2026-12-13T14:00:00+00:00",
      "config_name": "nano", "config": {...UniADConfig.to_dict()...},
      "training": {...} | null,            # what the checkpoint says about its training
      "source": {"checkpoint": str | null, "random_init_seed": int | null},
      "opset": 17, "exporter": "torch.onnx (dynamo=False)", "torch_version": "2.13.0",
      "graph_order": ["bev_encoder", ...],
      "graphs": {NAME: {"file": "NAME.onnx", "sha256": hex, "size_bytes": int,
                        "inputs": [{"name", "shape", "dtype"}], "outputs": [...]}},
      "classes": [...], "map_classes": [...], "commands": [...],
      "grid": BEVGrid.to_dict(), "conventions": uniad.conventions.conventions_dict(),
      "runtime": {"map_query_score": 0.3, "motion_map_score": 0.3, "occ_threshold": 0.5}
    }

The model version is the package version plus the first 8 hex digits of a sha256 over the
graph files' hashes, so two exports with different weights never share a version.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniad.conventions import CLASSES, MAP_QUERY_SCORE, MAP_THING_CLASSES
from uniad.graph_spec import GRAPHS, graph_specs, symbols

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "uniad-manifest"
MANIFEST_VERSION = 1
#: Environment variable that overrides the bundled model directory.
MODELS_ENV = "UNIAD_MODELS"


class ManifestError(ValueError):
    """An exported model directory that cannot be served; the message says what and how to fix."""


def bundled_models_dir() -> Path:
    """``$UNIAD_MODELS`` if set, else ``<repo>/models/uniad-nano`` (next to the service package)."""
    env = os.environ.get(MODELS_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "models" / "uniad-nano"


def update_runtime(models_dir: str | Path, values: dict[str, Any], calibration: dict) -> Path:
    """Merge ``values`` into a model directory's manifest ``runtime`` block, with a record of
    how they were calibrated (``calibration``: ``{key: {data, split, keyframes, ...}}``); the
    ``--write`` of ``uniad calibrate``. Returns the manifest's path."""
    path = Path(models_dir) / MANIFEST_NAME
    manifest = json.loads(path.read_text())
    manifest.setdefault("runtime", {}).update({**values, **calibration})
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def io_entries(spec: list[tuple[str, tuple[int, ...], str]]) -> list[dict[str, Any]]:
    """``graph_spec`` I/O tuples -> the manifest's ``[{"name", "shape", "dtype"}]`` form."""
    return [{"name": n, "shape": list(s), "dtype": d} for n, s, d in spec]


def load_manifest(models_dir: str | Path, verify_files: bool = True) -> dict[str, Any]:
    """Read and validate ``models_dir/manifest.json``; raises :class:`ManifestError`.

    Checks: the file exists and is JSON of this format; the config is present; every graph of
    ``GRAPHS`` is listed, its file exists, has the recorded size and (``verify_files``) sha256;
    every graph's inputs and outputs equal ``uniad.graph_spec.graph_specs(config)``.
    """
    d = Path(models_dir)
    path = d / MANIFEST_NAME
    if not d.is_dir():
        raise ManifestError(
            f"model directory {d} does not exist; create it with `uniad export --config nano "
            f"--checkpoint CKPT --out {d}` or point --models / ${MODELS_ENV} at an exported model"
        )
    if not path.is_file():
        raise ManifestError(
            f"{path} is missing; {d} is not an exported model (run `uniad export ... --out {d}`)"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ManifestError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ManifestError(f"{path} is not a {MANIFEST_FORMAT!r} manifest (field 'format')")
    if manifest.get("format_version") != MANIFEST_VERSION:
        raise ManifestError(
            f"{path} has format_version {manifest.get('format_version')!r}; this runtime reads "
            f"version {MANIFEST_VERSION} (re-export the model with this code base)"
        )
    for key in ("model", "config", "graphs"):
        if key not in manifest:
            raise ManifestError(f"{path} lacks the field {key!r}; re-export the model")
    try:
        specs = graph_specs(manifest["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise ManifestError(
            f"{path}: the config is incomplete ({e!r}); re-export the model"
        ) from None
    graphs = manifest["graphs"]
    for name in GRAPHS:
        if name not in graphs:
            raise ManifestError(f"{path}: graph {name!r} is missing; re-export the model")
        g = graphs[name]
        f = d / g["file"]
        if not f.is_file():
            raise ManifestError(f"{path}: graph {name!r} file {f} is missing")
        size = f.stat().st_size
        if size != g.get("size_bytes"):
            raise ManifestError(
                f"{f} has {size} bytes, the manifest says {g.get('size_bytes')}; the file was "
                "changed or truncated after export (re-export or restore it)"
            )
        if verify_files:
            digest = sha256_file(f)
            if digest != g.get("sha256"):
                raise ManifestError(
                    f"{f}: sha256 {digest[:12]}... does not match the manifest's "
                    f"{str(g.get('sha256'))[:12]}...; the file was modified after export"
                )
        for kind in ("inputs", "outputs"):
            want = io_entries(specs[name][kind])
            got = g.get(kind)
            if got != want:
                raise ManifestError(
                    f"{path}: graph {name!r} {kind} {_io_str(got)} do not match the graph "
                    f"contract for config {manifest.get('config_name')!r}: {_io_str(want)} "
                    "(uniad/graph_spec.py); the export is from another code version"
                )
    return manifest


def _io_str(entries: Any) -> str:
    if not isinstance(entries, list):
        return repr(entries)
    try:
        return (
            "[" + ", ".join(f"{e['name']}{tuple(e['shape'])}:{e['dtype']}" for e in entries) + "]"
        )
    except (KeyError, TypeError):
        return repr(entries)


def manifest_summary(manifest: dict[str, Any]) -> dict[str, Any]:
    """The short form ``GET /v1/models`` returns."""
    return {
        "name": manifest["model"]["name"],
        "version": manifest["model"]["version"],
        "config": manifest.get("config_name"),
        "created": manifest.get("created"),
        "graphs": {
            n: {"file": g["file"], "size_bytes": g["size_bytes"], "sha256": g["sha256"]}
            for n, g in manifest["graphs"].items()
        },
        "classes": manifest.get("classes"),
        "map_classes": manifest.get("map_classes"),
        "commands": manifest.get("commands"),
        "grid": manifest.get("grid"),
        "training": manifest.get("training"),
    }


# --- the manifest's ``runtime`` block: how the runtime decodes the graphs' outputs ------------


def per_thing_class(value: Any, key: str, probability: bool = True) -> np.ndarray:
    """A manifest ``runtime`` threshold as one float per ``MAP_THING_CLASSES`` entry.

    ``value`` is a number (every thing class) or an object with one number per class name.
    """
    return per_class(value, key, MAP_THING_CLASSES, probability=probability)


def per_class(
    value: Any,
    key: str,
    classes: Sequence[str],
    probability: bool = True,
    default: float | None = None,
) -> np.ndarray:
    """A manifest ``runtime`` value as one float32 per entry of ``classes``.

    ``value`` is a number (every class) or an object with a number per class name: every
    class when ``default`` is None, else the classes it leaves out take ``default``.
    """
    names = list(classes)
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        missing = [c for c in names if c not in value] if default is None else []
        if unknown or missing:
            what = "name every class of" if default is None else "name classes of"
            raise ManifestError(
                f"runtime.{key} must {what} {names}; unknown {unknown}, missing {missing}"
            )
        values = [value.get(c, default) for c in names]
    else:
        values = [value] * len(names)
    try:
        out = np.array([float(v) for v in values], np.float32)
    except (TypeError, ValueError):
        raise ManifestError(
            f"runtime.{key} must be a number or {{class: number}}, got {value!r}"
        ) from None
    if not np.isfinite(out).all():
        raise ManifestError(f"runtime.{key} must be finite numbers, got {value!r}")
    if probability and not ((out > 0) & (out < 1)).all():
        raise ManifestError(f"a mask threshold must be a probability in (0, 1), got {value!r}")
    return out


#: The two query kinds of ``runtime.track_logit_offset``: detection queries (candidates for a
#: new track), then the track slots (live tracks); the track graph's candidates in that order.
TRACK_OFFSET_KINDS = ("detection", "track")


def track_logit_offset(runtime: Mapping[str, Any], num_det: int, num_slots: int) -> np.ndarray:
    """The manifest's ``runtime.track_logit_offset`` as (Nd + Nt, C) float32, added to the
    track graph's ``cls_logits`` before the sigmoid (a per-class score calibration,
    ``uniad calibrate tracks``).

    The value is ``{"detection": X, "track": X}`` (either may be left out: 0), each X a number
    for every class or ``{class: number}`` (classes left out: 0); without it, no offset.
    """
    value = runtime.get("track_logit_offset", {})
    if not isinstance(value, Mapping) or set(value) - set(TRACK_OFFSET_KINDS):
        raise ManifestError(
            "runtime.track_logit_offset must be an object with the keys "
            f"{list(TRACK_OFFSET_KINDS)} (each a number or {{class: number}}), got {value!r}"
        )
    det, trk = (
        per_class(
            value.get(k, 0.0), f"track_logit_offset.{k}", CLASSES, probability=False, default=0.0
        )
        for k in TRACK_OFFSET_KINDS
    )
    return np.concatenate([np.tile(det, (num_det, 1)), np.tile(trk, (num_slots, 1))])


def occ_thresholds(
    runtime: Mapping[str, Any], config: Mapping[str, Any], steps: int
) -> list[float]:
    """The manifest's ``runtime.occ_threshold`` as one probability per occupancy step.

    It is one number for every step or a list of ``steps`` numbers (now first); without it,
    the config's ``occ.mask_threshold``.
    """
    value = runtime.get("occ_threshold", config["occ"]["mask_threshold"])
    values = list(value) if isinstance(value, (list, tuple)) else [value] * steps
    if len(values) != steps:
        raise ManifestError(
            f"runtime.occ_threshold must be one number or {steps} (one per occupancy step), "
            f"got {len(values)}: {value!r}"
        )
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ManifestError(
            f"runtime.occ_threshold must be a number or a list of numbers, got {value!r}"
        ) from None
    if not all(0.0 < v < 1.0 for v in out):
        raise ManifestError(f"runtime.occ_threshold must be probabilities in (0, 1), got {value!r}")
    return out


def logit(p: float) -> float:
    if not 0.0 < p < 1.0:
        raise ManifestError(f"a mask threshold must be a probability in (0, 1), got {p}")
    return float(np.log(p / (1.0 - p)))


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two config dicts.

    A key only one side has is not a difference (a field added to the config after the other
    side was written keeps its default, which the exporter of that side used as well).
    """
    out: list[str] = []
    for k in sorted(set(a) & set(b)):
        va, vb = a[k], b[k]
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_differences(va, vb, f"{prefix}{k}.")
        elif _canon(va) != _canon(vb):
            out.append(f"{prefix}{k} ({_canon(va)!r} vs {_canon(vb)!r})")
    return out


def _canon(d: Any) -> Any:
    """Config dicts compare equal whether they went through JSON (lists) or not (tuples)."""
    if isinstance(d, Mapping):
        return {k: _canon(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_canon(v) for v in d]
    return d


@dataclass
class RuntimeSettings:
    """The manifest's ``runtime`` block, parsed and checked once: the numbers with which the
    runtime turns the graphs' outputs into the result (docs/RUNTIME.md "The runtime block").

    ``map_query_scores`` (MT,): per thing class, the score a map query needs to be in the
    result's map; ``motion_map_score``: the score a map query needs for motion to attend to it
    (the training's ``MAP_QUERY_SCORE``: two settings, so calibrating the map output does not
    change the forecasts); ``track_logit_offset`` (Nd + Nt, C): added to the track graph's class
    logits before the lifecycle reads the scores (``uniad calibrate tracks``; zero by
    default); ``occ_logit_threshold`` (T_o, 1, 1): one threshold per occupancy step (``uniad
    calibrate occ``); ``map_mask_logits`` (MT,) and ``map_stuff_logit``: the mask logits above
    which a cell belongs to a thing / the stuff class (``uniad calibrate map``);
    ``optimizer``: the collision optimizer's settings; ``overlap_split_threads``: written by
    the exporter for small, overhead-bound graphs (see ``Runtime``).
    """

    map_query_scores: np.ndarray
    motion_map_score: float
    track_logit_offset: np.ndarray
    occ_logit_threshold: np.ndarray
    map_mask_logits: np.ndarray
    map_stuff_logit: float
    optimizer: dict[str, Any]
    overlap_split_threads: bool

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any]) -> RuntimeSettings:
        """Parse ``manifest["runtime"]``; raises ``ManifestError`` naming the bad key."""
        config = manifest["config"]
        rt = manifest.get("runtime", {})
        sym = symbols(config)
        occ_thr = occ_thresholds(rt, config, int(config["occ"]["steps"]))
        mask_thr = per_thing_class(rt.get("map_mask_threshold", 0.5), "map_mask_threshold")
        return cls(
            map_query_scores=per_thing_class(
                rt.get("map_query_score", MAP_QUERY_SCORE), "map_query_score", probability=False
            ),
            motion_map_score=float(rt.get("motion_map_score", MAP_QUERY_SCORE)),
            track_logit_offset=track_logit_offset(rt, sym["Nd"], sym["Nt"]),
            occ_logit_threshold=np.array([logit(p) for p in occ_thr], np.float32)[:, None, None],
            map_mask_logits=np.array([logit(p) for p in mask_thr], np.float32),
            map_stuff_logit=logit(float(rt.get("map_stuff_threshold", 0.5))),
            optimizer=dict(config.get("optimizer", {})),
            overlap_split_threads=bool(rt.get("overlap_split_threads", False)),
        )

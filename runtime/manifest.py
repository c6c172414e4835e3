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
from pathlib import Path
from typing import Any

from uniad.graph_spec import GRAPHS, graph_specs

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
    calibration scripts' ``--write``. Returns the manifest's path."""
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

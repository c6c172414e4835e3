"""Writes ``manifest.json`` beside the exported ONNX graphs (format: ``runtime/manifest.py``).

Torch-free, so tests and tools can build a manifest without the model. The reader and the
validation live with the runtime (``uniad.runtime.manifest.load_manifest``); both sides share the
I/O description helper ``io_entries`` so they cannot drift apart.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from importlib import metadata
from pathlib import Path
from typing import Any

from uniad.conventions import (
    CLASSES,
    COMMANDS,
    MAP_CLASSES,
    MAP_QUERY_SCORE,
    BEVGrid,
    conventions_dict,
)
from uniad.graph_spec import GRAPHS, graph_specs
from uniad.runtime.manifest import (
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    MANIFEST_VERSION,
    io_entries,
    sha256_file,
)


def package_version() -> str:
    """The installed ``uniad-service`` version (``0.0.0`` when run from a bare checkout)."""
    try:
        return metadata.version("uniad-service")
    except metadata.PackageNotFoundError:
        return "0.0.0"


def content_version(graphs: dict[str, Any]) -> str:
    """Model version: the package version + the first 8 hex digits of a sha256 over the
    graphs' sha256s (``graphs``: the manifest's ``graphs`` block)."""
    content = hashlib.sha256("".join(graphs[n]["sha256"] for n in GRAPHS).encode()).hexdigest()
    return f"{package_version()}+{content[:8]}"


def build_manifest(
    out_dir: str | Path,
    config: dict[str, Any],
    files: dict[str, str],
    *,
    training: dict[str, Any] | None = None,
    source: dict[str, Any] | None = None,
    opset: int = 17,
    exporter: str = "",
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The manifest dict for graphs already written to ``out_dir`` (``files``: graph -> name).

    ``config`` is ``UniADConfig.to_dict()``; hashes and sizes are read from the files.
    """
    out = Path(out_dir)
    specs = graph_specs(config)
    graphs: dict[str, Any] = {}
    for name in GRAPHS:
        f = out / files[name]
        graphs[name] = {
            "file": files[name],
            "sha256": sha256_file(f),
            "size_bytes": f.stat().st_size,
            "inputs": io_entries(specs[name]["inputs"]),
            "outputs": io_entries(specs[name]["outputs"]),
        }
    bev = config["bev"]
    r = float(bev["range_m"])
    grid = BEVGrid(-r, r, -r, r, int(bev["bev_w"]), int(bev["bev_h"]))
    manifest: dict[str, Any] = {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "model": {
            "name": f"uniad-{config['name']}",
            "version": content_version(graphs),
        },
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "config_name": config["name"],
        "config": config,
        "training": training,
        "source": source or {},
        "opset": int(opset),
        "exporter": exporter,
        "graph_order": list(GRAPHS),
        "graphs": graphs,
        "classes": list(CLASSES),
        "map_classes": list(MAP_CLASSES),
        "commands": list(COMMANDS),
        "grid": grid.to_dict(),
        "conventions": conventions_dict(),
        "runtime": {
            "map_query_score": MAP_QUERY_SCORE,
            "motion_map_score": MAP_QUERY_SCORE,
            "map_mask_threshold": 0.5,
            "map_stuff_threshold": 0.5,
            "occ_threshold": float(config["occ"]["mask_threshold"]),
        },
    }
    if extra:
        manifest.update(extra)
    return manifest


def write_manifest(out_dir: str | Path, manifest: dict[str, Any]) -> Path:
    """Write ``out_dir/manifest.json`` (indented, keys in insertion order); returns its path."""
    path = Path(out_dir) / MANIFEST_NAME
    path.write_text(json.dumps(_jsonable(manifest), indent=2) + "\n")
    return path


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item") and callable(x.item):  # numpy scalars
        return x.item()
    return x

"""``uniad convert``: the official ``uniad_base_e2e.pth`` -> a servable model directory.

Reads an official checkpoint (the four-level seg head of ``uniad_base_e2e.pth`` or the
one-level ``uniad_base_e2e_seg_numlevel_1.pth``) and the official motion anchors
(``motion_anchor_infos_mode6.pkl``), builds the ``official`` config (``uniad.model.config``,
conventions ``official``) at the requested image size, maps every tensor
(``uniad.model.checkpoint.convert_official_state_dict``), and writes ``checkpoint.pt``, one
ONNX graph per task and ``manifest.json`` (with the model's LiDAR extrinsic) to the output
directory, which ``uniad serve --models DIR`` serves. docs/OFFICIAL.md describes the
conventions.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uniad.official import LIDAR2EGO_ROTATION, LIDAR2EGO_TRANSLATION, NUSCENES_IMAGE_HW

#: Tensors that identify an official UniAD checkpoint (any of them missing: not one).
SIGNATURE = (
    "img_backbone.conv1.weight",
    "pts_bbox_head.transformer.encoder.layers.0.attentions.0.sampling_offsets.weight",
    "seg_head.transformer.decoder.layers.0.attentions.1.attention_weights.weight",
    "motion_head.motionformer.map_interaction_layers.0.interaction_transformer.self_attn.in_proj_weight",
    "planning_head.attn_module.layers.0.linear1.weight",
)
SEG_LEVEL_KEY = "seg_head.transformer.decoder.layers.0.attentions.1.attention_weights.weight"


class ConvertError(ValueError):
    """An input ``uniad convert`` cannot use; the message says what it found and what to pass."""


def read_official_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """The state dict of an official checkpoint file (``{"state_dict": ...}`` as mmcv saves it,
    or a bare state dict); refuses anything else, saying what it found."""
    path = Path(path)
    if not path.is_file():
        raise ConvertError(f"--official {path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a non-checkpoint file
        raise ConvertError(
            f"--official {path} is not a PyTorch checkpoint that loads without running code "
            f"({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from None
    if isinstance(obj, dict) and "config" in obj and "model" in obj:
        raise ConvertError(
            f"--official {path} is a checkpoint of this project (config and model inside), not "
            "an official one; export it with uniad export --checkpoint"
        )
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        kind = type(obj).__name__
        keys = ", ".join(list(obj)[:6]) if isinstance(obj, dict) else ""
        raise ConvertError(
            f"--official {path} holds a {kind}{f' with keys {keys}' if keys else ''}, not a "
            "state dict of tensors; pass the official uniad_base_e2e.pth"
        )
    missing = [k for k in SIGNATURE if k not in sd]
    if missing:
        hint = f"its first keys are {', '.join(list(sd)[:4])}"
        raise ConvertError(
            f"--official {path} is not an official UniAD base_e2e checkpoint: it lacks "
            f"{', '.join(missing[:3])}; {hint}"
        )
    return sd


def seg_attn_levels(sd: dict[str, torch.Tensor], num_heads: int = 8, points: int = 4) -> int:
    """The seg head's deformable-attention level count in a checkpoint (4 or 1)."""
    rows = int(sd[SEG_LEVEL_KEY].shape[0])
    levels, rem = divmod(rows, num_heads * points)
    if rem or levels not in (1, 4):
        raise ConvertError(
            f"{SEG_LEVEL_KEY} has {rows} rows; expected {num_heads * points * 4} (uniad_base_e2e"
            f".pth, 4 levels) or {num_heads * points} (the one-level seg variant)"
        )
    return levels


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays, lists, tuples and dicts only (an anchors file cannot run code)."""

    ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("collections", "OrderedDict"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self.ALLOWED:
            raise ConvertError(
                f"the anchors file refers to {module}.{name}; it must hold only numpy arrays "
                "({'anchors_all': [4 arrays of (6, 12, 2)]})"
            )
        return super().find_class(module, name)


def read_anchors(path: str | Path, modes: int = 6, steps: int = 12) -> np.ndarray:
    """(4, modes, steps, 2) float32 from the official ``motion_anchor_infos_mode6.pkl``."""
    path = Path(path)
    if not path.is_file():
        raise ConvertError(f"--anchors {path}: no such file")
    try:
        with path.open("rb") as f:
            obj = _ArrayUnpickler(f).load()
    except ConvertError:
        raise
    except Exception as e:
        raise ConvertError(f"--anchors {path} is not a pickle of numpy arrays ({e})") from None
    groups = obj.get("anchors_all") if isinstance(obj, dict) else None
    if groups is None:
        found = (
            f"a dict with keys {sorted(obj)[:5]}" if isinstance(obj, dict) else type(obj).__name__
        )
        raise ConvertError(f"--anchors {path} holds {found}; expected {{'anchors_all': [...]}}")
    arr = np.asarray([np.asarray(g, np.float32) for g in groups])
    if arr.shape != (4, modes, steps, 2) or not np.isfinite(arr).all():
        raise ConvertError(
            f"--anchors {path}: anchors_all has shape {arr.shape}; expected 4 groups of "
            f"({modes}, {steps}, 2) finite values"
        )
    return arr


def convert(
    official_path: str | Path,
    anchors_path: str | Path,
    out_dir: str | Path,
    resize_hw: tuple[int, int] = NUSCENES_IMAGE_HW,
    progress: bool = True,
    export: bool = True,
) -> dict[str, Any]:
    """Convert and export; returns the manifest (or, with ``export=False``, the summary of the
    converted checkpoint only). Raises :class:`ConvertError` for unusable inputs."""
    from uniad.export.exporter import export_model
    from uniad.export.manifest import write_manifest
    from uniad.model.checkpoint import convert_official_state_dict, save_checkpoint
    from uniad.model.config import official
    from uniad.model.uniad import build_uniad

    sd = read_official_checkpoint(official_path)
    anchors = read_anchors(anchors_path)
    cfg = official(resize_hw)
    cfg.map.attn_levels = seg_attn_levels(sd)
    try:
        ours = convert_official_state_dict(sd, cfg)
    except ValueError as e:
        raise ConvertError(str(e)) from None
    model = build_uniad(cfg)
    missing, unexpected = model.load_state_dict(ours, strict=False)
    left = [k for k in missing if k != "motion_head.kmeans_anchors"]
    if left or unexpected:
        raise ConvertError(
            f"the converted state dict does not fit the official config: missing {left[:4]}, "
            f"unexpected {list(unexpected)[:4]}"
        )
    model.motion_head.set_anchors(anchors)
    model.eval()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    source = {
        "official_checkpoint": Path(official_path).name,
        "anchors": Path(anchors_path).name,
        "seg_attn_levels": cfg.map.attn_levels,
    }
    save_checkpoint(out / "checkpoint.pt", model, cfg, extra={"source": source})
    if not export:
        return {"config": cfg.to_dict(), "source": source}
    manifest = export_model(model, cfg, out, source=source, progress=progress, bf16_graphs=())
    manifest["runtime"]["lidar2ego"] = {
        "translation": list(LIDAR2EGO_TRANSLATION),
        "rotation": list(LIDAR2EGO_ROTATION),
    }
    write_manifest(out, manifest)
    return manifest

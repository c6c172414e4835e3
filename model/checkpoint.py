"""Checkpoints (config inside) and the name mapping to the official ``uniad_base_e2e.pth``.

``save_checkpoint`` / ``load_checkpoint``: one ``torch.save`` file holding ``format``,
``version``, ``config`` (``UniADConfig.to_dict()``, so the model can always be rebuilt from the
file), ``model`` (the state dict) and whatever the trainer adds (optimizer, scheduler, RNG,
progress). Written atomically (temporary file + rename), so an interrupted save never leaves a
truncated checkpoint.

Official names: ``official_mapping(model)`` gives, for every tensor of ours that has an official
counterpart, its official name (shapes are equal in the ``base`` config; tested against
``model/reference/uniad_base_e2e_state_dict.tsv``). ``coverage_report`` counts the official
tensors mapped per top-level official module and says why each unmapped one is unmapped;
``convert_official_state_dict`` turns an official state dict into ours. A converted model keeps
the official network, but the official weights were trained in the LiDAR frame (x right,
y forward) while this model's BEV grid is in the ego frame (x forward, y left): see
docs/MODEL.md, "Checkpoint mapping".
"""

from __future__ import annotations

import ast
import json
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from uniad.model.config import UniADConfig

CHECKPOINT_FORMAT = "uniad-checkpoint"
CHECKPOINT_VERSION = 1
#: The official tensor list shipped with the repository.
OFFICIAL_TSV = Path(__file__).parent / "reference" / "uniad_base_e2e_state_dict.tsv"


# --- checkpoints -------------------------------------------------------------------------------
def save_checkpoint(
    path: str | Path, model: nn.Module, cfg: UniADConfig, extra: dict[str, Any] | None = None
) -> Path:
    """Write ``{"format", "version", "config", "model", **extra}`` to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = dict(extra or {})
    clash = {"format", "version", "config", "model"} & set(payload)
    if clash:
        raise ValueError(f"extra must not override the checkpoint keys {sorted(clash)}")
    payload.update(
        format=CHECKPOINT_FORMAT,
        version=CHECKPOINT_VERSION,
        config=cfg.to_dict(),
        model=model.state_dict(),
    )
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by ``save_checkpoint``; checks it has a config and a model."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; train one with `uniad train` first")
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(
            f"{path} is not a uniad checkpoint (needs 'config' and 'model', has {keys}); an "
            "official UniAD .pth is converted with `uniad convert --official PTH --anchors PKL "
            "--out DIR`"
        )
    if ckpt.get("format", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: unknown checkpoint format {ckpt.get('format')!r}")
    return ckpt


def model_from_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> nn.Module:
    """Rebuild the UniAD of a checkpoint from its stored config and load its weights."""
    from uniad.model.uniad import build_uniad

    ckpt = load_checkpoint(path, map_location)
    model = build_uniad(UniADConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["model"])
    return model


# --- official names --------------------------------------------------------------------------
Rule = tuple[str, str | Callable[[re.Match[str]], str]]

#: Our name -> official name, first matching rule wins (modules not listed keep their name:
#: memory_bank, query_interact, seg_head, motion_head, occ_head, planning_head, criterion).
_RULES: list[Rule] = [
    (r"^image_encoder\.backbone\.", "img_backbone."),
    (r"^image_encoder\.neck\.", "img_neck."),
    (r"^bev_encoder\.(bev_embedding|positional_encoding)\.", r"pts_bbox_head.\1."),
    (r"^bev_encoder\.", "pts_bbox_head.transformer."),
    (r"^track_head\.(query_embedding|reference_points)\.", r"\1."),
    (
        r"^track_head\.layers\.(\d+)\.self_attn\.",
        r"pts_bbox_head.transformer.decoder.layers.\1.attentions.0.attn.",
    ),
    (
        r"^track_head\.layers\.(\d+)\.cross_attn\.",
        r"pts_bbox_head.transformer.decoder.layers.\1.attentions.1.",
    ),
    (
        r"^track_head\.layers\.(\d+)\.ffn\.0\.",
        r"pts_bbox_head.transformer.decoder.layers.\1.ffns.0.layers.0.0.",
    ),
    (
        r"^track_head\.layers\.(\d+)\.ffn\.2\.",
        r"pts_bbox_head.transformer.decoder.layers.\1.ffns.0.layers.1.",
    ),
    (
        r"^track_head\.layers\.(\d+)\.norm(\d)\.",
        lambda m: (
            f"pts_bbox_head.transformer.decoder.layers.{m.group(1)}.norms.{int(m.group(2)) - 1}."
        ),
    ),
    (r"^track_head\.", "pts_bbox_head."),
]

#: Official tensors that repeat another official tensor (the same constant): alias -> source.
OFFICIAL_ALIASES: dict[str, str] = {
    "pts_bbox_head.code_weights": "criterion.code_weights",
}

#: Official tensors with no counterpart here (regex on the official name) and why.
UNMAPPED_OFFICIAL: list[tuple[str, str]] = [
    (
        r"^img_backbone\.layer[34]\.\d+\.conv2\.conv_offset\.",
        "DCNv2 offset branch: mapped in the official config (backbone dcn_stages (3, 4)); a "
        "config without DCN stages has a plain 3x3 conv2 with the same conv2.weight",
    ),
    (
        r"^pts_bbox_head\.transformer\.reference_points\.",
        "unused by the official forward: UniAD's track decoder takes its reference points from "
        "the top-level reference_points (mapped)",
    ),
    (
        r"^seg_head\.bev_embedding\.",
        "unused by the official forward: the map head reads the BEV of the BEV encoder",
    ),
]


#: Official prediction/planning tensors with no counterpart here (prefix), and why.
UNMAPPED_OFFICIAL_PREDICTION: dict[str, str] = {
    "motion_head.layer_track_query_fuser.": "unused by the official forward (it takes the last "
    "track-query layer, track_query[:, -1])",
    "occ_head.transformer_decoder.post_norm.": "unused by the official forward (OccHead calls the "
    "decoder layers one by one and never applies post_norm)",
}

#: Our tensors (prefix) that are copies of an official tensor of another module (converted by
#: copying): ours -> official.
COPIED_FROM_OFFICIAL: dict[str, str] = {
    "occ_head.boxes_query_embedding_layer.": "motion_head.boxes_query_embedding_layer.",
    "planning_head.positional_encoding.": "pts_bbox_head.positional_encoding.",
}

#: Our tensors that the official state dict does not hold (loaded from a file officially).
OURS_ONLY_PREDICTION: dict[str, str] = {
    "motion_head.kmeans_anchors": "official: read from motion_anchor_infos_mode6.pkl, here a "
    "buffer computed from the training data (model.anchors)",
}


def official_name(key: str) -> str | None:
    """The official name of one of our state-dict keys, or None when it has none."""
    if any(key == k or key.startswith(k) for k in OURS_ONLY_PREDICTION):
        return None
    for ours, official in COPIED_FROM_OFFICIAL.items():
        if key.startswith(ours):
            return official + key[len(ours) :]
    for pattern, repl in _RULES:
        if re.match(pattern, key):
            return re.sub(pattern, repl, key, count=1)
    return key


def official_mapping(model: nn.Module) -> dict[str, str]:
    """``{our state-dict key: official key}`` for every tensor of ours with an official name.

    Several of ours may read the same official tensor (``COPIED_FROM_OFFICIAL``). Keys are not checked against the official list here; see
    ``coverage_report``.
    """
    out = {}
    for key in model.state_dict():
        name = official_name(key)
        if name is not None:
            out[key] = name
    return out


def read_official_tsv(tsv_path: str | Path = OFFICIAL_TSV) -> dict[str, tuple[int, ...]]:
    """``{official key: shape}`` from the reference tensor list (``key<TAB>[d0, d1, ...]``)."""
    shapes: dict[str, tuple[int, ...]] = {}
    for i, line in enumerate(Path(tsv_path).read_text().splitlines()):
        if not line.strip():
            continue
        parts = line.split("\t")
        if len(parts) < 2:
            raise ValueError(f"{tsv_path}:{i + 1}: expected 'name<TAB>[shape]', got {line!r}")
        shapes[parts[0]] = tuple(int(x) for x in ast.literal_eval(parts[1]))
    return shapes


def _unmapped_reason(key: str) -> str | None:
    for prefix, reason in UNMAPPED_OFFICIAL_PREDICTION.items():
        if key.startswith(prefix):
            return reason
    for pattern, reason in UNMAPPED_OFFICIAL:
        if re.match(pattern, key):
            return reason
    return None


def coverage_report(model: nn.Module, tsv_path: str | Path = OFFICIAL_TSV) -> dict[str, Any]:
    """How much of the official checkpoint maps onto ``model`` (build it from ``base()``).

    Returns:
        ``{"modules": {official top-level module: {"mapped", "total", "unmapped":
        [{"key", "shape", "reason"}]}}, "mapped", "total", "explained_unmapped",
        "unexplained_unmapped", "shape_mismatches": [...], "ours_without_official": [...]}``.
        An official tensor counts as mapped when one of ours has its name and its shape (or it
        is an alias of a mapped tensor); ``num_batches_tracked`` counters count like any other.
    """
    official = read_official_tsv(tsv_path)
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    mapping = official_mapping(model)
    mismatches = []
    hit: set[str] = set()
    for key, name in mapping.items():
        if name not in official:
            continue
        if official[name] == ours[key]:
            hit.add(name)
        else:
            mismatches.append(
                {
                    "ours": key,
                    "official": name,
                    "ours_shape": ours[key],
                    "official_shape": official[name],
                }
            )
    for alias, source in OFFICIAL_ALIASES.items():
        if alias in official and source in hit and official[alias] == official[source]:
            hit.add(alias)
    modules: dict[str, dict[str, Any]] = {}
    unexplained = 0
    for name, shape in official.items():
        top = name.split(".")[0]
        m = modules.setdefault(top, {"mapped": 0, "total": 0, "unmapped": []})
        m["total"] += 1
        if name in hit:
            m["mapped"] += 1
            continue
        reason = _unmapped_reason(name)
        if reason is None:
            unexplained += 1
            reason = "UNEXPLAINED: no tensor of ours has this name and shape"
        m["unmapped"].append({"key": name, "shape": shape, "reason": reason})
    without = []
    for key in ours:
        name = mapping.get(key)
        if name is None:
            reason = next(
                (r for k, r in OURS_ONLY_PREDICTION.items() if key.startswith(k)),
                "not in the official model",
            )
            without.append({"key": key, "reason": reason})
        elif name not in official:
            without.append({"key": key, "reason": f"its official name {name} is not in the list"})
    total = len(official)
    mapped = sum(m["mapped"] for m in modules.values())
    return {
        "modules": modules,
        "mapped": mapped,
        "total": total,
        "explained_unmapped": total - mapped - unexplained,
        "unexplained_unmapped": unexplained,
        "shape_mismatches": mismatches,
        "ours_without_official": without,
    }


def format_coverage(report: dict[str, Any]) -> str:
    """A plain-text table of ``coverage_report`` per top-level official module."""
    lines = [f"{'official module':<18} {'mapped':>7} {'total':>6} {'coverage':>9}"]
    for top, m in report["modules"].items():
        pct = 100.0 * m["mapped"] / max(1, m["total"])
        lines.append(f"{top:<18} {m['mapped']:>7} {m['total']:>6} {pct:>8.1f}%")
    pct = 100.0 * report["mapped"] / max(1, report["total"])
    lines.append(f"{'all':<18} {report['mapped']:>7} {report['total']:>6} {pct:>8.1f}%")
    return "\n".join(lines)


def convert_official_state_dict(
    official_sd: dict[str, Tensor], cfg: UniADConfig | None = None, strict: bool = True
) -> dict[str, Tensor]:
    """An official ``uniad_base_e2e.pth`` state dict -> a state dict of ``build_uniad(cfg)``.

    ``cfg`` defaults to ``base()``. Tensors of ours without an official counterpart (the
    k-means anchors) are left out (load with ``strict=False`` or set them afterwards). With
    ``strict``, a missing official tensor or a shape mismatch raises, naming the tensor.
    """
    from uniad.model.config import base
    from uniad.model.uniad import build_uniad

    with torch.device("meta"):
        model = build_uniad(cfg or base())
    ours = model.state_dict()
    out: dict[str, Tensor] = {}
    problems = []
    for key, name in official_mapping(model).items():
        src = official_sd.get(name)
        if src is None:
            src = official_sd.get(next((a for a, s in OFFICIAL_ALIASES.items() if s == name), ""))
        if src is None:
            problems.append(f"{name} (for {key}) is missing")
            continue
        if name.endswith("seg_head.transformer.level_embeds") and src.shape[0] > ours[key].shape[0]:
            # the official transformer keeps 4 level embeddings whatever its attention's level
            # count; only the first is ever added (one BEV level)
            src = src[: ours[key].shape[0]]
        if tuple(src.shape) != tuple(ours[key].shape):
            problems.append(
                f"{name}: shape {tuple(src.shape)} != ours {tuple(ours[key].shape)} ({key})"
            )
            continue
        out[key] = src.detach().clone().to(ours[key].dtype)
    if strict and problems:
        raise ValueError(
            f"{len(problems)} official tensors do not fit (is this uniad_base_e2e.pth and cfg "
            f"the base config?): " + "; ".join(problems[:5])
        )
    return out


def load_model(
    checkpoint: Path | None = None, config_name: str | None = None, seed: int = 0
) -> tuple[Any, Any, dict[str, Any] | None]:
    """``(model, cfg, training_info)`` from a checkpoint or a seeded random init (eval mode).

    A checkpoint carries its own config; ``config_name``, when given, must match it.
    """
    from uniad.model.config import get_config

    if checkpoint is not None:
        from uniad.model.uniad import build_uniad

        ckpt = load_checkpoint(Path(checkpoint))  # FileNotFoundError / ValueError, with the fix
        cfg = UniADConfig.from_dict(ckpt["config"])
        if config_name is not None and cfg.name != config_name:
            raise ValueError(
                f"--config {config_name} but {checkpoint} holds a {cfg.name!r} model; pass "
                f"--config {cfg.name}"
            )
        model = build_uniad(cfg)
        model.load_state_dict(ckpt["model"])
        info = {k: ckpt[k] for k in ("train_info", "progress", "train_settings") if k in ckpt}
        info = _json_safe(info) or None
    else:
        from uniad.model.uniad import build_uniad

        cfg = get_config(config_name or "nano")
        torch.manual_seed(seed)
        model = build_uniad(cfg)
        info = None
    model.eval()
    return model, cfg, info


def _json_safe(x: Any) -> Any:
    try:
        json.dumps(x)
        return x
    except TypeError:
        return json.loads(json.dumps(x, default=str))

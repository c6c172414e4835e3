"""Parameters and FLOPs per module (``uniad info``), counted on the exported graph modules.

FLOPs are those of ``torch.utils.flop_counter.FlopCounterMode`` (2 x multiply-accumulates of
matrix products and convolutions; element-wise ops, softmax, normalisation and ``grid_sample``
are not counted) for one frame with ``uniad.model.graphs.example_inputs``: batch 1, six cameras, all
detection queries and track slots, every agent slot. The count depends only on shapes, so the
model can live on the meta device (no memory for the base config's weights).

Modules (docs/ARCHITECTURE.md, ``uniad info --json``): ``backbone`` (ResNet), ``neck`` (FPN),
``bev_encoder`` (BEVFormer encoder, without backbone and neck), ``track`` (TrackFormer + memory
bank + QIM: the ``track`` and ``track_update`` graphs), ``map``, ``motion``, ``occ``,
``planner``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode

from uniad.model.config import UniADConfig, get_config
from uniad.model.graphs import build_graphs, example_inputs
from uniad.model.uniad import UniAD, build_uniad

MODULES: tuple[str, ...] = (
    "backbone",
    "neck",
    "bev_encoder",
    "track",
    "map",
    "motion",
    "occ",
    "planner",
)


def module_parts(model: UniAD) -> dict[str, list[nn.Module]]:
    """The sub-modules of the model that make up each reported module."""
    return {
        "backbone": [model.image_encoder.backbone],
        "neck": [model.image_encoder.neck],
        "bev_encoder": [model.bev_encoder],
        "track": [model.track_head, model.memory_bank, model.query_interact],
        "map": [model.seg_head],
        "motion": [model.motion_head],
        "occ": [model.occ_head],
        "planner": [model.planning_head],
    }


def module_params(model: UniAD) -> dict[str, int]:
    """Parameter count (trainable or not, no buffers) of each module of ``MODULES``."""
    return {
        name: sum(p.numel() for m in mods for p in m.parameters())
        for name, mods in module_parts(model).items()
    }


def _count(fn: Any, *args: Tensor) -> int:
    # no torch.no_grad() here: the counter's module tracker trips over parameter views made
    # under no_grad; module_flops turns requires_grad off instead
    with FlopCounterMode(display=False) as counter:
        fn(*args)
    return int(counter.get_total_flops())


def module_flops(model: UniAD, cfg: UniADConfig) -> dict[str, float]:
    """GFLOPs of one frame per module of ``MODULES`` (the model may be on the meta device)."""
    dev = next(model.parameters()).device
    was_training = model.training
    requires = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        return _module_flops(model, cfg, dev)
    finally:
        for p, r in zip(model.parameters(), requires, strict=True):
            p.requires_grad_(r)
        model.train(was_training)


def _module_flops(model: UniAD, cfg: UniADConfig, dev: torch.device) -> dict[str, float]:
    graphs = build_graphs(model.eval())

    def inputs(graph: str) -> tuple[Tensor, ...]:
        return tuple(x.to(dev) for x in example_inputs(cfg, graph))

    images, *bev_rest = inputs("bev_encoder")
    flat = images.flatten(0, 1)  # (6, 3, Hi, Wi)
    backbone, neck = model.image_encoder.backbone, model.image_encoder.neck
    c_feats = backbone(flat)
    feats = model.image_encoder(images)
    flops = {
        "backbone": _count(backbone, flat),
        "neck": _count(lambda x: neck(list(x)), c_feats),
        "bev_encoder": _count(lambda *a: _bev_encoder(model, feats, *a), *bev_rest),
        "track": _count(graphs["track"], *inputs("track"))
        + _count(graphs["track_update"], *inputs("track_update")),
    }
    for name, graph in (
        ("map", "map"),
        ("motion", "motion"),
        ("occ", "occ"),
        ("planner", "planner"),
    ):
        flops[name] = _count(graphs[graph], *inputs(graph))
    return {k: v / 1e9 for k, v in flops.items()}


def _bev_encoder(model: Any, feats: list[Tensor], *rest: Tensor) -> Tensor:
    """The BEV encoder on the ``bev_encoder`` graph's inputs after the images (the official
    graph's are lidar2img, prev_bev, prev_bev_valid, can_bus, bev_shift: no prev2curr)."""
    if model.bev_encoder.temporal == "official":
        l2i, prev, valid, can, shift = rest
        return model.bev_encoder(feats, l2i, prev, valid, None, can, bev_shift=shift)
    return model.bev_encoder(feats, *rest)


def model_info(cfg: UniADConfig | str, device: str | torch.device = "meta") -> dict[str, Any]:
    """``{"config", "total_params", "modules": {name: {"params", "gflops"}}}`` of a config.

    ``device="meta"`` (default) builds the model without allocating its weights.
    """
    cfg = get_config(cfg) if isinstance(cfg, str) else cfg
    with torch.device(device):
        model = build_uniad(cfg)
    model.to(device)  # buffers made from numpy are created on the CPU even under the context
    params = module_params(model)
    flops = module_flops(model, cfg)
    return {
        "config": cfg.name,
        "total_params": int(sum(p.numel() for p in model.parameters())),
        "modules": {
            name: {"params": int(params[name]), "gflops": round(float(flops[name]), 3)}
            for name in MODULES
        },
    }

"""One ``nn.Module`` per exported task graph (``uniad.graph_spec.GRAPHS``), built from a UniAD.

Each wrapper's ``forward`` takes the graph's inputs in spec order and returns a tuple of its
outputs in spec order; the exporter (``torch.onnx.export`` with the spec's names) and the
runtime's torch backend use exactly these modules, so what is exported, what is measured and
what is served are the same computation. The wrappers share parameters with the model (no
copies). ``example_inputs(cfg, graph)`` builds realistic inputs with the spec's shapes and
dtypes: valid masks on part of the slots, identity ego motion, and projection matrices of the
default nuScenes rig scaled to the model's input size.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import ego2img, transform
from uniad.graph_spec import GRAPHS, graph_specs
from uniad.model.config import UniADConfig
from uniad.model.uniad import UniAD
from uniad.official import lidar2ego_matrix


class BEVEncoderGraph(nn.Module):
    """``bev_encoder``: image backbone + FPN + BEV encoder -> ``(bev,)``."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.image_encoder, self.bev_encoder = model.image_encoder, model.bev_encoder

    def forward(
        self,
        images: Tensor,
        ego2img: Tensor,
        prev_bev: Tensor,
        prev_bev_valid: Tensor,
        prev2curr: Tensor,
        can_bus: Tensor,
    ) -> tuple[Tensor]:
        feats = self.image_encoder(images)
        return (self.bev_encoder(feats, ego2img, prev_bev, prev_bev_valid, prev2curr, can_bus),)


class OfficialBEVEncoderGraph(nn.Module):
    """``bev_encoder`` of an official-conventions model: image backbone + FPN + BEV encoder
    -> ``(bev, img_feat_l0, ...)`` (the FPN levels are outputs for ``uniad trace``)."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.image_encoder, self.bev_encoder = model.image_encoder, model.bev_encoder

    def forward(
        self,
        images: Tensor,
        lidar2img: Tensor,
        prev_bev: Tensor,
        prev_bev_valid: Tensor,
        can_bus: Tensor,
        bev_shift: Tensor,
    ) -> tuple[Tensor, ...]:
        feats = self.image_encoder(images)
        bev = self.bev_encoder(
            feats, lidar2img, prev_bev, prev_bev_valid, None, can_bus, bev_shift=bev_shift
        )
        return (bev, *feats)


class TrackGraph(nn.Module):
    """``track``: TrackFormer over detection + slot + ego queries -> the 7 candidate outputs."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.track_head = model.track_head

    def forward(
        self, bev: Tensor, track_query: Tensor, track_ref: Tensor, track_mask: Tensor
    ) -> tuple[Tensor, ...]:
        o = self.track_head(bev, track_query, track_ref, track_mask)
        return (
            o["cls_logits"],
            o["box_code"],
            o["ref_points"],
            o["query_feat"],
            o["query_pos"],
            o["sdc_box_code"],
            o["sdc_query"],
        )


class TrackUpdateGraph(nn.Module):
    """``track_update``: memory bank + QIM over the slots."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.memory_bank, self.query_interact = model.memory_bank, model.query_interact

    def forward(
        self,
        query_feat: Tensor,
        query_pos: Tensor,
        track_mask: Tensor,
        memory: Tensor,
        memory_mask: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        agent_queries, entry = self.memory_bank(query_feat, track_mask, memory, memory_mask)
        nxt = self.query_interact(agent_queries, query_feat, query_pos, track_mask)
        return agent_queries, nxt, entry


class OfficialTrackGraph(TrackGraph):
    """``track`` of an official-conventions model: also each candidate's input content query
    (``query_content``, the official QIM's residual base) and the ego query's class logits
    (``sdc_cls_logits``: the official tracker scores it with the other queries)."""

    def forward(
        self, bev: Tensor, track_query: Tensor, track_ref: Tensor, track_mask: Tensor
    ) -> tuple[Tensor, ...]:
        o = self.track_head(bev, track_query, track_ref, track_mask)
        return (
            o["cls_logits"],
            o["box_code"],
            o["ref_points"],
            o["query_feat"],
            o["query_pos"],
            o["query_content"],
            o["sdc_box_code"],
            o["sdc_query"],
            o["sdc_cls_logits"],
        )


class OfficialTrackUpdateGraph(TrackUpdateGraph):
    """``track_update`` of an official-conventions model: the memory bank refines the decoder
    output embeddings, and QIM adds its content update to the slots' input content queries
    (``query_content``; the official ``QueryInteractionModule``)."""

    def forward(  # type: ignore[override]
        self,
        query_feat: Tensor,
        query_pos: Tensor,
        query_content: Tensor,
        track_mask: Tensor,
        memory: Tensor,
        memory_mask: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        agent_queries, entry = self.memory_bank(query_feat, track_mask, memory, memory_mask)
        nxt = self.query_interact(agent_queries, query_content, query_pos, track_mask)
        return agent_queries, nxt, entry


class MapGraph(nn.Module):
    """``map``: MapFormer -> Q_M, classes, boxes, thing and stuff mask logits."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.seg_head = model.seg_head

    def forward(self, bev: Tensor) -> tuple[Tensor, ...]:
        o = self.seg_head(bev)
        return (
            o["map_queries"],
            o["map_cls_logits"],
            o["map_boxes"],
            o["map_thing_masks"],
            o["map_stuff_masks"],
        )


class OfficialMapGraph(nn.Module):
    """``map`` of an official-conventions model (``MapFormer.forward_official``): Q_M and its
    learned positions, classes, boxes, the top-k things' index and scores, their ReLU masks
    and the stuff mask (``uniad.graph_spec.official_map_graph``)."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.seg_head = model.seg_head

    def forward(self, bev: Tensor) -> tuple[Tensor, ...]:
        o = self.seg_head.forward_official(bev)
        return (
            o["map_queries"],
            o["map_query_pos"],
            o["map_cls_logits"],
            o["map_boxes"],
            o["map_thing_index"],
            o["map_thing_scores"],
            o["map_thing_masks"],
            o["map_stuff_masks"],
        )


class MotionGraph(nn.Module):
    """``motion``: MotionFormer over the agent slots and the ego row."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.motion_head = model.motion_head

    def forward(
        self,
        bev: Tensor,
        agent_queries: Tensor,
        agent_boxes: Tensor,
        agent_labels: Tensor,
        agent_mask: Tensor,
        sdc_query: Tensor,
        sdc_box: Tensor,
        map_queries: Tensor,
        map_boxes: Tensor,
        map_mask: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        o = self.motion_head(
            bev,
            agent_queries,
            agent_boxes,
            agent_labels,
            agent_mask,
            sdc_query,
            sdc_box,
            map_queries,
            map_boxes,
            map_mask,
        )
        return o["traj"], o["traj_logits"], o["motion_queries"]


class OfficialMotionGraph(nn.Module):
    """``motion`` of an official-conventions model (``MotionHead.forward_official``; spec
    ``uniad.graph_spec.official_motion_graph``)."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.motion_head = model.motion_head

    def forward(
        self,
        bev: Tensor,
        agent_queries: Tensor,
        agent_boxes: Tensor,
        agent_labels: Tensor,
        agent_mask: Tensor,
        sdc_query: Tensor,
        sdc_box: Tensor,
        sdc_label: Tensor,
        map_queries: Tensor,
        map_query_pos: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        o = self.motion_head.forward_official(
            bev,
            agent_queries,
            agent_boxes,
            agent_labels,
            agent_mask,
            sdc_query,
            sdc_box,
            sdc_label,
            map_queries,
            map_query_pos,
        )
        return o["traj"], o["traj_scores"], o["motion_queries"]


class OccGraph(nn.Module):
    """``occ``: OccFormer -> instance occupancy logits per agent slot."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.occ_head = model.occ_head

    def forward(
        self,
        bev: Tensor,
        agent_queries: Tensor,
        motion_queries: Tensor,
        agent_boxes: Tensor,
        agent_mask: Tensor,
    ) -> tuple[Tensor]:
        o = self.occ_head(bev, agent_queries, motion_queries, agent_boxes, agent_mask)
        return (o["occ_logits"],)


class PlannerGraph(nn.Module):
    """``planner``: the planning head -> raw plan waypoints."""

    def __init__(self, model: UniAD) -> None:
        super().__init__()
        self.planning_head = model.planning_head

    def forward(
        self, bev: Tensor, sdc_query: Tensor, sdc_motion_queries: Tensor, command: Tensor
    ) -> tuple[Tensor]:
        o = self.planning_head(bev, sdc_query, sdc_motion_queries, command)
        return (o["plan"],)


_WRAPPERS: dict[str, type[nn.Module]] = {
    "bev_encoder": BEVEncoderGraph,
    "track": TrackGraph,
    "track_update": TrackUpdateGraph,
    "map": MapGraph,
    "motion": MotionGraph,
    "occ": OccGraph,
    "planner": PlannerGraph,
}
assert tuple(_WRAPPERS) == GRAPHS, "model.graphs must wrap every graph of uniad.graph_spec"


def build_graphs(model: UniAD) -> dict[str, nn.Module]:
    """``{graph name: wrapper}`` in execution order, sharing the model's parameters.

    Each wrapper takes the model's current train / eval mode without changing its children
    (exporters switch to eval and restore the wrapper's mode recursively afterwards, so a
    wrapper left in the default training mode would turn dropout on in the shared modules).
    Call ``uniad.model.eval()`` before exporting or running the graphs.
    """
    return {name: build_graph(model, name) for name in GRAPHS}


def build_graph(model: UniAD, graph: str) -> nn.Module:
    """One graph wrapper; raises with the known names for an unknown graph."""
    if graph not in _WRAPPERS:
        raise ValueError(f"unknown graph {graph!r}; expected one of {', '.join(GRAPHS)}")
    wrappers = _WRAPPERS
    if graph == "bev_encoder" and model.bev_encoder.temporal == "official":
        wrappers = {**_WRAPPERS, "bev_encoder": OfficialBEVEncoderGraph}
    if model.config.conventions == "official":
        wrappers = {
            **wrappers,
            "track": OfficialTrackGraph,
            "track_update": OfficialTrackUpdateGraph,
        }
    if model.config.conventions == "official":
        wrappers = {**wrappers, "map": OfficialMapGraph}
    if model.config.conventions == "official":
        wrappers = {**wrappers, "motion": OfficialMotionGraph}
    wrapper = wrappers[graph](model)
    wrapper.training = model.training  # this module only; see build_graphs
    return wrapper


def rig_ego2img(image_size_hw: tuple[int, int]) -> np.ndarray:
    """(6, 4, 4) float32 ego -> pixel projections of the default rig for an input size."""
    hi, wi = image_size_hw
    rig = default_rig((wi, hi))
    mats = [
        ego2img(rig[c].intrinsic, transform(rig[c].translation, rig[c].rotation)) for c in CAMERAS
    ]
    return np.stack(mats).astype(np.float32)


def example_inputs(
    cfg: UniADConfig | dict[str, Any], graph: str, seed: int = 0
) -> tuple[Tensor, ...]:
    """Realistic inputs of one graph, in spec order, with the spec's shapes and dtypes.

    Features are standard-normal; masks mark the first half of the slots (and 3 of 4 memory
    entries) valid; ``prev2curr`` is a 1 m forward step with a small yaw; agent boxes are
    car-sized boxes inside the BEV range; map boxes are small boxes in [0, 1].
    """
    c = cfg if isinstance(cfg, dict) else cfg.to_dict()
    spec = graph_specs(c)
    if graph not in spec:
        raise ValueError(f"unknown graph {graph!r}; expected one of {', '.join(GRAPHS)}")
    g = torch.Generator().manual_seed(seed)
    half_range = float(c["bev"]["range_m"])
    out = []
    for name, shape, dtype in spec[graph]["inputs"]:
        out.append(_example(name, shape, dtype, c, g, half_range))
    return tuple(out)


def _example(
    name: str,
    shape: tuple[int, ...],
    dtype: str,
    cfg: dict[str, Any],
    g: torch.Generator,
    half_range: float,
) -> Tensor:
    def randn() -> Tensor:
        return torch.randn(shape, generator=g)

    def rand() -> Tensor:
        return torch.rand(shape, generator=g)

    def first_half() -> Tensor:
        m = torch.zeros(shape)
        m[:, : max(1, shape[1] // 2)] = 1.0
        return m

    if name == "ego2img":
        return torch.from_numpy(rig_ego2img(tuple(cfg["image_size_hw"])))[None]
    if name == "lidar2img":
        e2i = rig_ego2img(tuple(cfg["image_size_hw"])).astype(np.float64)
        return torch.from_numpy((e2i @ lidar2ego_matrix()).astype(np.float32))[None]
    if name == "bev_shift":
        a = -1.5 * np.pi / 180  # a 1.5 degree turn, as the example can_bus
        return torch.tensor([[0.004, -0.01, np.cos(a), np.sin(a)]], dtype=torch.float32)
    if name == "prev_bev_valid":
        return torch.ones(shape)
    if name == "prev2curr":
        yaw = 0.02
        m = torch.eye(4)
        m[0, 0], m[0, 1], m[1, 0], m[1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
        m[0, 3] = -1.0  # the ego moved 1 m forward: old points are 1 m further back
        return m[None]
    if name == "can_bus" and cfg.get("conventions") == "official":
        v = torch.zeros(shape)  # uniad.official layout: a 2 m step at yaw 90 deg, 1.5 deg turn
        v[0, [0, 1, 3, 13, 16, 17]] = torch.tensor([0.1, 2.0, 1.0, 4.0, np.pi / 2, 1.5])
        return v
    if name == "can_bus":
        v = torch.zeros(shape)
        v[0, [0, 4, 5, 10, 11, 13]] = torch.tensor([1.0, 2.0, 2.0, 0.5, 1.0, 1.0])
        return v
    if name in ("track_mask", "agent_mask", "map_mask"):
        return first_half()
    if name == "memory_mask":
        m = torch.zeros(shape)
        m[:, : max(1, shape[1] // 2), 1:] = 1.0
        return m
    if name == "track_ref":
        return 0.2 + 0.6 * rand()
    if name in ("agent_boxes", "sdc_box"):
        n = shape[1]
        box = torch.zeros(shape)
        if name == "agent_boxes":
            box[0, :, 0:2] = (rand()[0, :, 0:2] * 2 - 1) * 0.8 * half_range
            box[0, :, 6] = (rand()[0, :, 6] * 2 - 1) * np.pi
            box[0, :, 7:9] = randn()[0, :, 7:9] * 3.0
        else:
            box[0, :, 7] = 3.0
        box[0, :, 2] = 0.8
        box[0, :, 3:6] = torch.tensor([1.9, 4.5, 1.6]).expand(n, 3)
        return box
    if name == "sdc_label":  # official motion: the ego query's predicted class
        return torch.randint(0, int(cfg["track"]["num_classes"]), shape, generator=g)
    if name == "agent_labels":
        return torch.randint(0, int(cfg["track"]["num_classes"]), shape, generator=g)
    if name == "map_boxes":
        b = rand()
        b[..., 2:] = 0.02 + 0.1 * b[..., 2:]
        return b
    if name == "command":
        return torch.full(shape, 2, dtype=torch.int64)
    if dtype == "int64":
        raise ValueError(f"no example rule for int64 input {name!r}")
    return randn()

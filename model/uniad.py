"""UniAD assembled: image encoder, BEV encoder, TrackFormer, memory bank + QIM, MapFormer,
MotionFormer, OccFormer and the Planner, with the per-graph pieces and the training stages.

Attribute names follow the official model where it has one (``query_interact``,
``memory_bank``, ``seg_head``, ``motion_head``, ``occ_head``, ``planning_head``, ``criterion``);
the official ``img_backbone`` / ``img_neck`` live in ``image_encoder.backbone`` / ``.neck``, the
official ``pts_bbox_head`` is split into ``bev_encoder`` (its ``transformer.encoder``, BEV
queries and embeddings) and ``track_head`` (its decoder and branches, plus the official
top-level ``query_embedding`` and ``reference_points``). ``uniad.model.checkpoint.official_mapping``
lists the correspondence tensor by tensor.

Inference does not go through this class: the runtime orchestrator runs the per-task graphs of
``uniad.model.graphs`` (the same modules). Training runs clips through it with ``uniad.model.clip``, whose
losses come from ``uniad.model.criterion``; the network keeps only the official track criterion
(``criterion``, the TrackFormer loss, whose ``code_weights`` are a checkpoint tensor).
"""

from __future__ import annotations

import numpy as np
from torch import Tensor, nn

from uniad.model.bev_encoder import build_bev_encoder, build_image_encoder
from uniad.model.config import UniADConfig
from uniad.model.losses.track_loss import TrackLoss
from uniad.model.memory_bank import MemoryBank
from uniad.model.query_interaction import QueryInteractionModule
from uniad.model.track_former import TrackFormer

#: Stage-1 modules (tracking + mapping, with the image and BEV encoders).
STAGE1_MODULES = (
    "image_encoder",
    "bev_encoder",
    "track_head",
    "memory_bank",
    "query_interact",
    "seg_head",
)
#: Modules frozen in stage 2 (the paper freezes the image and BEV encoders).
STAGE2_FROZEN = ("image_encoder", "bev_encoder")
#: Modules trained only in stage 2.
STAGE2_ONLY = ("motion_head", "occ_head", "planning_head")


class UniAD(nn.Module):
    """The whole model. Built by ``build_uniad(cfg)``; see the module docstring for names.

    Args (modules, as built by the factories): image_encoder, bev_encoder, track_head,
    memory_bank, query_interact, seg_head, motion_head, occ_head, planning_head; the track
    criterion (``criterion``, holding the official ``code_weights``); track_capacity Nt,
    memory_len L.
    """

    def __init__(
        self,
        *,
        config: UniADConfig,
        image_encoder: nn.Module,
        bev_encoder: nn.Module,
        track_head: TrackFormer,
        memory_bank: MemoryBank,
        query_interact: QueryInteractionModule,
        seg_head: nn.Module,
        motion_head: nn.Module,
        occ_head: nn.Module,
        planning_head: nn.Module,
        criterion: TrackLoss,
        track_capacity: int,
        memory_len: int,
    ) -> None:
        super().__init__()
        self.config = config
        self.image_encoder = image_encoder
        self.bev_encoder = bev_encoder
        self.track_head = track_head
        self.memory_bank = memory_bank
        self.query_interact = query_interact
        self.seg_head = seg_head
        self.motion_head = motion_head
        self.occ_head = occ_head
        self.planning_head = planning_head
        self.criterion = criterion  # the official name of the track criterion
        self.track_capacity, self.memory_len = track_capacity, memory_len

    # --- per-graph pieces (model.graphs wraps exactly these) -------------------------------
    def encode_bev(
        self,
        images: Tensor,
        ego2img: Tensor,
        prev_bev: Tensor,
        prev_bev_valid: Tensor,
        prev2curr: Tensor,
        can_bus: Tensor,
    ) -> Tensor:
        """The ``bev_encoder`` graph: images (B, 6, 3, Hi, Wi) ... -> bev (B, H*W, D)."""
        feats = self.image_encoder(images)
        return self.bev_encoder(feats, ego2img, prev_bev, prev_bev_valid, prev2curr, can_bus)

    def track_update(
        self,
        query_feat: Tensor,
        query_pos: Tensor,
        track_mask: Tensor,
        memory: Tensor,
        memory_mask: Tensor,
    ) -> dict[str, Tensor]:
        """The ``track_update`` graph (memory bank, then QIM) over the Nt slots.

        Args: query_feat / query_pos (B, Nt, D) of the slots, track_mask (B, Nt), memory
        (B, Nt, L, D) newest last, memory_mask (B, Nt, L).

        Returns: ``agent_queries`` (B, Nt, D) Q_A, ``next_track_query`` (B, Nt, 2D),
        ``memory_entry`` (B, Nt, D).
        """
        agent_queries, entry = self.memory_bank(query_feat, track_mask, memory, memory_mask)
        nxt = self.query_interact(agent_queries, query_feat, query_pos, track_mask)
        return {"agent_queries": agent_queries, "next_track_query": nxt, "memory_entry": entry}

    # --- training --------------------------------------------------------------------------
    def freeze_for_stage(self, stage: int, freeze_track: bool = False) -> None:
        """Set ``requires_grad`` for a training stage.

        Stage 1: image encoder, BEV encoder, TrackFormer (+ memory bank, QIM) and MapFormer
        train; the motion, occupancy and planning heads are frozen (they get no loss).
        Stage 2: everything trains except the image encoder and the BEV encoder (paper Sec. 4).
        ``freeze_track`` (stage 2 only, not in the paper) also freezes TrackFormer, the memory
        bank, QIM and MapFormer: stage 2 then trains motion, occupancy and planning on stage 1's
        tracks and map as they are. With ``config.planner.plan_only`` (the planning-only
        ablation) stage 2 trains the planning head alone.
        """
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage!r}")
        frozen = STAGE2_ONLY if stage == 1 else STAGE2_FROZEN
        if stage == 2 and freeze_track:
            frozen = STAGE1_MODULES
        if stage == 2 and self.config.planner.plan_only:
            frozen = tuple(n for n, _ in self.named_children() if n != "planning_head")
        for name, module in self.named_children():
            trainable = name not in frozen
            for p in module.parameters():
                p.requires_grad_(trainable)

    def set_motion_anchors(
        self, trajectories: np.ndarray, labels: np.ndarray, seed: int = 0
    ) -> None:
        """k-means agent-level anchors from training trajectories into the motion head.

        trajectories (N, T, 2) in each agent's own frame, labels (N,) class indices.
        """
        from uniad.model.anchors import compute_kmeans_anchors

        anchors = compute_kmeans_anchors(
            trajectories, labels, num_modes=self.config.motion.num_modes, seed=seed
        )
        self.motion_head.set_anchors(anchors)


def build_track_head(cfg: UniADConfig) -> TrackFormer:
    """The TrackFormer of a config (``cfg.track``, the BEV grid and ``bev.z_range``)."""
    t, g = cfg.track, cfg.grid()
    z0, z1 = cfg.bev.z_range
    return TrackFormer(
        embed_dims=cfg.embed_dims,
        num_det_queries=t.num_det_queries,
        num_classes=t.num_classes,
        decoder_layers=t.decoder_layers,
        num_heads=t.num_heads,
        num_points=t.points,
        ffn_dim=t.ffn_dim,
        bev_hw=(cfg.bev.bev_h, cfg.bev.bev_w),
        pc_range=(g.x_min, g.y_min, float(z0), g.x_max, g.y_max, float(z1)),
        query_init=t.query_init,
        slot_z_from_query=cfg.conventions == "official",
    )


def build_uniad(cfg: UniADConfig) -> UniAD:
    """The full model of a config (the only place that reads the config)."""
    from uniad.model.map_former import build_map_former
    from uniad.model.motion_former import build_motion_head
    from uniad.model.occ_former import build_occ_head
    from uniad.model.planner import build_planning_head

    d, t = cfg.embed_dims, cfg.track
    # project conventions: MotionFormer's agents are the track slots; official: the kept
    # tracks (at most OFFICIAL_MAX_AGENTS) packed into the first rows (runtime.official_motion)
    official = cfg.conventions == "official"
    if cfg.max_agents > t.track_capacity or (not official and cfg.max_agents != t.track_capacity):
        raise ValueError(
            f"motion.max_agents ({cfg.max_agents}) must equal track.track_capacity "
            f"({t.track_capacity}) (at most the capacity with the official conventions): the "
            "agents of MotionFormer are the track slots; set max_agents = 0 (same as the capacity)"
        )
    # the official memory bank and QIM use 8 heads and D-wide FFNs at D = 256
    return UniAD(
        config=cfg,
        image_encoder=build_image_encoder(cfg),
        bev_encoder=build_bev_encoder(cfg),
        track_head=build_track_head(cfg),
        memory_bank=MemoryBank(embed_dims=d, num_heads=t.num_heads, hidden_dim=d),
        query_interact=QueryInteractionModule(embed_dims=d, num_heads=t.num_heads, ffn_dim=d),
        seg_head=build_map_former(cfg),
        motion_head=build_motion_head(cfg),
        occ_head=build_occ_head(cfg),
        planning_head=build_planning_head(cfg),
        criterion=TrackLoss(
            num_classes=t.num_classes, heatmap_weight=t.heatmap_weight, alpha=t.focal_alpha
        ),
        track_capacity=t.track_capacity,
        memory_len=t.memory_bank_len,
    )

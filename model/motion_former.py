"""MotionFormer (paper Sec. 3.3): K-mode trajectory forecasts for every agent and the ego.

Motion queries Q_ctx (one per agent and mode) go through ``layers`` blocks of agent-agent
attention (to the track queries Q_A), agent-map attention (to the map queries Q_M) and agent-goal
deformable attention on the BEV B around the previous layer's predicted endpoint. The query
position fuses the scene-level anchor (k-means anchor rotated by the agent's heading and moved to
its centre), the agent-level anchor, the agent's current position and the previous layer's goal,
each through its own MLP, as the official ``MotionHead`` / ``MotionTransformerDecoder``.
Parameter names are the official ones (``motion_head.*`` of ``uniad_base_e2e.pth``).

The attention, transformer layers, FFN, MLPs and the sine embedding ``pos2posemb2d`` are the
shared ones of ``uniad.model.layers``.

Frames (``forward``, project conventions): the ego frame of the current keyframe (x forward,
y left). The agent frame has x along the agent's heading. Trajectories are predicted as per-step
offsets, cumulative-summed, in the agent-centred ego-oriented frame ("scene-level offset"), and
returned in absolute ego-frame metres.

``forward_official`` (official conventions, a converted ``uniad_base_e2e.pth``) computes what the
official ``MotionHead.forward`` computes, in the LiDAR frame: the anchors of the official
anchors file (groups in ``group_id_list`` order, modes in file order) are turned into the scene
by ``yaw - OFFICIAL_ANCHOR_YAW_OFFSET`` of each official box and the predicted goals back by its
negative; the ego's anchor group is its predicted class; the map keys are all thing queries plus
their learned positions, unmasked; the outputs are the official ones (offsets from the box
centre, sigmas, rho; log-softmax mode scores).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from uniad.conventions import BEVGrid
from uniad.model.anchors import MOTION_CLASS_GROUPS, class_to_group, default_anchors
from uniad.model.config import UniADConfig
from uniad.model.deformable_attention import (
    init_deformable_projections,
    ms_deform_attn,
    offset_scale,
    project_channels_first,
)
from uniad.model.layers import (
    FFN,
    TransformerDecoderLayer,
    TransformerEncoderLayer,
    cls_branch,
    embedding_mlp,
    pos2posemb2d,
    reg_branch,
)

#: The official ``anchor_coordinate_transform`` / ``trajectory_coordinate_transform`` turn the
#: agent-frame anchors into the scene by ``yaw - 3.1415953`` of each official box (a constant
#: kept from mmdet3d's older box yaw convention; not exactly pi).
OFFICIAL_ANCHOR_YAW_OFFSET = 3.1415953


def rotate(xy: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate points (..., 2) counter-clockwise by the angle with ``cos``/``sin`` (...)."""
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


# --- MotionFormer blocks ------------------------------------------------------------------------
class IntentionInteraction(nn.Module):
    """Self-attention among one agent's K mode embeddings (official ``IntentionInteraction``)."""

    def __init__(self, embed_dims: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.interaction_transformer = TransformerEncoderLayer(
            embed_dims, num_heads, ffn_dim, dropout
        )

    def forward(self, query: Tensor) -> Tensor:
        """(B, A, K, D) -> (B, A, K, D)."""
        b, a, k, d = query.shape
        out = self.interaction_transformer(query.reshape(b * a, k, d))
        return out.view(b, a, k, d)


class QueryInteraction(nn.Module):
    """Agent-agent / agent-map interaction (official ``TrackAgentInteraction`` /
    ``MapInteraction``): a decoder layer whose self-attention runs among one agent's K modes and
    whose cross-attention reads the key set (track queries or map queries), masked."""

    def __init__(self, embed_dims: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.interaction_transformer = TransformerDecoderLayer(
            embed_dims, num_heads, ffn_dim, dropout
        )

    def forward(
        self, query: Tensor, key: Tensor, query_pos: Tensor, key_pos: Tensor, key_mask: Tensor
    ) -> Tensor:
        """query (B, A, K, D), key (B, S, D), query_pos (B, A, K, D), key_pos (B, S, D),
        key_mask (B, S) 1 = valid -> (B, A, K, D)."""
        b, a, k, d = query.shape
        query = query + query_pos
        key = key + key_pos
        layer = self.interaction_transformer
        x = layer.self_block(query.reshape(b * a, k, d))  # modes of one agent
        # every mode query reads the same keys: (B, A*K, D) against (B, S, D)
        x = layer.cross_ffn_block(x.view(b, a * k, d), key, key_mask)
        return x.view(b, a, k, d)


class MotionDeformableAttention(nn.Module):
    """Agent-goal deformable attention (official ``MotionDeformableAttention``).

    Each (agent, mode) query samples the BEV around its goal point: ``num_steps`` groups of
    ``num_points`` offsets per head (all around the trajectory endpoint, ``sample_index = -1``
    as official), the groups' outputs concatenated and projected by ``output_proj``
    (Linear(num_steps * D, D), LayerNorm, ReLU).
    """

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        num_points: int,
        num_steps: int,
        bev_hw: tuple[int, int],
        dropout: float,
    ) -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_points, self.num_steps = num_points, num_steps
        self.bev_hw = bev_hw
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_steps * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_steps * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Sequential(
            nn.Linear(num_steps * embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU()
        )
        self.dropout = nn.Dropout(dropout)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        init_deformable_projections(
            self.sampling_offsets,
            self.attention_weights,
            self.value_proj,
            self.num_heads,
            (self.num_steps,),
            self.num_points,
        )

    def forward(
        self, query: Tensor, value_cf: Tensor, query_pos: Tensor, goal_uv: Tensor
    ) -> Tensor:
        """query, query_pos (B, A, K, D); value_cf (B, D, H*W) the BEV, channels first (one
        transpose for every layer, ``deformable_attention.project_channels_first``); goal_uv
        (B, A, K, 2) goal points normalised to [0, 1] on the BEV grid. Returns query +
        attention, (B, A, K, D)."""
        b, a, k, d = query.shape
        nq = a * k
        nh, ns, npnt = self.num_heads, self.num_steps, self.num_points
        h, w = self.bev_hw
        q = (query + query_pos).reshape(b, nq, d)
        v = project_channels_first(self.value_proj, value_cf).view(b, nh, d // nh, h * w)
        # offsets in BEV cells -> normalised: a multiply by a flat per-channel scale
        scale = offset_scale([(h, w)], nh * ns, npnt, q)
        off = (self.sampling_offsets(q) * scale).view(b, nq, nh, ns, npnt, 2)
        wts = self.attention_weights(q).view(b, nq, nh, ns, npnt)  # logits (softmax over P)
        loc = goal_uv.reshape(b, nq, 1, 1, 1, 2) + off  # (B, Q, nh, ns, P, 2)
        # (B, Q, nh, ns, P, 2) -> (B, Q*ns, nh, 1 level, P, 2)
        loc = loc.permute(0, 1, 3, 2, 4, 5).reshape(b, nq * ns, nh, 1, npnt, 2)
        wts = wts.permute(0, 1, 3, 2, 4).reshape(b, nq * ns, nh, 1, npnt)
        out = ms_deform_attn(
            v, [(h, w)], loc, wts, logits=True, channels_first=True
        )  # (B, Q*ns, D)
        # (Q * ns, D) -> (Q, ns * D) for the Linear, as official. Measured on the tiny motion
        # graph (OpenVINO), this transpose (1.2 ms) plus the Linear (3.9 ms) beat the
        # alternatives of step-major samples: the Linear's input transposed in the graph
        # (5.3 + 4.1 ms) or a channels-first product with permuted weight columns (5.8 ms)
        out = self.output_proj(out.view(b, nq, ns * d))
        return query + self.dropout(out.view(b, a, k, d))


class MotionBEVLayer(nn.Module):
    """mmcv layer ('cross_attn', 'norm', 'ffn', 'norm') around ``MotionDeformableAttention``
    (official ``bev_interaction_layers.i``: ``attentions.0``, ``norms.0/1``, ``ffns.0``)."""

    def __init__(
        self,
        embed_dims: int,
        num_heads: int,
        num_points: int,
        num_steps: int,
        ffn_dim: int,
        bev_hw: tuple[int, int],
        dropout: float,
    ) -> None:
        super().__init__()
        self.attentions = nn.ModuleList(
            [
                MotionDeformableAttention(
                    embed_dims, num_heads, num_points, num_steps, bev_hw, dropout
                )
            ]
        )
        self.norms = nn.ModuleList([nn.LayerNorm(embed_dims), nn.LayerNorm(embed_dims)])
        self.ffns = nn.ModuleList([FFN(embed_dims, ffn_dim, dropout)])

    def forward(self, query: Tensor, bev_cf: Tensor, query_pos: Tensor, goal_uv: Tensor) -> Tensor:
        """bev_cf: the BEV channels first, (B, D, H*W)."""
        x = self.norms[0](self.attentions[0](query, bev_cf, query_pos, goal_uv))
        return self.norms[1](self.ffns[0](x))


class MotionTransformerDecoder(nn.Module):
    """The official ``MotionTransformerDecoder`` (``motion_head.motionformer.*``)."""

    def __init__(
        self,
        *,
        embed_dims: int,
        num_layers: int,
        num_heads: int,
        num_points: int,
        steps: int,
        ffn_dim: int,
        bev_hw: tuple[int, int],
        dropout: float,
    ) -> None:
        super().__init__()
        d = embed_dims
        self.num_layers = num_layers
        self.intention_interaction_layers = IntentionInteraction(d, num_heads, ffn_dim, dropout)
        self.track_agent_interaction_layers = nn.ModuleList(
            QueryInteraction(d, num_heads, ffn_dim, dropout) for _ in range(num_layers)
        )
        self.map_interaction_layers = nn.ModuleList(
            QueryInteraction(d, num_heads, ffn_dim, dropout) for _ in range(num_layers)
        )
        self.bev_interaction_layers = nn.ModuleList(
            MotionBEVLayer(d, num_heads, num_points, steps, ffn_dim, bev_hw, dropout)
            for _ in range(num_layers)
        )
        self.static_dynamic_fuser = embedding_mlp(2 * d, 2 * d, d)
        self.dynamic_embed_fuser = embedding_mlp(3 * d, 2 * d, d)
        self.in_query_fuser = embedding_mlp(2 * d, 2 * d, d)
        self.out_query_fuser = embedding_mlp(4 * d, 2 * d, d)


class MotionHead(nn.Module):
    """MotionFormer with the ego appended as agent row Na (official ``MotionHead``).

    Args:
        embed_dims: D.
        num_modes: K.
        steps: T future steps (0.5 s each).
        num_layers: MotionFormer layers.
        num_heads: attention heads.
        num_points: agent-goal deformable attention points per head and step group.
        ffn_dim: feed-forward width of every interaction layer.
        grid: the BEV grid (extent for point normalisation, H x W of ``bev``).
        groups: class groups of the anchors (``uniad.model.anchors.MOTION_CLASS_GROUPS``).
        dropout: dropout of the transformer layers (0.1 as official).
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        num_modes: int,
        steps: int,
        num_layers: int,
        num_heads: int,
        num_points: int,
        ffn_dim: int,
        grid: BEVGrid,
        groups: tuple[tuple[str, ...], ...] = MOTION_CLASS_GROUPS,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        d = embed_dims
        if d % 2:
            raise ValueError(f"embed_dims must be even for the 2D sine embedding, got {d}")
        self.embed_dims, self.num_modes, self.steps = d, num_modes, steps
        self.num_layers = num_layers
        self.grid = grid
        self.num_groups = len(groups)
        self.register_buffer(
            "kmeans_anchors",
            torch.from_numpy(default_anchors(self.num_groups, num_modes, steps)),
        )
        self.register_buffer(
            "label_to_group", torch.from_numpy(class_to_group(groups)), persistent=False
        )
        self.register_buffer(
            "pc_min", torch.tensor([grid.x_min, grid.y_min], dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "pc_size",
            torch.tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min], dtype=torch.float32),
            persistent=False,
        )
        self.learnable_motion_query_embedding = nn.Embedding(num_modes * self.num_groups, d)
        self.agent_level_embedding_layer = embedding_mlp(d, 2 * d, d)
        self.scene_level_ego_embedding_layer = embedding_mlp(d, 2 * d, d)
        self.scene_level_offset_embedding_layer = embedding_mlp(d, 2 * d, d)
        self.boxes_query_embedding_layer = embedding_mlp(d, 2 * d, d)
        self.motionformer = MotionTransformerDecoder(
            embed_dims=d,
            num_layers=num_layers,
            num_heads=num_heads,
            num_points=num_points,
            steps=steps,
            ffn_dim=ffn_dim,
            bev_hw=(grid.ny, grid.nx),
            dropout=dropout,
        )
        self.traj_cls_branches = nn.ModuleList(cls_branch(d, 1) for _ in range(num_layers))
        self.traj_reg_branches = nn.ModuleList(reg_branch(d, steps * 5) for _ in range(num_layers))
        for branch in self.traj_cls_branches:  # mmdet bias_init_with_prob(0.01)
            nn.init.constant_(branch[-1].bias, -math.log((1 - 0.01) / 0.01))

    # --- anchors -------------------------------------------------------------------------------
    def set_anchors(self, anchors: np.ndarray | Tensor) -> None:
        """Copy k-means anchors (G, K, T, 2), agent frame, metres, into ``kmeans_anchors``."""
        a = torch.as_tensor(np.asarray(anchors, dtype=np.float32))
        if tuple(a.shape) != tuple(self.kmeans_anchors.shape):
            raise ValueError(
                f"anchors must have shape {tuple(self.kmeans_anchors.shape)} (groups, modes, "
                f"steps, 2), got {tuple(a.shape)}; compute them with "
                "model.anchors.compute_kmeans_anchors(..., num_modes=K)"
            )
        with torch.no_grad():
            self.kmeans_anchors.copy_(a)

    # --- helpers -------------------------------------------------------------------------------
    def norm_points(self, xy: Tensor) -> Tensor:
        """Ego-frame metres (..., 2) -> [0, 1] on the BEV grid."""
        return (xy - self.pc_min) / self.pc_size

    def _embed(self, layer: nn.Module, xy: Tensor) -> Tensor:
        return layer(pos2posemb2d(self.norm_points(xy), self.embed_dims // 2))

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
    ) -> dict[str, Tensor]:
        """Forecast K trajectories for every agent slot and the ego (project conventions).

        Args:
            bev: B, (B, H*W, D) row-major over (H, W).
            agent_queries: Q_A, (B, Na, D).
            agent_boxes: (B, Na, 9) ``BOX_FIELDS``, ego frame.
            agent_labels: (B, Na) int64 class labels.
            agent_mask: (B, Na) 1.0 = valid slot; invalid slots are never attended.
            sdc_query: (B, 1, D) the ego query; sdc_box: (B, 1, 9) the ego box.
            map_queries: Q_M, (B, M, D); map_boxes: (B, M, 4) normalised (cx, cy, w, h);
            map_mask: (B, M) 1.0 = valid map query.

        Returns:
            ``traj`` (B, Na+1, K, T, 5): x, y (absolute ego-frame metres), log sigma x,
            log sigma y, rho (tanh-activated) of the last layer; ``traj_logits`` (B, Na+1, K)
            mode scores (softmax over K gives probabilities); ``motion_queries`` (B, Na+1, K, D)
            Q_ctx of the last layer; ``all_traj`` (L, B, Na+1, K, T, 5) and ``all_traj_logits``
            (L, B, Na+1, K) per layer, for the auxiliary losses. Row Na is the ego.
        """
        ego_label = torch.zeros_like(agent_labels[:, :1])  # the ego is a car
        map_pos = pos2posemb2d(map_boxes[..., :2], self.embed_dims // 2)  # (B, M, D)
        layers, centre, _ = self._decode(
            bev,
            torch.cat([agent_queries, sdc_query], dim=1),
            torch.cat([agent_boxes, sdc_box], dim=1),
            torch.cat([agent_labels, ego_label], dim=1),
            torch.cat([agent_mask, torch.ones_like(agent_mask[:, :1])], dim=1),
            map_queries,
            map_pos,
            map_mask,
            yaw_offset=0.0,
        )
        all_traj, all_logits = [], []
        for raw, xy, logits, _ in layers:
            all_traj.append(
                torch.cat(
                    [xy + centre[:, :, None, None, :], raw[..., 2:4], torch.tanh(raw[..., 4:5])],
                    dim=-1,
                )
            )
            all_logits.append(logits)
        return {
            "traj": all_traj[-1],
            "traj_logits": all_logits[-1],
            "motion_queries": layers[-1][3],
            "all_traj": torch.stack(all_traj),
            "all_traj_logits": torch.stack(all_logits),
        }

    def forward_official(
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
    ) -> dict[str, Tensor]:
        """The official ``MotionHead.forward`` (official conventions, LiDAR frame).

        Differences from ``forward``: the anchors are turned into the scene by the official
        angle ``yaw - OFFICIAL_ANCHOR_YAW_OFFSET`` of each box (the official
        ``anchor_coordinate_transform``, which keeps ``yaw - 3.1415953`` of mmdet3d's older box
        convention), and the predicted goals back by its negative; the ego's anchor group is its
        predicted class ``sdc_label`` (official ``sdc_track_bbox_results`` labels); the map keys
        are all M thing queries with the seg head's learned ``query_pos`` as key position and no
        mask; the outputs are the official ones.

        Args:
            bev: (B, H*W, D) row-major over (H, W) of the LiDAR-frame BEV grid.
            agent_queries: (B, Na, D) the kept tracks' decoder output embeddings.
            agent_boxes: (B, Na, 9) official decoded boxes (x, y, z, w, l, h, yaw, vx, vy),
                LiDAR frame.
            agent_labels: (B, Na) int64 predicted classes; agent_mask: (B, Na) 1.0 = a kept
                track (the others are never attended and their rows are don't-care).
            sdc_query: (B, 1, D); sdc_box: (B, 1, 9); sdc_label: (B, 1) int64.
            map_queries: (B, M, D) the seg head's last location-decoder layer (all queries);
            map_query_pos: (B, M, D) its learned query positions.

        Returns:
            ``traj`` (B, Na+1, K, T, 5): the official ``traj`` of the last layer: x, y offsets
            from the agent's centre (LiDAR axes, metres, cumulative), sigma x, sigma y (exp),
            rho (tanh); ``traj_scores`` (B, Na+1, K) log-softmax over the modes;
            ``motion_queries`` (B, Na+1, K, D) the last layer's ``traj_query``;
            ``track_query_pos`` (B, Na+1, D); ``all_traj`` (L, ...) and ``all_traj_scores``
            (L, ...) per layer. Row Na is the ego.
        """
        mask = torch.cat([agent_mask, torch.ones_like(agent_mask[:, :1])], dim=1)
        layers, _, track_query_pos = self._decode(
            bev,
            torch.cat([agent_queries, sdc_query], dim=1),
            torch.cat([agent_boxes, sdc_box], dim=1),
            torch.cat([agent_labels, sdc_label], dim=1),
            mask,
            map_queries,
            map_query_pos,
            None,
            yaw_offset=OFFICIAL_ANCHOR_YAW_OFFSET,
        )
        all_traj, all_scores = [], []
        for raw, xy, logits, _ in layers:
            all_traj.append(
                torch.cat([xy, torch.exp(raw[..., 2:4]), torch.tanh(raw[..., 4:5])], dim=-1)
            )
            all_scores.append(torch.log_softmax(logits, dim=-1))
        return {
            "traj": all_traj[-1],
            "traj_scores": all_scores[-1],
            "motion_queries": layers[-1][3],
            "track_query_pos": track_query_pos,
            "all_traj": torch.stack(all_traj),
            "all_traj_scores": torch.stack(all_scores),
        }

    def _decode(
        self,
        bev: Tensor,
        track_query: Tensor,
        boxes: Tensor,
        labels: Tensor,
        mask: Tensor,
        map_queries: Tensor,
        map_pos: Tensor,
        map_mask: Tensor | None,
        yaw_offset: float,
    ) -> tuple[list[tuple[Tensor, Tensor, Tensor, Tensor]], Tensor, Tensor]:
        """The MotionFormer layers over A agents (the ego included).

        track_query (B, A, D), boxes (B, A, 9) (x, y, ..., yaw at 6), labels (B, A) int64,
        mask (B, A) 1 = attended; map_queries, map_pos (B, M, D), map_mask (B, M) or None (all
        attended). The anchors are rotated into the scene by ``yaw - yaw_offset``.

        Returns per layer (raw (B, A, K, T, 5) regression, xy (B, A, K, T, 2) cumulative
        offsets from the agent centre, logits (B, A, K), query (B, A, K, D)), the centres
        (B, A, 2) and track_query_pos (B, A, D).
        """
        b, a = track_query.shape[:2]
        k, steps, d = self.num_modes, self.steps, self.embed_dims
        dec = self.motionformer
        labels = labels.clamp(0, self.label_to_group.numel() - 1)

        centre = boxes[..., :2]  # (B, A, 2)
        angle = boxes[..., 6] - yaw_offset if yaw_offset else boxes[..., 6]
        cos, sin = torch.cos(angle), torch.sin(angle)  # (B, A)
        track_query_pos = self._embed(self.boxes_query_embedding_layer, centre)  # (B, A, D)

        # anchors of each agent's class group: (B, A, K, T, 2), agent frame
        group = self.label_to_group[labels]  # (B, A)
        agent_anchors = self.kmeans_anchors[group]
        learnable = self.learnable_motion_query_embedding.weight.view(self.num_groups, k, d)
        learnable_embed = learnable[group]  # (B, A, K, D)
        cos5, sin5 = cos[:, :, None, None], sin[:, :, None, None]
        offset_anchors = rotate(agent_anchors, cos5, sin5)  # agent-centred, scene-oriented
        centre4 = centre[:, :, None, :]  # (B, A, 1, 2)
        agent_level_embedding = self._embed(
            self.agent_level_embedding_layer, agent_anchors[..., -1, :]
        )
        scene_level_ego_embedding = self._embed(
            self.scene_level_ego_embedding_layer, offset_anchors[..., -1, :] + centre4
        )
        scene_level_offset_embedding = self._embed(
            self.scene_level_offset_embedding_layer, offset_anchors[..., -1, :]
        )
        reference = offset_anchors.detach()  # (B, A, K, T, 2)

        track_query_bc = track_query[:, :, None, :].expand(b, a, k, d)
        track_query_pos_bc = track_query_pos[:, :, None, :].expand(b, a, k, d)

        # static intention embedding, immutable over layers
        agent_level_embedding = dec.intention_interaction_layers(agent_level_embedding)
        static_intention = agent_level_embedding + scene_level_offset_embedding + learnable_embed
        query_embed = torch.zeros_like(static_intention)
        out = []
        bev_cf = bev.transpose(1, 2).contiguous()  # (B, D, HW): one transpose for every layer
        for lid in range(self.num_layers):
            dynamic = dec.dynamic_embed_fuser(
                torch.cat(
                    [
                        agent_level_embedding,
                        scene_level_offset_embedding,
                        scene_level_ego_embedding,
                    ],
                    dim=-1,
                )
            )
            intention = dec.static_dynamic_fuser(torch.cat([static_intention, dynamic], dim=-1))
            query_embed = dec.in_query_fuser(torch.cat([query_embed, intention], dim=-1))
            track_embed = dec.track_agent_interaction_layers[lid](
                query_embed, track_query, track_query_pos_bc, track_query_pos, mask
            )
            map_embed = dec.map_interaction_layers[lid](
                query_embed, map_queries, track_query_pos_bc, map_pos, map_mask
            )
            goal_uv = self.norm_points(reference[..., -1, :] + centre4)  # (B, A, K, 2)
            bev_embed = dec.bev_interaction_layers[lid](
                query_embed, bev_cf, track_query_pos_bc, goal_uv
            )
            query_embed = dec.out_query_fuser(
                torch.cat(
                    [track_embed, map_embed, bev_embed, track_query_bc + track_query_pos_bc], dim=-1
                )
            )  # (B, A, K, D)
            raw = self.traj_reg_branches[lid](query_embed).view(b, a, k, steps, 5)
            xy = torch.cumsum(raw[..., :2], dim=3)  # offsets, agent-centred, scene-oriented
            logits = self.traj_cls_branches[lid](query_embed).squeeze(-1)  # (B, A, K)
            out.append((raw, xy, logits, query_embed))

            # next layer's anchors: the predicted goal, in the three frames
            reference = xy.detach()
            ep_offset = reference[..., -1, :]  # (B, A, K, 2)
            ep_agent = rotate(ep_offset, cos[:, :, None], -sin[:, :, None])
            agent_level_embedding = self._embed(self.agent_level_embedding_layer, ep_agent)
            scene_level_ego_embedding = self._embed(
                self.scene_level_ego_embedding_layer, ep_offset + centre4
            )
            scene_level_offset_embedding = self._embed(
                self.scene_level_offset_embedding_layer, ep_offset
            )
        return out, centre, track_query_pos


def build_motion_head(cfg: UniADConfig) -> MotionHead:
    """The MotionFormer head of a config."""
    m = cfg.motion
    return MotionHead(
        embed_dims=cfg.embed_dims,
        num_modes=m.num_modes,
        steps=m.steps,
        num_layers=m.layers,
        num_heads=m.num_heads,
        num_points=m.points,
        ffn_dim=m.ffn_dim,
        grid=cfg.grid(),
    )

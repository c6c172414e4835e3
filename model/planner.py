"""Planner (paper Sec. 3.5): the ego's T_p waypoints from the navigation command and the BEV.

The plan query is MLP([ego motion queries Q_ctx^ego (K modes), the ego track query, the command
embedding]) max-pooled over the K modes, plus a learned position embedding; ``layers`` transformer
decoder layers attend the BEV B (with its learned positional encoding, after a residual conv
adapter); an MLP regresses T_p per-step offsets that are cumulative-summed into waypoints (ego
frame, x forward, metres). As the official ``PlanningHeadSingleMode`` (``planning_head.*``),
including the detached ego track query. The collision optimizer runs after the graph, in numpy
(``uniad.planning.optimize_plan``; for a model with the official conventions the plan is in the
LiDAR frame and the official optimizer ``uniad.official_planning.collision_optimize`` runs on the
official occupancy, ``uniad.runtime.official_occ``).

The BEV positional encoding is the official track head's ``LearnedPositionalEncoding``
(``pts_bbox_head.positional_encoding``); this head owns a copy (``positional_encoding``) so that
the planner graph is self-contained; converting official weights copies that tensor here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.config import UniADConfig
from uniad.model.layers import LearnedPositionalEncoding, TransformerDecoderLayer


class _Decoder(nn.Module):
    """``nn.TransformerDecoder`` layout (``attn_module.layers.i``), no final norm."""

    def __init__(self, layers: list[TransformerDecoderLayer]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x, memory)
        return x


class PlanningHead(nn.Module):
    """The planner.

    Args:
        embed_dims: D.
        steps: T_p waypoints (0.5 s apart).
        num_layers: decoder layers attending the BEV.
        num_heads, ffn_dim: of the decoder layers.
        num_commands: command embeddings (3: right, left, straight; official indices).
        bev_hw: (H, W) of the BEV.
        bev_adapter_dim: hidden channels of the residual BEV adapter (0: no adapter).
        dropout: of the decoder layers (0.1 official).
        plan_only: the planning-only ablation (paper Table 2): learned ``plan_only_track_query``
            (1, D) and ``plan_only_mode_queries`` (K, D) replace the upstream ego queries, so
            the plan depends on the BEV and the command alone.
        num_modes: K, the ego motion modes (sizes ``plan_only_mode_queries``).
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        steps: int,
        num_layers: int,
        num_heads: int,
        ffn_dim: int,
        num_commands: int,
        bev_hw: tuple[int, int],
        bev_adapter_dim: int,
        dropout: float = 0.1,
        plan_only: bool = False,
        num_modes: int = 6,
    ) -> None:
        super().__init__()
        d = embed_dims
        self.embed_dims, self.steps, self.num_commands = d, steps, num_commands
        self.bev_hw = bev_hw
        self.navi_embed = nn.Embedding(num_commands, d)
        self.reg_branch = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, steps * 2))
        self.attn_module = _Decoder(
            [TransformerDecoderLayer(d, num_heads, ffn_dim, dropout) for _ in range(num_layers)]
        )
        self.mlp_fuser = nn.Sequential(nn.Linear(3 * d, d), nn.LayerNorm(d), nn.ReLU())
        self.pos_embed = nn.Embedding(1, d)
        self.positional_encoding = LearnedPositionalEncoding(d // 2, bev_hw[0], bev_hw[1])
        if bev_adapter_dim > 0:
            self.bev_adapter: nn.Module | None = nn.Sequential(
                *[
                    nn.Sequential(
                        nn.Conv2d(d, bev_adapter_dim, 3, padding=1),
                        nn.ReLU(),
                        nn.Conv2d(bev_adapter_dim, d, 1),
                    )
                    for _ in range(3)
                ]
            )
        else:
            self.bev_adapter = None
        self.plan_only = plan_only
        if plan_only:
            self.plan_only_track_query = nn.Parameter(torch.randn(1, d) * 0.02)
            self.plan_only_mode_queries = nn.Parameter(torch.randn(num_modes, d) * 0.02)

    def forward(
        self, bev: Tensor, sdc_query: Tensor, sdc_motion_queries: Tensor, command: Tensor
    ) -> dict[str, Tensor]:
        """The raw plan.

        Args:
            bev: B, (B, H*W, D).
            sdc_query: the ego track query, (B, 1, D) (detached, as official).
            sdc_motion_queries: the ego row of Q_ctx, (B, K, D).
            command: (B,) int64 official index (0 right, 1 left, 2 straight).
            With ``plan_only`` the two query inputs are ignored (the exported graph keeps
            them as unused inputs, so the runtime is the same).

        Returns:
            ``plan`` (B, T_p, 2) waypoints at t+0.5 .. t+T_p*0.5 s, ego frame, metres.
        """
        b, d = bev.shape[0], self.embed_dims
        h, w = self.bev_hw
        if self.plan_only:
            k = self.plan_only_mode_queries.shape[0]
            sdc_motion_queries = self.plan_only_mode_queries[None].expand(b, k, d)
            sdc_query = self.plan_only_track_query[None].expand(b, 1, d)
        k = sdc_motion_queries.shape[1]
        cmd = command.long().clamp(0, self.num_commands - 1)
        navi = F.embedding(cmd, self.navi_embed.weight)[:, None, :].expand(b, k, d)
        # the official head detaches the ego track query; the ablation's own query must learn
        track = (sdc_query if self.plan_only else sdc_query.detach()).expand(b, k, d)
        plan_query = self.mlp_fuser(torch.cat([sdc_motion_queries, track, navi], dim=-1))
        plan_query = plan_query.max(dim=1, keepdim=True)[0]  # (B, 1, D), max over modes
        plan_query = plan_query + self.pos_embed.weight[None]

        # (H*W, D) with a new batch axis, not (1, H*W, D): the exported planner graph's shape ops
        feat = bev + self.positional_encoding(batch_dim=False)[None]  # (B, H*W, D)
        if self.bev_adapter is not None:
            fmap = feat.transpose(1, 2).reshape(b, d, h, w)
            fmap = fmap + self.bev_adapter(fmap)  # residual adapter
            feat = fmap.flatten(2).transpose(1, 2)
        plan_query = self.attn_module(plan_query, feat)  # (B, 1, D)
        offsets = self.reg_branch(plan_query).view(b, self.steps, 2)
        return {"plan": torch.cumsum(offsets, dim=1)}


def build_planning_head(cfg: UniADConfig) -> PlanningHead:
    """The planner of a config."""
    p = cfg.planner
    return PlanningHead(
        embed_dims=cfg.embed_dims,
        steps=p.steps,
        num_layers=p.layers,
        num_heads=p.num_heads,
        ffn_dim=p.ffn_dim,
        num_commands=p.num_commands,
        bev_hw=(cfg.bev.bev_h, cfg.bev.bev_w),
        bev_adapter_dim=p.bev_adapter_dim,
        plan_only=p.plan_only,
        num_modes=cfg.motion.num_modes,
    )

"""The query interaction module (QIM, MOTR / UniAD ``QueryInteractionModule``).

Turns the live track slots' agent queries into the next frame's track queries
[query_pos | query]: self-attention among the live slots (positions added to queries and keys),
an FFN, then residual updates of the positional query (``update_query_pos=True`` officially)
and of the content query. Official names: ``self_attn``, ``linear1/2``, ``norm1/2``,
``linear_pos1/2``, ``norm_pos``, ``linear_feat1/2``, ``norm_feat``.

One deliberate difference from the official code (docs/MODEL.md, "TrackFormer"): the content
update's residual base is the slot's decoder output embedding (the ``query_feat`` input of the
``track_update`` graph) where the official code adds to the slot's previous content query;
the exported graph contract carries the output embedding, not the previous query. Models with
the official conventions (``uniad convert``) add it to the previous query as the official code
does: their ``track_update`` graph takes the slots' input content queries (``query_content``,
``model.graphs.OfficialTrackUpdateGraph``) as the residual base.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.layers import TrackAttention


class QueryInteractionModule(nn.Module):
    """Args: embed_dims D, num_heads (8 official), ffn_dim (D official)."""

    def __init__(self, *, embed_dims: int, num_heads: int, ffn_dim: int) -> None:
        super().__init__()
        d = embed_dims
        self.self_attn = TrackAttention(d, num_heads)
        self.linear1 = nn.Linear(d, ffn_dim)
        self.linear2 = nn.Linear(ffn_dim, d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.linear_pos1 = nn.Linear(d, ffn_dim)
        self.linear_pos2 = nn.Linear(ffn_dim, d)
        self.norm_pos = nn.LayerNorm(d)
        self.linear_feat1 = nn.Linear(d, ffn_dim)
        self.linear_feat2 = nn.Linear(ffn_dim, d)
        self.norm_feat = nn.LayerNorm(d)

    def forward(
        self, agent_queries: Tensor, query_feat: Tensor, query_pos: Tensor, track_mask: Tensor
    ) -> Tensor:
        """Next-frame track queries of the slots.

        Args:
            agent_queries: (B, Nt, D) memory-refined output embeddings (Q_A).
            query_feat: (B, Nt, D) decoder output embeddings (residual base of the content).
            query_pos: (B, Nt, D) the slots' positional queries.
            track_mask: (B, Nt) 1.0 for a live slot.

        Returns:
            (B, Nt, 2D) [query_pos | query] per slot, zeros for empty slots.
        """
        qk = query_pos + agent_queries
        tgt = self.norm1(agent_queries + self.self_attn(qk, qk, agent_queries, track_mask))
        tgt = self.norm2(tgt + self.linear2(F.relu(self.linear1(tgt))))
        pos = self.norm_pos(query_pos + self.linear_pos2(F.relu(self.linear_pos1(tgt))))
        feat = self.norm_feat(query_feat + self.linear_feat2(F.relu(self.linear_feat1(tgt))))
        return torch.cat([pos, feat], dim=-1) * track_mask[..., None]

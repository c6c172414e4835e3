"""The track memory bank (MOTR / UniAD ``MemoryBank``): temporal attention over past embeddings.

Each track slot keeps its last ``L`` memory entries (newest last) with a validity mask. A slot
whose newest entry is valid refines its decoder output embedding by attending to its own memory
(one query, ``L`` keys), then a residual FFN; the result is the agent query Q_A of the slot.
``memory_entry = save_proj(Q_A)`` is what the runtime (and training) appends to the slot's
memory for the next frame: every frame for the project's models; for models with the official
conventions on the official schedule (a track's birth frame, then every 4th frame:
``uniad.runtime.tracker.update_tracks_official``). Official names: ``save_proj``, ``temporal_attn``,
``temporal_fc1/fc2``, ``temporal_norm1/norm2``.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.layers import TrackAttention


class MemoryBank(nn.Module):
    """Args: embed_dims D, num_heads (8 official), hidden_dim of the FFN (D official)."""

    def __init__(self, *, embed_dims: int, num_heads: int, hidden_dim: int) -> None:
        super().__init__()
        self.save_proj = nn.Linear(embed_dims, embed_dims)
        self.temporal_attn = TrackAttention(embed_dims, num_heads)
        self.temporal_fc1 = nn.Linear(embed_dims, hidden_dim)
        self.temporal_fc2 = nn.Linear(hidden_dim, embed_dims)
        self.temporal_norm1 = nn.LayerNorm(embed_dims)
        self.temporal_norm2 = nn.LayerNorm(embed_dims)

    def forward(
        self, embed: Tensor, track_mask: Tensor, memory: Tensor, memory_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Temporal attention of every slot over its memory.

        Args:
            embed: (B, Nt, D) decoder output embeddings of the slots.
            track_mask: (B, Nt) 1.0 for a live slot.
            memory: (B, Nt, L, D) past entries, newest last.
            memory_mask: (B, Nt, L) 1.0 for a valid entry.

        Returns:
            agent_queries (B, Nt, D): refined where the newest memory entry is valid, else
            ``embed`` unchanged (official ``valid_idxes``); memory_entry (B, Nt, D).
        """
        b, nt, l, d = memory.shape
        q = embed.reshape(b * nt, 1, d)
        mem = memory.reshape(b * nt, l, d)
        attn = self.temporal_attn(q, mem, mem, memory_mask.reshape(b * nt, l))  # (B*Nt, 1, D)
        x = self.temporal_norm1(q + attn)
        x = self.temporal_norm2(x + self.temporal_fc2(F.relu(self.temporal_fc1(x))))
        x = x.view(b, nt, d)
        valid = (memory_mask[..., -1] * track_mask)[..., None]  # (B, Nt, 1)
        agent_queries = valid * x + (1.0 - valid) * embed
        return agent_queries, self.save_proj(agent_queries)

"""TrackFormer: joint detection and tracking queries decoded on the BEV (UniAD Sec. 3.1).

Queries: ``Nd`` detection queries and one ego-vehicle ("sdc") query, learned as
``query_embedding`` (Nd + 1, 2D) = [query_pos | query] per row (the official
``query_embedding.weight`` [901, 512]; the last row is the ego query), plus ``Nt`` track
queries from the previous frame (fixed slots with a mask). Initial reference points of the
learned queries are ``reference_points(query_pos)`` (official top-level ``reference_points``).

The decoder (official ``DetectionTransformerDecoder``) has ``decoder_layers`` layers of
self-attention among all queries (empty slots masked out of the keys), deformable
cross-attention on the BEV (one level) and an FFN, each followed by LayerNorm. After every
layer the per-layer ``reg_branches`` refine the reference points in inverse-sigmoid space
(x, y from box-code channels 0-1, z from channel 4), as BEVFormer does, and the
``cls_branches`` score the queries. The box code is ``uniad.conventions.BOX_CODE_FIELDS`` with
x, y, z in metres of the current ego frame (the normalised refined reference points scaled to
the BEV range). The ego query goes through the same decoder and branches (the official model has
no separate ego branches); its box is the ego vehicle's own box.

Query initialisation (``query_init``): ``"learned"`` is the official model (the Nd detection
queries and their reference points are learned constants). ``"bev_heatmap"`` (used by ``nano``,
documented in docs/MODEL.md) selects the detection queries from the BEV each frame, as the
two-stage Deformable DETR / CenterPoint do: a ``heatmap_branch`` scores every BEV cell per class
(supervised with Gaussian centre heatmaps), the Nd highest 3 x 3 local maxima become the
reference points (cell centres), their BEV features (``select_feat``) are added to the learned
content queries and a positional MLP of the cell centre (``select_pos``) to the learned
positional queries; every candidate's class logits are the ``cls_branches`` output plus the
heatmap logits of its cell (detections: the selected cell, slots: the cell of their reference
point, the ego query: none), as CenterPoint scores detections by the heatmap. It adds a dense,
per-cell detection signal that a small model trained for a few thousand steps on two CPU cores
needs; the graph's inputs and outputs are unchanged.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.deformable_attention import MultiScaleDeformableAttention
from uniad.model.layers import TrackAttention, cls_branch, inverse_sigmoid, reg_branch

#: Detection-query initialisations (see the module docstring).
QUERY_INITS = ("learned", "bev_heatmap")

#: |heatmap logit| above which BEV query selection ranks cells by index alone (sigmoid 1 - 2e-28)
LOGIT_CLAMP = 64.0


class TrackDecoderLayer(nn.Module):
    """Self-attention, deformable cross-attention on the BEV, FFN; post-norm (official order)."""

    def __init__(self, *, embed_dims: int, num_heads: int, num_points: int, ffn_dim: int) -> None:
        super().__init__()
        self.self_attn = TrackAttention(embed_dims, num_heads)
        self.cross_attn = MultiScaleDeformableAttention(
            embed_dims=embed_dims, num_heads=num_heads, num_levels=1, num_points=num_points
        )
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, ffn_dim), nn.ReLU(inplace=True), nn.Linear(ffn_dim, embed_dims)
        )
        self.norm1 = nn.LayerNorm(embed_dims)
        self.norm2 = nn.LayerNorm(embed_dims)
        self.norm3 = nn.LayerNorm(embed_dims)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        key_mask: Tensor,
        bev_cf: Tensor,
        bev_hw: tuple[int, int],
        ref_xy: Tensor,
    ) -> Tensor:
        """query / query_pos (B, Q, D), key_mask (B, Q), bev_cf (B, D, H*W) the BEV channels
        first (``MultiScaleDeformableAttention(channels_first=True)``), ref_xy (B, Q, 2)."""
        qk = query + query_pos
        query = self.norm1(query + self.self_attn(qk, qk, query, key_mask))
        query = self.norm2(
            self.cross_attn(
                query, bev_cf, ref_xy[:, :, None, :], [bev_hw], query_pos=query_pos,
                channels_first=True,
            )
        )  # fmt: skip
        return self.norm3(query + self.ffn(query))


class TrackFormer(nn.Module):
    """Detection + track + ego queries decoded on the BEV, with iterative box refinement.

    Args:
        embed_dims: D.
        num_det_queries: Nd (the ego query is one more row of ``query_embedding``).
        num_classes: C.
        decoder_layers, num_heads, num_points, ffn_dim: decoder sizes.
        bev_hw: (H, W) of the BEV the decoder reads.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres; reference points are
            normalised over it.
        past_steps, fut_steps: the official auxiliary per-query trajectory head
            (``past_traj_reg_branches``) predicts (past_steps + fut_steps) (x, y) offsets of the
            agent from its current centre (training-only supervision).
        query_init: ``"learned"`` (official) or ``"bev_heatmap"`` (see the module docstring).
        slot_z_from_query: the official ``_forward_single_frame_inference``: a track slot's
            reference z (logit) is ``reference_points(query_pos)[2]`` of the slot's positional
            query each frame; x, y come from ``track_ref`` (velocity- and ego-motion-updated).
            False: all three come from ``track_ref``.
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        num_det_queries: int,
        num_classes: int,
        decoder_layers: int,
        num_heads: int,
        num_points: int,
        ffn_dim: int,
        bev_hw: tuple[int, int],
        pc_range: tuple[float, float, float, float, float, float],
        past_steps: int = 4,
        fut_steps: int = 4,
        query_init: str = "learned",
        slot_z_from_query: bool = False,
    ) -> None:
        super().__init__()
        d = embed_dims
        self.embed_dims, self.num_det_queries, self.num_classes = d, num_det_queries, num_classes
        self.bev_hw = (int(bev_hw[0]), int(bev_hw[1]))
        self.past_steps, self.fut_steps = past_steps, fut_steps
        self.register_buffer(
            "pc_range", torch.tensor(pc_range, dtype=torch.float32), persistent=False
        )
        self.query_embedding = nn.Embedding(num_det_queries + 1, 2 * d)
        self.reference_points = nn.Linear(d, 3)
        self.layers = nn.ModuleList(
            TrackDecoderLayer(
                embed_dims=d, num_heads=num_heads, num_points=num_points, ffn_dim=ffn_dim
            )
            for _ in range(decoder_layers)
        )
        self.cls_branches = nn.ModuleList(cls_branch(d, num_classes) for _ in range(decoder_layers))
        self.reg_branches = nn.ModuleList(reg_branch(d, 10) for _ in range(decoder_layers))
        self.past_traj_reg_branches = nn.ModuleList(
            reg_branch(d, (past_steps + fut_steps) * 2) for _ in range(decoder_layers)
        )
        if query_init not in QUERY_INITS:
            raise ValueError(
                f"query_init must be one of {', '.join(QUERY_INITS)}, got {query_init!r}"
            )
        self.query_init = query_init
        self.slot_z_from_query = bool(slot_z_from_query)
        h, w = self.bev_hw
        if query_init == "bev_heatmap":
            if h * w > 65536:
                raise ValueError(f"bev_heatmap selection supports up to 65536 cells, got {h} x {w}")
            if num_det_queries > h * w:
                raise ValueError(
                    f"num_det_queries ({num_det_queries}) exceeds the BEV cells ({h} x {w})"
                )
            self.heatmap_branch = nn.Sequential(
                nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, num_classes)
            )
            self.select_feat = nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d))
            self.select_pos = nn.Sequential(nn.Linear(2, d), nn.ReLU(inplace=True), nn.Linear(d, d))
            ys = (torch.arange(h, dtype=torch.float32) + 0.5) / h
            xs = (torch.arange(w, dtype=torch.float32) + 0.5) / w
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            self.register_buffer(
                "cell_centres", torch.stack([gx, gy], -1).reshape(1, h * w, 2), persistent=False
            )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Official init: xavier reference head, focal-loss prior (0.01) on the class bias."""
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)
        bias = -math.log((1 - 0.01) / 0.01)
        for br in self.cls_branches:
            nn.init.constant_(br[-1].bias, bias)
        if self.query_init == "bev_heatmap":
            nn.init.constant_(self.heatmap_branch[-1].bias, -math.log((1 - 0.1) / 0.1))
            for br in self.cls_branches:  # the heatmap logit carries the prior
                nn.init.zeros_(br[-1].bias)

    def select_queries(self, bev: Tensor) -> dict[str, Tensor]:
        """BEV query selection (``query_init="bev_heatmap"``).

        Args:
            bev: (B, H*W, D).

        Returns:
            heatmap (B, H*W, C) logits; index (B, Nd) selected cells (best first);
            ref_xy (B, Nd, 2) their centres in [0, 1]; feat (B, Nd, D) their BEV features.
        """
        b, hw, d = bev.shape
        h, w = self.bev_hw
        heatmap = self.heatmap_branch(bev)  # (B, HW, C)
        # Selection on the heatmap logit quantised to 1/16 (exact integers in float32), with
        # the cell index breaking ties: the ranking is then the same in every backend (torch
        # and onnxruntime differ by ~1e-6, which reorders near-equal scores otherwise) unless a
        # logit sits within that much of a bin edge. 3 x 3 local maxima first, then the rest.
        # The key is int32 (at most 6144 * 2**16 < 2**31): OpenVINO's CPU plugin computes
        # int64 as int32, and a wider key overflowed there (every selection differed).
        q = torch.floor(heatmap.amax(-1).clamp(-LOGIT_CLAMP, LOGIT_CLAMP) * 16.0)  # (B, HW)
        pooled = F.max_pool2d(q.reshape(b, 1, h, w), 3, stride=1, padding=1).reshape(b, hw)
        peak = (q >= pooled).int()
        cells = torch.arange(hw, device=bev.device, dtype=torch.int32)
        key = (q.int() + 1024 + peak * 4096) * 65536 + (65535 - cells)  # (B, HW) distinct int32
        index = key.topk(self.num_det_queries, dim=1).indices  # (B, Nd)
        ref_xy = torch.gather(
            self.cell_centres.expand(b, hw, 2), 1, index[..., None].expand(-1, -1, 2)
        )
        feat = torch.gather(bev, 1, index[..., None].expand(-1, -1, d))
        return {"heatmap": heatmap, "index": index, "ref_xy": ref_xy, "feat": feat}

    # --- coordinates -----------------------------------------------------------------------
    def denormalize(self, ref: Tensor) -> Tensor:
        """(..., 3) reference points in [0, 1] -> (..., 3) metres in the ego frame."""
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        return ref * (hi - lo) + lo

    def normalize(self, xyz: Tensor) -> Tensor:
        """(..., 3) metres in the ego frame -> (..., 3) reference points in [0, 1] (unclamped)."""
        lo, hi = self.pc_range[:3], self.pc_range[3:]
        return (xyz - lo) / (hi - lo)

    # --- forward ---------------------------------------------------------------------------
    def forward(
        self,
        bev: Tensor,
        track_query: Tensor,
        track_ref: Tensor,
        track_mask: Tensor,
        return_aux: bool = False,
    ) -> dict[str, Tensor | list[dict[str, Tensor]]]:
        """Decode detection, track and ego queries (the ``track`` graph).

        Args:
            bev: (B, H*W, D) the BEV feature B, row-major over (H, W).
            track_query: (B, Nt, 2D) [query_pos | query] per track slot.
            track_ref: (B, Nt, 3) slot reference points in [0, 1] (ego-motion compensated).
            track_mask: (B, Nt) 1.0 for a live slot.
            return_aux: also return every decoder layer's outputs under ``"aux"`` and, with
                ``query_init="bev_heatmap"``, the cell heatmap logits (B, H*W, C) under
                ``"heatmap"`` (training).

        Returns (Nq = Nd + Nt candidates, detection queries first, then the slots):
            cls_logits (B, Nq, C); box_code (B, Nq, 10) BOX_CODE_FIELDS, metres;
            ref_points (B, Nq, 3) refined reference points in [0, 1];
            query_feat (B, Nq, D) decoder output embeddings; query_pos (B, Nq, D) input
            positional queries; query_content (B, Nq, D) input content queries (the official
            QIM's residual base); sdc_box_code (B, 1, 10); sdc_cls_logits (B, 1, C); sdc_query (B, 1, D) the ego query's
            output embedding; past_traj (B, Nq + 1, past + fut, 2) the auxiliary trajectory
            offsets (ego last). With ``return_aux``: ``aux`` = per layer
            ``{"cls_logits", "box_code", "past_traj"}`` over all Nq + 1 queries (ego last).
        """
        b, nt = track_query.shape[:2]
        d, nd = self.embed_dims, self.num_det_queries
        emb = self.query_embedding.weight  # (Nd + 1, 2D) = [pos | feat]
        learned_pos, learned_feat = emb[:, :d], emb[:, d:]
        learned_ref = self.reference_points(learned_pos)  # (Nd + 1, 3) logits
        det_pos = learned_pos[:nd].expand(b, nd, d)
        det_feat = learned_feat[:nd].expand(b, nd, d)
        det_ref = learned_ref[:nd].expand(b, nd, 3)
        sel: dict[str, Tensor] = {}
        if self.query_init == "bev_heatmap":
            sel = self.select_queries(bev)
            det_pos = det_pos + self.select_pos(sel["ref_xy"])
            det_feat = det_feat + self.select_feat(sel["feat"])
            det_ref = torch.cat([inverse_sigmoid(sel["ref_xy"]), det_ref[..., 2:3]], dim=-1)
        # order: [detection (Nd), slots (Nt), ego (1)]
        query_pos = torch.cat(
            [
                det_pos,
                track_query[..., :d],
                learned_pos[nd:].expand(b, 1, d),
            ],
            dim=1,
        )  # (B, Nq + 1, D)
        query = torch.cat(
            [
                det_feat,
                track_query[..., d:],
                learned_feat[nd:].expand(b, 1, d),
            ],
            dim=1,
        )
        slot_ref = inverse_sigmoid(track_ref)  # (B, Nt, 3) logits
        if self.slot_z_from_query:
            slot_z = self.reference_points(track_query[..., :d])[..., 2:3]
            slot_ref = torch.cat([slot_ref[..., :2], slot_z], dim=-1)
        ref_logit = torch.cat(
            [
                det_ref,
                slot_ref,
                learned_ref[nd:].expand(b, 1, 3),
            ],
            dim=1,
        )  # (B, Nq + 1, 3)
        ones = track_mask.new_ones(b, nd)
        key_mask = torch.cat([ones, track_mask, ones[:, :1]], dim=1)  # (B, Nq + 1)

        # with BEV query selection, every candidate's class logits start from the heatmap logits
        # of its cell (detections: the selected cell; slots: the cell of their reference point;
        # the ego query: none), as CenterPoint scores its detections by the heatmap
        cls_prior = None
        if sel:
            h, w = self.bev_hw
            hm = sel["heatmap"]  # (B, HW, C)
            det_prior = torch.gather(hm, 1, sel["index"][..., None].expand(-1, -1, hm.shape[-1]))
            ix = (track_ref[..., 0] * w).floor().clamp(0, w - 1)
            iy = (track_ref[..., 1] * h).floor().clamp(0, h - 1)
            cell = (iy * w + ix).long()  # (B, Nt)
            slot_prior = torch.gather(hm, 1, cell[..., None].expand(-1, -1, hm.shape[-1]))
            cls_prior = torch.cat([det_prior, slot_prior, hm.new_zeros(b, 1, hm.shape[-1])], 1)
        query_content = query[:, : nd + nt]  # (B, Nq, D) the candidates' input content queries
        ref = ref_logit.sigmoid()
        aux: list[dict[str, Tensor]] = []
        cls = box = new_ref = past = query
        bev_cf = bev.transpose(1, 2).contiguous()  # (B, D, HW): one transpose for every layer
        for lid, layer in enumerate(self.layers):
            query = layer(query, query_pos, key_mask, bev_cf, self.bev_hw, ref[..., :2])
            cls = self.cls_branches[lid](query)  # (B, Nq + 1, C)
            if cls_prior is not None:
                cls = cls + cls_prior
            tmp = self.reg_branches[lid](query)  # (B, Nq + 1, 10)
            ref_in = inverse_sigmoid(ref)
            new_ref = torch.cat(
                [tmp[..., 0:2] + ref_in[..., 0:2], tmp[..., 4:5] + ref_in[..., 2:3]], dim=-1
            ).sigmoid()  # (B, Nq + 1, 3)
            xyz = self.denormalize(new_ref)
            box = torch.cat([xyz[..., 0:2], tmp[..., 2:4], xyz[..., 2:3], tmp[..., 5:10]], dim=-1)
            past = self.past_traj_reg_branches[lid](query).view(
                b, -1, self.past_steps + self.fut_steps, 2
            )
            if return_aux:
                aux.append({"cls_logits": cls, "box_code": box, "past_traj": past})
            ref = new_ref.detach()  # refinement is not back-propagated across layers (BEVFormer)
        nq = nd + nt
        out: dict[str, Tensor | list[dict[str, Tensor]]] = {
            "cls_logits": cls[:, :nq],
            "box_code": box[:, :nq],
            "ref_points": new_ref[:, :nq],
            "query_feat": query[:, :nq],
            "query_pos": query_pos[:, :nq],
            "query_content": query_content,
            "sdc_box_code": box[:, nq:],
            "sdc_cls_logits": cls[:, nq:],
            "sdc_query": query[:, nq:],
            "past_traj": past,
        }
        if return_aux:
            out["aux"] = aux
            if sel:
                out["heatmap"] = sel["heatmap"]
        return out


def compensate_refs(
    ref: Tensor,
    prev2curr: Tensor,
    track: TrackFormer,
    velocity: Tensor | None = None,
    dt_s: float | Tensor = 0.0,
) -> Tensor:
    """Move reference points from the previous ego frame into the current one.

    ref (B, N, 3) in [0, 1] over ``track.pc_range``, prev2curr (B, 4, 4) -> (B, N, 3) in
    [0, 1] (clamped). With ``velocity`` (B, N, 2) m/s in the previous ego frame, each point
    is first moved by ``velocity * dt_s`` (the official ``velo_update``: a track's reference
    point goes where its predicted velocity takes the object). The training twin of the
    runtime's numpy compensation.
    """
    xyz = track.denormalize(ref)  # (B, N, 3) metres, previous ego frame
    if velocity is not None:
        xyz = torch.cat([xyz[..., :2] + velocity * dt_s, xyz[..., 2:]], dim=-1)
    xyz = torch.einsum("bij,bnj->bni", prev2curr[:, :3, :3], xyz) + prev2curr[:, None, :3, 3]
    return track.normalize(xyz).clamp(0.0, 1.0)

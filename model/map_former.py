"""MapFormer (Panoptic SegFormer on the BEV, the official ``seg_head``).

Flow, as the official ``PansegformerHead``:

1. A deformable encoder refines the BEV B with a sine positional encoding (``transformer.encoder``).
2. The location decoder (``transformer.decoder``, Deformable DETR with box refinement) turns M
   thing queries into class logits and boxes (normalised cx, cy, w, h on the BEV grid); its last
   layer's queries are Q_M (``map_queries``), what MotionFormer attends to.
3. Mask decoders (``things_mask_head``, ``stuff_mask_head``): queries attend to the encoded BEV;
   each block's attention maps (one per head) are mixed by two small linears into one mask per
   query, the last one by ``attnen``.

Sub-module names follow the official tensors (``transformer.encoder.layers.N``,
``transformer.decoder.layers.N``, ``transformer.level_embeds``, ``transformer.reference_points``,
``query_embedding``, ``stuff_query``, ``cls_branches``, ``reg_branches``, ``reg_branches2``,
``cls_thing_branches``, ``cls_stuff_branches``, ``things_mask_head``, ``stuff_mask_head``).
The unused official ``seg_head.bev_embedding`` is absent.

Two behaviours (``official``):

* project (``official=False``): mask logits (thresholded after a sigmoid), masks of all M thing
  queries; with ``attn_levels`` > 1 every level samples the one BEV level (L * P points).
* official (``official=True``, ``uniad convert``): what the official ``PansegformerHead``
  computes. Its mask heads end in a ReLU (thresholded raw at 0.5 by the decode). Its
  deformable attention has ``attn_levels`` = 4 on the one BEV level, which mmcv's CUDA kernel
  reads with one-level strides (``one_level_read``): query q samples with the locations and
  weights that query q // 4 computed (heads and levels of that row re-read as heads of q).
  The checkpoint variant with one level (``uniad_base_e2e_seg_numlevel_1.pth``) is plain
  deformable attention. The thing mask head runs on the ``OFFICIAL_MAP_THINGS`` best
  (query, class) pairs of the location decoder (the official ``get_bboxes`` top-k), in that
  order; the torch-free decode of the outputs is ``uniad.runtime.official_map``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.graph_spec import OFFICIAL_MAP_THINGS
from uniad.model.attention_fold import folded_scores, folded_values
from uniad.model.config import UniADConfig
from uniad.model.deformable_attention import (
    MultiScaleDeformableAttention,
    SpatialShapes,
    linear_from_channels_first,
    ms_deform_attn,
    project_channels_first,
)
from uniad.model.layers import FFN, inverse_sigmoid, reg_branch, sine_positional_encoding


def one_level_read(t: Tensor, batch: int, queries: int, per_query: int) -> Tensor:
    """The first ``batch * queries * per_query`` numbers of ``t`` (contiguous, read in its
    memory order), as ``(batch, queries, per_query)``.

    This is how mmcv's CUDA kernel reads the sampling locations (``per_query`` = nH * 1 * P * 2)
    and attention weights (nH * 1 * P) of an attention built with L levels but given one
    spatial level: its strides come from the spatial shapes (one level), not from the (B, Q,
    nH, L, P[, 2]) tensor. ``t`` holds the rows of ceil(B * Q / L) queries or more.
    """
    n = batch * queries * per_query
    flat = t.reshape(-1)
    if flat.shape[0] < n:
        raise ValueError(f"one_level_read needs {n} numbers, the tensor holds {flat.shape[0]}")
    return flat[:n].view(batch, queries, per_query)


class OfficialSegAttention(MultiScaleDeformableAttention):
    """The official seg head's mmcv ``MultiScaleDeformableAttention`` (same parameters).

    With ``num_levels`` > 1 and one spatial level (the official ``uniad_base_e2e.pth``: 4
    levels on the BEV) the sampling locations and weights are read with one-level strides
    (``one_level_read``): with k = (q % L) * nH + h, query q, head h, point p uses the
    location and weight that query q // L computed for head k // L, level k % L, point p
    (q over the B * Q queries of the batch flattened); the weights are the softmax over the
    L * P of that query and head, so q's P weights of a head do not sum to one. Only the first ceil(B * Q / L) queries' offsets and weights are computed. Otherwise
    (levels equal to the spatial levels) it is plain deformable attention.

    Forward as ``MultiScaleDeformableAttention`` with one queue: query (B, Q, D), value
    (B, S, D) or channels first (B, D, S), reference_points (B, Q, 1, 2 | 4) -> (B, Q, D).
    """

    def sampling_official(
        self, query: Tensor, reference_points: Tensor, spatial_shapes: SpatialShapes
    ) -> tuple[Tensor, Tensor]:
        """Locations (B, Q, nH, 1, P, 2) and normalised weights (B, Q, nH, 1, P) as the kernel
        reads them, for a query with position added and one spatial level."""
        b, nq, d = query.shape
        nh, nl, npnt = self.num_heads, self.num_levels, self.num_points
        rows = -(-(b * nq) // nl)  # queries whose rows the kernel reads
        q_rows = query.reshape(1, b * nq, d)[:, :rows]
        ref = reference_points.reshape(1, b * nq, *reference_points.shape[2:])[:, :rows]
        loc = self.locations(q_rows, ref, list(spatial_shapes) * nl)  # (1, rows, nH, L, P, 2)
        wts = self.attention_weights(q_rows).view(1, rows, nh, nl * npnt).softmax(-1)
        loc = one_level_read(loc, b, nq, nh * npnt * 2).view(b, nq, nh, 1, npnt, 2)
        wts = one_level_read(wts, b, nq, nh * npnt).view(b, nq, nh, 1, npnt)
        return loc, wts

    def forward(
        self,
        query: Tensor,
        value: Tensor,
        reference_points: Tensor,
        spatial_shapes: SpatialShapes,
        query_pos: Tensor | None = None,
        identity: Tensor | None = None,
        channels_first: bool = False,
    ) -> Tensor:
        if len(spatial_shapes) == self.num_levels:
            return super().forward(
                query,
                value,
                reference_points,
                spatial_shapes,
                query_pos=query_pos,
                identity=identity,
                channels_first=channels_first,
            )
        if len(spatial_shapes) != 1:
            raise ValueError(
                f"the official seg attention has {self.num_levels} levels; give it one "
                f"spatial level or {self.num_levels}, not {len(spatial_shapes)}"
            )
        identity = query if identity is None else identity
        if query_pos is not None:
            query = query + query_pos
        loc, wts = self.sampling_official(query, reference_points, spatial_shapes)
        v = project_channels_first(self.value_proj, value, tokens=not channels_first)
        v = v.view(v.shape[0], self.num_heads, -1, v.shape[2])  # (B, nH, Dh, S)
        out = ms_deform_attn(
            v, spatial_shapes, loc, wts, channels_first=True, out_channels_first=True
        )  # (B, D, Q)
        return identity + linear_from_channels_first(self.output_proj, out)


class DecoderSelfAttention(nn.Module):
    """The location decoder's self-attention: mmcv's ``MultiheadAttention`` wrapper around
    torch's ``nn.MultiheadAttention`` (``attn``), with residual.

    Forward: query (B, Q, D), query_pos (B, Q, D) -> (B, Q, D); keys = query + pos,
    values = query.
    """

    def __init__(self, *, embed_dims: int, num_heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(embed_dims, num_heads, batch_first=True)

    def forward(self, query: Tensor, query_pos: Tensor | None = None) -> Tensor:
        qk = query if query_pos is None else query + query_pos
        return query + self.attn(qk, qk, query, need_weights=False)[0]


class DeformableEncoderLayer(nn.Module):
    """Deformable self-attention over the BEV, norm, FFN, norm (``attentions.0``, ``norms``);
    ``official``: the attention is ``OfficialSegAttention``."""

    def __init__(
        self,
        *,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        ffn_dim: int,
        official: bool = False,
    ) -> None:
        super().__init__()
        attn = OfficialSegAttention if official else MultiScaleDeformableAttention
        self.attentions = nn.ModuleList(
            [
                attn(
                    embed_dims=embed_dims,
                    num_heads=num_heads,
                    num_levels=num_levels,
                    num_points=num_points,
                )
            ]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(2))
        self.ffns = nn.ModuleList([FFN(embed_dims=embed_dims, ffn_dim=ffn_dim)])

    def forward(self, x: Tensor, pos: Tensor, ref: Tensor, hw: tuple[int, int]) -> Tensor:
        """x (B, HW, D), pos (B, HW, D), ref (B, HW, 1, 2) -> (B, HW, D)."""
        x = self.norms[0](self.attentions[0](x, x, ref, [hw], query_pos=pos))
        return self.norms[1](self.ffns[0](x))


class DeformableDecoderLayer(nn.Module):
    """Self-attention, norm, deformable cross-attention on the BEV, norm, FFN, norm;
    ``official``: the cross-attention is ``OfficialSegAttention``."""

    def __init__(
        self,
        *,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        ffn_dim: int,
        official: bool = False,
    ) -> None:
        super().__init__()
        attn = OfficialSegAttention if official else MultiScaleDeformableAttention
        self.attentions = nn.ModuleList(
            [
                DecoderSelfAttention(embed_dims=embed_dims, num_heads=num_heads),
                attn(
                    embed_dims=embed_dims,
                    num_heads=num_heads,
                    num_levels=num_levels,
                    num_points=num_points,
                ),
            ]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(3))
        self.ffns = nn.ModuleList([FFN(embed_dims=embed_dims, ffn_dim=ffn_dim)])

    def forward(
        self, q: Tensor, pos: Tensor, memory_cf: Tensor, ref: Tensor, hw: tuple[int, int]
    ) -> Tensor:
        """q, pos (B, M, D); memory_cf (B, D, HW), the encoded BEV channels first (one
        transpose for every layer); ref (B, M, 1, 2 | 4) -> (B, M, D)."""
        q = self.norms[0](self.attentions[0](q, pos))
        q = self.norms[1](
            self.attentions[1](q, memory_cf, ref, [hw], query_pos=pos, channels_first=True)
        )
        return self.norms[2](self.ffns[0](q))


class SegTransformer(nn.Module):
    """The official ``SegDeformableTransformer``: encoder + location decoder with box refinement
    (``official``: the official attention, ``OfficialSegAttention``)."""

    def __init__(
        self,
        *,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        ffn_dim: int,
        encoder_layers: int,
        decoder_layers: int,
        official: bool = False,
    ) -> None:
        super().__init__()
        kw: dict[str, Any] = dict(
            embed_dims=embed_dims,
            num_heads=num_heads,
            num_levels=num_levels,
            num_points=num_points,
            ffn_dim=ffn_dim,
            official=official,
        )
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList(
            DeformableEncoderLayer(**kw) for _ in range(encoder_layers)
        )
        self.decoder = nn.Module()
        self.decoder.layers = nn.ModuleList(
            DeformableDecoderLayer(**kw) for _ in range(decoder_layers)
        )
        self.level_embeds = nn.Parameter(torch.empty(num_levels, embed_dims))
        self.reference_points = nn.Linear(embed_dims, 2)
        nn.init.normal_(self.level_embeds)
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)


class Mlp(nn.Module):
    """timm ``Mlp`` of the mask blocks: fc1, GELU, fc2 (not DETR's ``uniad.model.layers.MLP``)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class SelfAttention(nn.Module):
    """Plain multi-head self-attention (``qkv``, ``proj``) of the stuff mask decoder."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        qkv = (
            self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        )
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, nH, N, Ch)
        out = ((q @ k.transpose(-2, -1)) * (c // self.num_heads) ** -0.5).softmax(-1) @ v
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class MaskAttention(nn.Module):
    """Cross-attention whose per-head attention logits also give a mask per query.

    ``linear_l1`` (nH -> nH, ReLU) and ``linear`` (nH -> 1) mix the heads' scaled dot products
    q.k over the BEV positions into one mask logit per (query, position). ``with_value=False`` is
    the official ``AttentionTail`` (mask only: no ``v`` / ``proj``). ``relu``: the official
    ``linear`` ends in a ReLU (the mask is then a non-negative score, not a logit).
    """

    def __init__(
        self, dim: int, num_heads: int, with_value: bool = True, relu: bool = False
    ) -> None:
        super().__init__()
        self.num_heads, self.scale, self.relu = num_heads, (dim // num_heads) ** -0.5, relu
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        if with_value:
            self.v = nn.Linear(dim, dim)
            self.proj = nn.Linear(dim, dim)
        self.linear_l1 = nn.Sequential(nn.Linear(num_heads, num_heads), nn.ReLU())
        self.linear = nn.Sequential(nn.Linear(num_heads, 1))
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        # masks start mostly empty (sigmoid(-2) = 0.12): map things cover few cells
        nn.init.constant_(self.linear[0].bias, -2.0)

    def forward(
        self,
        query: Tensor,
        memory: Tensor,
        memory_cf: Tensor,
        with_value: bool = True,
        with_mask: bool = True,
    ) -> tuple[Tensor | None, Tensor | None]:
        """query (B, N, D); memory (B, L, D) the keys and values, memory_cf (B, D, L) the same
        channels first -> (updated (B, N, D), None with ``with_value=False``; mask (B, N, L),
        None with ``with_mask=False``).

        Two exact forms of the same products (the layout is the runtime's business, not the
        math's): with many queries the keys are projected channels first, so q.k needs no
        transpose of an (L, D) tensor (OpenVINO's took 40 ms on the base BEV); with few
        queries (nH * N < D, the stuff head's one query) the projections fold into the query
        and the attention result: q.(W_k m + b_k) = (W_k^T q).m + q.b_k, and
        sum_l p (W_v m_l + b_v) = W_v (sum_l p m_l) + b_v, which costs nH * N * D * L instead of
        the L * D * D of projecting the whole BEV.
        """
        b, n, c = query.shape
        nh, ch = self.num_heads, c // self.num_heads
        fold = nh * n < c
        # the scale on q (N x D numbers), not on the (nH, N, L) logits
        q = (self.q(query) * self.scale).view(b, n, nh, ch).transpose(1, 2)  # (B, nH, N, Ch)
        if fold:
            attn = folded_scores(q, self.k.weight, self.k.bias, memory_cf)  # (B, nH, N, L)
        else:
            k = project_channels_first(self.k, memory_cf).view(b, nh, ch, -1)  # (B, nH, Ch, L)
            attn = q @ k  # (B, nH, N, L)
        mask = None
        if with_mask:
            # the heads' mix, channels first: (nH, nH) and (1, nH) products over N * L logits
            flat = attn.reshape(b, nh, -1)  # (B, nH, N * L)
            mix = torch.relu(project_channels_first(self.linear_l1[0], flat))
            mask = project_channels_first(self.linear[0], mix).view(b, n, -1)  # (B, N, L)
            if self.relu:
                mask = torch.relu(mask)
        if not with_value or not hasattr(self, "v"):
            return None, mask
        p = attn.softmax(-1)
        if fold:
            # the attention-weighted BEV from the channels-first memory (OpenVINO ran the
            # token-major product as a slow fused softmax-matmul: 22 ms for a 8 x 40000 x 256
            # product on the base BEV)
            x = folded_values(p, memory_cf, self.v.weight, self.v.bias, rows_sum_to_one=True)
        else:
            v = self.v(memory).view(b, -1, nh, ch).transpose(1, 2)  # (B, nH, L, Ch)
            x = p @ v
        return self.proj(x.transpose(1, 2).reshape(b, n, c)), mask


class MaskBlock(nn.Module):
    """Official ``Block``: [self-attn, norm3], mask attention, head_norm1, MLP, head_norm2."""

    def __init__(self, dim: int, num_heads: int, self_attn: bool, relu: bool = False) -> None:
        super().__init__()
        self.has_self_attn = self_attn
        self.head_norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = MaskAttention(dim, num_heads, relu=relu)
        self.head_norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        if self_attn:
            self.self_attention = SelfAttention(dim, num_heads)
            self.norm3 = nn.LayerNorm(dim, eps=1e-6)

    def forward(
        self, query: Tensor, memory: Tensor, memory_cf: Tensor, with_mask: bool = True
    ) -> tuple[Tensor, Tensor | None]:
        """The block's mask is the deep supervision of training; ``with_mask=False`` skips it."""
        if self.has_self_attn:
            query = self.norm3(query + self.self_attention(query))
        x, mask = self.attn(query, memory, memory_cf, with_mask=with_mask)
        assert x is not None
        query = self.head_norm1(query + x)
        query = self.head_norm2(query + self.mlp(query))
        return query, mask


class MaskHead(nn.Module):
    """Official ``SegMaskHead``: ``blocks`` then ``attnen`` (the final mask).

    Forward: query (B, N, D), query_pos (B, N, D) or None, memory (B, L, D), memory_cf the
    same (B, D, L) -> (final mask logits (B, N, L), per-block masks [(B, N, L)] (training
    only: empty in eval mode, where nothing reads them), per-block queries [(B, N, D)]).
    ``relu``: the official masks (ReLU at the end of each mask, see ``MaskAttention``).
    """

    def __init__(
        self, *, dim: int, num_heads: int, num_layers: int, self_attn: bool, relu: bool = False
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            MaskBlock(dim, num_heads, self_attn, relu) for _ in range(num_layers)
        )
        self.attnen = MaskAttention(dim, num_heads, with_value=False, relu=relu)

    def forward(
        self, query: Tensor, query_pos: Tensor | None, memory: Tensor, memory_cf: Tensor
    ) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        masks, queries = [], []
        for block in self.blocks:
            # the official block input is query + pos (the position stays in the residual)
            query, mask = block(
                query if query_pos is None else query + query_pos,
                memory,
                memory_cf,
                with_mask=self.training,
            )
            if mask is not None:
                masks.append(mask)
            queries.append(query)
        _, final = self.attnen(
            query if query_pos is None else query + query_pos, memory, memory_cf, False
        )
        assert final is not None
        return final, masks, queries


class Located(NamedTuple):
    """What the encoder and the location decoder give (``MapFormer.locate``).

    ``memory`` (B, HW, D) the encoded BEV, ``memory_cf`` the same (B, D, HW), ``query``
    (B, M, D) the last decoder layer's queries, ``query_pos`` (B, M, D) the learned query
    positions, ``cls`` and ``boxes`` per decoder layer: (B, M, MC) class logits and (B, M, 4)
    normalised (cx, cy, w, h) boxes (x along columns, y along rows).
    """

    memory: Tensor
    memory_cf: Tensor
    query: Tensor
    query_pos: Tensor
    cls: list[Tensor]
    boxes: list[Tensor]


class MapFormer(nn.Module):
    """Panoptic SegFormer map head on the BEV.

    Args:
        embed_dims: D.
        bev_h, bev_w: BEV grid (H rows, W cols).
        num_thing_queries: M; num_stuff_queries: S; num_thing_classes: MC.
        encoder_layers, location_layers, mask_layers, stuff_mask_layers: layer counts.
        num_heads, num_points, ffn_dim: attention sizes.
        attn_levels: deformable-attention level count on the one BEV level (project: all
            sample it; official: read with one-level strides, ``OfficialSegAttention``).
        mask_downsample: masks are average-pooled by this factor (Hm = H / factor).
        official: the official head (module docstring): ``forward`` returns the official
            outputs (``forward_official``); needs ``mask_downsample`` 1.
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        bev_h: int,
        bev_w: int,
        num_thing_queries: int,
        num_stuff_queries: int,
        num_thing_classes: int,
        encoder_layers: int,
        location_layers: int,
        mask_layers: int,
        stuff_mask_layers: int,
        num_heads: int,
        num_points: int,
        ffn_dim: int,
        attn_levels: int = 1,
        mask_downsample: int = 1,
        official: bool = False,
    ) -> None:
        super().__init__()
        if bev_h % mask_downsample or bev_w % mask_downsample:
            raise ValueError(
                f"BEV {bev_h}x{bev_w} is not divisible by mask_downsample {mask_downsample}"
            )
        if official and mask_downsample != 1:
            raise ValueError(
                f"the official map head predicts masks at the BEV resolution: mask_downsample "
                f"must be 1, not {mask_downsample}"
            )
        d = embed_dims
        self.embed_dims, self.bev_h, self.bev_w = d, bev_h, bev_w
        self.num_stuff, self.mask_downsample = num_stuff_queries, mask_downsample
        self.num_thing_classes, self.official = num_thing_classes, official
        self.transformer = SegTransformer(
            embed_dims=d,
            num_heads=num_heads,
            num_levels=attn_levels,
            num_points=num_points,
            ffn_dim=ffn_dim,
            encoder_layers=encoder_layers,
            decoder_layers=location_layers,
            official=official,
        )
        self.query_embedding = nn.Embedding(num_thing_queries, 2 * d)  # [query_pos | query]
        self.stuff_query = nn.Embedding(num_stuff_queries, 2 * d)  # [query | query_pos]
        self.cls_branches = nn.ModuleList(
            nn.Linear(d, num_thing_classes) for _ in range(location_layers)
        )
        self.reg_branches = nn.ModuleList(reg_branch(d, 4) for _ in range(location_layers))
        self.reg_branches2 = nn.ModuleList(reg_branch(d, 4) for _ in range(mask_layers))
        self.cls_thing_branches = nn.ModuleList(
            nn.Linear(d, num_thing_classes) for _ in range(mask_layers)
        )
        self.cls_stuff_branches = nn.ModuleList(nn.Linear(d, 1) for _ in range(stuff_mask_layers))
        self.things_mask_head = MaskHead(
            dim=d, num_heads=num_heads, num_layers=mask_layers, self_attn=False, relu=official
        )
        self.stuff_mask_head = MaskHead(
            dim=d, num_heads=num_heads, num_layers=stuff_mask_layers, self_attn=True, relu=official
        )
        self.register_buffer(
            "pos", sine_positional_encoding(bev_h, bev_w, d // 2), persistent=False
        )
        ys = (torch.arange(bev_h, dtype=torch.float32) + 0.5) / bev_h
        xs = (torch.arange(bev_w, dtype=torch.float32) + 0.5) / bev_w
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        self.register_buffer(
            "ref", torch.stack([gx, gy], -1).reshape(1, -1, 1, 2), persistent=False
        )
        self._init_heads()

    def _init_heads(self) -> None:
        bias = -math.log((1 - 0.01) / 0.01)  # prior probability 0.01 (focal loss)
        for m in [*self.cls_branches, *self.cls_thing_branches, *self.cls_stuff_branches]:
            nn.init.constant_(m.bias, bias)
        for m in [*self.reg_branches, *self.reg_branches2]:
            nn.init.zeros_(m[-1].weight)
            nn.init.zeros_(m[-1].bias)
        nn.init.constant_(self.reg_branches[0][-1].bias[2:], -2.0)

    def _masks(self, logits: Tensor) -> Tensor:
        """(B, N, HW) -> (B, N, Hm, Wm)."""
        b, n, _ = logits.shape
        m = logits.view(b, n, self.bev_h, self.bev_w)
        if self.mask_downsample > 1:
            m = F.avg_pool2d(m, self.mask_downsample)
        return m

    def locate(self, bev: Tensor) -> Located:
        """The encoder and the location decoder (the official ``PansegformerHead.forward``) of
        the BEV feature B (B, HW, D)."""
        b = bev.shape[0]
        hw = (self.bev_h, self.bev_w)
        tr = self.transformer
        pos = (self.pos + tr.level_embeds[0]).expand(b, -1, -1)
        memory = bev
        ref = self.ref.expand(b, -1, -1, -1)
        for layer in tr.encoder.layers:
            memory = layer(memory, pos, ref, hw)

        d = self.embed_dims
        query_pos = self.query_embedding.weight[None, :, :d].expand(b, -1, -1)
        q = self.query_embedding.weight[None, :, d:].expand(b, -1, -1)
        reference = tr.reference_points(query_pos).sigmoid()  # (B, M, 2), refined to boxes
        cls_all, box_all = [], []
        memory_cf = memory.transpose(1, 2).contiguous()  # (B, D, HW), once for every layer
        for lid, layer in enumerate(tr.decoder.layers):
            q = layer(q, query_pos, memory_cf, reference[:, :, None], hw)
            tmp = self.reg_branches[lid](q)
            if reference.shape[-1] == 2:
                tmp = torch.cat([tmp[..., :2] + inverse_sigmoid(reference), tmp[..., 2:]], -1)
            else:
                tmp = tmp + inverse_sigmoid(reference)
            boxes = tmp.sigmoid()
            cls_all.append(self.cls_branches[lid](q))
            box_all.append(boxes)
            reference = boxes.detach()
        return Located(memory, memory_cf, q, query_pos, cls_all, box_all)

    def forward_official(self, bev: Tensor) -> dict[str, Tensor]:
        """The official head (``forward_test`` up to the masks of ``get_bboxes``), batch 1.

        Args:
            bev: (1, HW, D) the BEV feature (the official ``bev_embed`` (HW, 1, D) transposed).

        Returns (K = ``OFFICIAL_MAP_THINGS``, at most M * MC):
            ``map_queries`` (1, M, D) and ``map_query_pos`` (1, M, D): the last decoder layer's
            queries of all M thing queries and their learned positions (the official
            ``args_tuple`` ``query`` and ``query_pos``, which the motion head takes);
            ``map_cls_logits`` (1, M, MC), ``map_boxes`` (1, M, 4) normalised (cx, cy, w, h)
            (x along columns, y along rows) of the last decoder layer;
            ``map_thing_index`` (1, K) int64: the K best (query, class) pairs by sigmoid score,
            best first, as flat indices query * MC + class (the official top-k);
            ``map_thing_scores`` (1, K) their sigmoid scores;
            ``map_thing_masks`` (1, K, H, W): the thing mask head on those queries (without
            position), ReLU scores; ``map_stuff_masks`` (1, S, H, W) likewise for the stuff
            queries (S = 1: drivable area).
        """
        if bev.shape[0] != 1:
            raise ValueError(f"the official map head runs batch 1, got a batch of {bev.shape[0]}")
        o = self.locate(bev)
        memory, memory_cf, q = o.memory, o.memory_cf, o.query
        cls, boxes = o.cls[-1], o.boxes[-1]
        mc = self.num_thing_classes
        k = min(OFFICIAL_MAP_THINGS, cls.shape[1] * mc)
        scores, index = cls.sigmoid().reshape(1, -1).topk(k, dim=1)
        thing_q = q.gather(1, (index // mc)[..., None].expand(-1, -1, q.shape[-1]))
        thing_final, _, _ = self.things_mask_head(thing_q, None, memory, memory_cf)
        d = self.embed_dims
        sq = self.stuff_query.weight[None, :, :d]
        spos = self.stuff_query.weight[None, :, d:]
        stuff_final, _, _ = self.stuff_mask_head(sq, spos, memory, memory_cf)
        return {
            "map_queries": q,
            "map_query_pos": o.query_pos,
            "map_cls_logits": cls,
            "map_boxes": boxes,
            "map_thing_index": index,
            "map_thing_scores": scores,
            "map_thing_masks": self._masks(thing_final),
            "map_stuff_masks": self._masks(stuff_final),
        }

    def forward(self, bev: Tensor) -> dict[str, Tensor | list[dict[str, Tensor]]]:
        """Map thing/stuff predictions from the BEV (``official``: ``forward_official``).

        Args:
            bev: (B, HW, D) the BEV feature B.

        Returns:
            ``map_queries`` (B, M, D) Q_M (last location-decoder layer),
            ``map_cls_logits`` (B, M, MC), ``map_boxes`` (B, M, 4) normalised (cx, cy, w, h) on the
            BEV grid (x along columns, y along rows), ``map_thing_masks`` (B, M, Hm, Wm) logits,
            ``map_stuff_masks`` (B, S, Hm, Wm) logits; in training also ``aux``: a list with one
            dict per earlier location layer (``cls_logits``, ``boxes``) and ``aux_masks``: per
            mask block ``thing_masks``, ``thing_cls_logits``, ``thing_boxes`` and per stuff block
            ``stuff_masks``, ``stuff_cls_logits``.
        """
        if self.official:
            return dict(self.forward_official(bev))
        b = bev.shape[0]
        d = self.embed_dims
        memory, memory_cf, q, _, cls_all, box_all = self.locate(bev)
        thing_final, thing_masks, thing_queries = self.things_mask_head(q, None, memory, memory_cf)
        sq = self.stuff_query.weight[None, :, :d].expand(b, -1, -1)
        spos = self.stuff_query.weight[None, :, d:].expand(b, -1, -1)
        stuff_final, stuff_masks, stuff_queries = self.stuff_mask_head(sq, spos, memory, memory_cf)
        out: dict[str, Tensor | list[dict[str, Tensor]]] = {
            "map_queries": q,
            "map_cls_logits": cls_all[-1],
            "map_boxes": box_all[-1],
            "map_thing_masks": self._masks(thing_final),
            "map_stuff_masks": self._masks(stuff_final),
        }
        if self.training:
            out["aux"] = [
                {"cls_logits": c, "boxes": x}
                for c, x in zip(cls_all[:-1], box_all[:-1], strict=True)
            ]
            aux_masks: list[dict[str, Tensor]] = []
            for i, (m, tq) in enumerate(zip(thing_masks, thing_queries, strict=True)):
                box = (self.reg_branches2[i](tq) + inverse_sigmoid(box_all[-1].detach())).sigmoid()
                aux_masks.append(
                    {
                        "thing_masks": self._masks(m),
                        "thing_cls_logits": self.cls_thing_branches[i](tq),
                        "thing_boxes": box,
                    }
                )
            for i, (m, sqi) in enumerate(zip(stuff_masks, stuff_queries, strict=True)):
                aux_masks.append(
                    {
                        "stuff_masks": self._masks(m),
                        "stuff_cls_logits": self.cls_stuff_branches[i](sqi),
                    }
                )
            out["aux_masks"] = aux_masks
        return out


def build_map_former(cfg: UniADConfig) -> MapFormer:
    """The MapFormer of a config (``cfg.map``)."""
    m = cfg.map
    return MapFormer(
        embed_dims=cfg.embed_dims,
        bev_h=cfg.bev.bev_h,
        bev_w=cfg.bev.bev_w,
        num_thing_queries=m.num_thing_queries,
        num_stuff_queries=m.num_stuff_queries,
        num_thing_classes=m.num_thing_classes,
        encoder_layers=m.encoder_layers,
        location_layers=m.location_layers,
        mask_layers=m.mask_layers,
        stuff_mask_layers=m.stuff_mask_layers,
        num_heads=m.num_heads,
        num_points=m.points,
        ffn_dim=m.ffn_dim,
        attn_levels=m.attn_levels,
        mask_downsample=m.mask_downsample,
        official=cfg.conventions == "official",
    )

"""Multi-scale deformable attention (Deformable DETR) in plain PyTorch, built on ``grid_sample``.

The official model runs mmcv's CUDA kernel ``MultiScaleDeformableAttnFunction``; the same math is
bilinear sampling of each value level at ``sampling_locations`` followed by a weighted sum over
levels and points, which ``F.grid_sample(align_corners=False, padding_mode="zeros")`` computes
with standard ONNX operators (``GridSample``, opset >= 16). A location ``u`` in [0, 1] maps to the
feature pixel ``u * W - 0.5``, exactly as the kernel; samples outside the map read zeros.

``ms_deform_attn_naive`` is a loop-based reference (explicit bilinear interpolation) that the tests
compare against; it is slow and only for tests.

Modules (parameter names as mmcv's, so the official tensors map 1:1):

* ``MultiScaleDeformableAttention``: ``sampling_offsets``, ``attention_weights``, ``value_proj``,
  ``output_proj``. ``num_queues > 1`` gives BEVFormer's temporal self-attention layout (several
  value "queues", the query is the concatenation of the queues' queries, outputs averaged over
  the queues). Reference points are (B, Q, L, 2) centres or (B, Q, L, 4) boxes (cx, cy, w, h).
* ``MSDeformableAttention3D``: BEVFormer's spatial cross-attention core: no ``output_proj``,
  reference points (B, Q, Z, 2) with Z pillar anchors sharing the points of a head.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

SpatialShapes = list[tuple[int, int]]

#: Queries per ``grid_sample`` call. Bounds the memory of one call, (B*nH, Dh, chunk, P) floats,
#: when Q is large (base: 40000 BEV queries x 6 cameras); nano and tiny fit in one chunk.
QUERY_CHUNK = 10000


def offset_scale(
    spatial_shapes: SpatialShapes, num_heads: int, num_points: int, like: Tensor
) -> Tensor:
    """(nH * L * P * 2,) 1 / (w, h) of each offset channel's level, channels ordered
    (head, level, point, xy) as the ``sampling_offsets`` projection."""
    inv = torch.tensor(
        [[1.0 / w, 1.0 / h] for h, w in spatial_shapes], dtype=like.dtype, device=like.device
    )  # (L, 2)
    return inv[None, :, None, :].expand(num_heads, -1, num_points, -1).reshape(-1)


def project_channels_first(linear: nn.Linear, x: Tensor, tokens: bool = False) -> Tensor:
    """``linear`` applied along the channels, with a channels-first (N, D_out, S) result.

    ``x`` is channels first (N, D_in, S), or with ``tokens`` token-major (N, S, D_in). Either
    way it is one batched product ``W @ x`` (``W @ x^T`` for tokens): OpenVINO folds the
    transpose of a token-major input into its MatMul, where a Transpose node of a base
    BEV-sized value (40000 x 256) took 40 ms and of the six cameras' features 145 ms, and
    torch's ``baddbmm`` reads the transposed view in place (``torch.matmul`` of a 2-D weight
    and a 3-D input copies it: 29 against 41 ms on the base BEV; a 1 x 1 ``conv1d`` 51 ms). The
    deformable attention's value then reaches ``grid_sample``'s (N, C, h, w) layout with a
    reshape only. Same weights as ``linear(x).transpose(1, 2)``."""
    x_cf = x.transpose(1, 2) if tokens else x
    w = linear.weight.expand(x_cf.shape[0], -1, -1)  # (N, D_out, D_in), no copy
    if linear.bias is None:
        return torch.bmm(w, x_cf)
    return torch.baddbmm(linear.bias[None, :, None], w, x_cf)


def linear_from_channels_first(linear: nn.Linear, x_cf: Tensor) -> Tensor:
    """``linear`` of a channels-first (N, D_in, S) tensor, token-major out: (N, S, D_out).

    The transpose goes into the product (OpenVINO: a MatMul with a transposed input, no
    Transpose node; torch: ``baddbmm`` of the transposed view)."""
    x = x_cf.transpose(1, 2)
    w = linear.weight.t().expand(x.shape[0], -1, -1)  # (N, D_in, D_out)
    if linear.bias is None:
        return torch.bmm(x, w)
    return torch.baddbmm(linear.bias[None, None, :], x, w)


def ms_deform_attn(
    value: Tensor | list[Tensor],
    spatial_shapes: SpatialShapes,
    sampling_locations: Tensor,
    attention_weights: Tensor,
    logits: bool = False,
    channels_first: bool = False,
    out_channels_first: bool = False,
    weights_channels_first: bool = False,
) -> Tensor:
    """Deformable attention core.

    Args:
        value: (B, S, nH, Dh) with S = sum(h * w) over ``spatial_shapes``, levels concatenated;
            with ``channels_first`` (B, nH, Dh, S) (``project_channels_first``), which reaches
            ``grid_sample``'s layout without a transpose, or a list of one (B, nH, Dh, h * w)
            per level (no split).
        spatial_shapes: [(h, w)] per level (python ints: shapes are static for export).
        sampling_locations: (B, Q, nH, L, P, 2) in [0, 1], (x, y) order.
        attention_weights: (B, Q, nH, L, P), normalised over (L, P) by the caller, or, with
            ``logits=True``, their logits: the softmax over (L, P) is then taken here in the
            points-major layout (a reduction over middle axes, which onnxruntime vectorises;
            its Softmax over a last axis of 4 to 16 is slow). With ``weights_channels_first``
            (B, nH, L, P, Q) (``MultiScaleDeformableAttention.weight_logits``), the layout the
            sum over points takes, so no transpose of a (Q, nH * L * P) tensor.

    Returns:
        (B, Q, nH * Dh), or with ``out_channels_first`` (B, nH * Dh, Q) (the layout the heads
        are summed in: no transpose).
    """
    if isinstance(value, list):
        if not channels_first:
            raise ValueError("a list of per-level values must be channels first")
        b, nh, dh = value[0].shape[:3]
        ns = sum(v.shape[3] for v in value)
    elif channels_first:
        b, nh, dh, ns = value.shape
    else:
        b, ns, nh, dh = value.shape
    _, q, _, nl, npnt, _ = sampling_locations.shape
    if nl != len(spatial_shapes):
        raise ValueError(f"sampling_locations has {nl} levels but spatial_shapes {spatial_shapes}")
    sizes = [h * w for h, w in spatial_shapes]
    if sum(sizes) != ns:
        raise ValueError(f"value has {ns} tokens, spatial_shapes sum to {sum(sizes)}")
    if isinstance(value, list):
        if [v.shape[3] for v in value] != sizes:
            raise ValueError(f"per-level values of {[v.shape[3] for v in value]} tokens, "
                             f"spatial_shapes {spatial_shapes}")  # fmt: skip
        value_list = list(value)
    else:
        value_list = list(value.split(sizes, dim=3 if channels_first else 1))
    grids = 2.0 * sampling_locations - 1.0  # grid_sample coordinates in [-1, 1]
    # points-major layouts: the weighted sum over the P points then reduces a middle axis
    # with the Q queries contiguous (a vectorised add of rows), where a reduction over a last
    # axis of 4 to 16 points is slow in onnxruntime (measured: the spatial cross-attention's
    # ReduceSum was 5.6 of the nano BEV encoder's 52 ms)
    # (B, Q, nH, L, P) -> (B*nH, 1, L, P, Q)
    if weights_channels_first:
        w_ = attention_weights.reshape(b * nh, 1, nl, npnt, q)
    else:
        w_ = attention_weights.permute(0, 2, 3, 4, 1).reshape(b * nh, 1, nl, npnt, q)
    if logits:
        w_ = torch.exp(w_ - w_.amax(dim=(2, 3), keepdim=True))
        w_ = w_ / w_.sum(dim=(2, 3), keepdim=True)
    # (B, h*w, nH, Dh) -> (B*nH, Dh, h, w) per level (channels first: a reshape only)
    values = [
        (v if channels_first else v.permute(0, 2, 3, 1)).reshape(b * nh, dh, h, w)
        for v, (h, w) in zip(value_list, spatial_shapes, strict=True)
    ]
    chunks = []
    for q0 in range(0, q, QUERY_CHUNK):
        q1 = min(q, q0 + QUERY_CHUNK)
        acc = None
        for lvl in range(nl):
            # (B, Qc, nH, P, 2) -> (B*nH, P, Qc, 2)
            g = grids[:, q0:q1, :, lvl].permute(0, 2, 3, 1, 4).reshape(b * nh, npnt, q1 - q0, 2)
            sampled = F.grid_sample(
                values[lvl], g, mode="bilinear", padding_mode="zeros", align_corners=False
            )  # (B*nH, Dh, P, Qc)
            # weight and reduce one level (and one query chunk) at a time: the peak memory is
            # that of one (B*nH, Dh, P, Qc) sample, not of all levels stacked (the base BEV
            # encoder's spatial cross-attention samples 6 cameras x 40000 queries)
            part = (sampled * w_[:, :, lvl, :, q0:q1]).sum(2)  # (B*nH, Dh, Qc)
            acc = part if acc is None else acc + part
        assert acc is not None
        chunks.append(acc)
    out = chunks[0] if len(chunks) == 1 else torch.cat(chunks, dim=2)  # (B*nH, Dh, Q)
    out = out.view(b, nh * dh, q)
    return out if out_channels_first else out.transpose(1, 2).contiguous()


def ms_deform_attn_naive(
    value: Tensor,
    spatial_shapes: SpatialShapes,
    sampling_locations: Tensor,
    attention_weights: Tensor,
) -> Tensor:
    """Reference implementation of ``ms_deform_attn`` with explicit bilinear interpolation.

    Same arguments and result as ``ms_deform_attn``; loops in python over every sample (tests only).
    """
    b, _, nh, dh = value.shape
    _, q, _, nl, npnt, _ = sampling_locations.shape
    out = value.new_zeros(b, q, nh, dh)
    locs = sampling_locations.detach()  # python-float interpolation: no gradient to locations
    starts = [0]
    for h, w in spatial_shapes:
        starts.append(starts[-1] + h * w)
    for bi in range(b):
        for lvl, (h, w) in enumerate(spatial_shapes):
            fmap = value[bi, starts[lvl] : starts[lvl + 1]].view(h, w, nh, dh)
            for qi in range(q):
                for hi in range(nh):
                    for pi in range(npnt):
                        x = float(locs[bi, qi, hi, lvl, pi, 0]) * w - 0.5
                        y = float(locs[bi, qi, hi, lvl, pi, 1]) * h - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        acc = value.new_zeros(dh)
                        for yy in (y0, y0 + 1):
                            for xx in (x0, x0 + 1):
                                if 0 <= yy < h and 0 <= xx < w:
                                    wt = (1 - abs(x - xx)) * (1 - abs(y - yy))
                                    acc = acc + wt * fmap[yy, xx, hi]
                        out[bi, qi, hi] += attention_weights[bi, qi, hi, lvl, pi] * acc
    return out.view(b, q, nh * dh)


def init_deformable_projections(
    sampling_offsets: nn.Linear,
    attention_weights: nn.Linear,
    value_proj: nn.Linear,
    num_heads: int,
    groups: tuple[int, ...],
    num_points: int,
) -> None:
    """mmcv's initialisation of a deformable attention's three projections, in place.

    ``sampling_offsets``: zero weight, bias = points fanned out on a circle per head, laid out
    (num_heads, *groups, num_points, 2) (``groups``: e.g. (levels,), (queues, levels) or
    (steps,)), point ``i`` at radius ``i + 1``; ``attention_weights``: zeros (uniform weights
    after the softmax); ``value_proj``: Xavier-uniform weight, zero bias (the only random draw).
    """
    nn.init.zeros_(sampling_offsets.weight)
    thetas = torch.arange(num_heads, dtype=torch.float32) * (2.0 * math.pi / num_heads)
    grid = torch.stack([thetas.cos(), thetas.sin()], -1)
    grid = grid / grid.abs().max(-1, keepdim=True)[0]  # (nH, 2)
    grid = grid.view(num_heads, *(1 for _ in groups), 1, 2).repeat(1, *groups, num_points, 1)
    for i in range(num_points):
        grid[..., i, :] *= i + 1
    with torch.no_grad():
        sampling_offsets.bias.copy_(grid.reshape(-1))
    nn.init.zeros_(attention_weights.weight)
    nn.init.zeros_(attention_weights.bias)
    nn.init.xavier_uniform_(value_proj.weight)
    nn.init.zeros_(value_proj.bias)


class MultiScaleDeformableAttention(nn.Module):
    """mmcv ``MultiScaleDeformableAttention`` (and BEVFormer ``TemporalSelfAttention`` layout).

    Args:
        embed_dims: D.
        num_heads: nH (D must be divisible by it).
        num_levels: L value levels.
        num_points: P sampling points per head and level.
        num_queues: value queues (1: plain deformable attention; 2: BEVFormer temporal
            self-attention over [previous BEV, current queries]); the offset/weight heads see the
            queues' queries concatenated (num_queues * D) and predict per-queue samples.
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        num_queues: int = 1,
    ) -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_levels, self.num_points, self.num_queues = num_levels, num_points, num_queues
        qd = embed_dims * num_queues
        self.sampling_offsets = nn.Linear(qd, num_queues * num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(qd, num_queues * num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """mmcv's initialisation: points fanned out on a circle per head, uniform weights."""
        # bias layout (nH, queues, L, P, 2) as the official view (B, Q, nH, queues, L, P, 2)
        init_deformable_projections(
            self.sampling_offsets,
            self.attention_weights,
            self.value_proj,
            self.num_heads,
            (self.num_queues, self.num_levels),
            self.num_points,
        )
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def sampling(
        self,
        query: Tensor,
        reference_points: Tensor,
        spatial_shapes: SpatialShapes,
        normalise: bool = True,
    ) -> tuple[Tensor, Tensor]:
        """Sampling locations and weights for every queue, token-major.

        Args:
            query: (B, Q, num_queues * D) with position already added.
            reference_points: (B, Q, L, 2) or (B, Q, L, 4), normalised.
            normalise: softmax the weights over (L, P); False returns the logits.

        Returns:
            locations (B * num_queues, Q, nH, L, P, 2) and weights (B * num_queues, Q, nH, L, P),
            queue-major inside each batch element (b0q0, b0q1, ...), as the official layout.
            (``forward`` takes the weights channels first instead: ``weight_logits``.)
        """
        b, nq, _ = query.shape
        nh, nl, npnt, nqu = self.num_heads, self.num_levels, self.num_points, self.num_queues
        wts = self.attention_weights(query).view(b, nq, nh, nqu, nl * npnt)
        if normalise:
            wts = wts.softmax(-1)
        wts = wts.view(b, nq, nh, nqu, nl, npnt)
        wts = wts.permute(0, 3, 1, 2, 4, 5).reshape(b * nqu, nq, nh, nl, npnt)
        return self.locations(query, reference_points, spatial_shapes), wts

    def weight_logits(self, query: Tensor) -> Tensor:
        """query (B, Q, num_queues * D) -> attention-weight logits channels first, (B *
        num_queues, nH, L, P, Q) (queue-major per batch element): one product with the
        transpose folded in, already in the layout of the sum over points."""
        b, nq, _ = query.shape
        nh, nl, npnt, nqu = self.num_heads, self.num_levels, self.num_points, self.num_queues
        w = project_channels_first(self.attention_weights, query, tokens=True)
        w = w.view(b, nh, nqu, nl, npnt, nq)  # output channels (nH, queues, L, P)
        if nqu > 1:
            w = w.transpose(1, 2)  # (B, queues, nH, L, P, Q)
        return w.reshape(b * nqu, nh, nl, npnt, nq)

    def locations(
        self, query: Tensor, reference_points: Tensor, spatial_shapes: SpatialShapes
    ) -> Tensor:
        """Sampling locations (B * num_queues, Q, nH, L, P, 2) in [0, 1] (see ``sampling``).

        Token-major: a channels-first offset projection would save OpenVINO the per-level
        transpose to ``grid_sample``'s layout, but its MatMul ran slower than the token-major
        FullyConnected by as much (measured on the base BEV encoder)."""
        b, nq, _ = query.shape
        nh, nl, npnt, nqu = self.num_heads, self.num_levels, self.num_points, self.num_queues
        off = self.sampling_offsets(query).view(b, nq, nh, nqu, nl, npnt, 2)
        # (B, Q, nH, queues, ...) -> (B * queues, Q, nH, ...)
        off = off.permute(0, 3, 1, 2, 4, 5, 6).reshape(b * nqu, nq, nh, nl, npnt, 2)
        ref = reference_points.repeat_interleave(nqu, dim=0) if nqu > 1 else reference_points
        if ref.shape[-1] == 2:
            # off / (w, h) of its level, as a multiply by a flat per-channel scale
            scale = offset_scale(spatial_shapes, nh, npnt, query).view(nh, nl, npnt, 2)
            return ref[:, :, None, :, None, :] + off * scale
        if ref.shape[-1] == 4:
            return ref[:, :, None, :, None, :2] + off / npnt * ref[:, :, None, :, None, 2:] * 0.5
        raise ValueError(f"reference_points must end in 2 or 4, got {tuple(ref.shape)}")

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
        """Deformable attention with residual.

        Args:
            query: (B, Q, D).
            value: (B * num_queues, S, D), queue-major per batch element (for temporal
                self-attention: [prev_bev_b0, queries_b0, prev_bev_b1, ...]); with
                ``channels_first`` (B, D, S) (one queue only): a value that several layers
                share is transposed once by the caller, not once per layer here.
            reference_points: (B, Q, L, 2 | 4) in [0, 1] (L may be 1: broadcast to levels).
            spatial_shapes: [(h, w)] per level of ``value``; a single level with
                ``num_levels > 1`` means every level samples that one map.
            query_pos: (B, Q, D) added to the query (not to the residual).
            identity: residual (default: ``query``).

        Returns:
            (B, Q, D) = identity + output_proj(attention).
        """
        identity = query if identity is None else identity
        if query_pos is not None:
            query = query + query_pos
        b, nq, d = query.shape
        if channels_first and self.num_queues > 1:
            raise ValueError("a channels-first value has one queue (temporal self-attention "
                             "builds its query from the token-layout value)")  # fmt: skip
        if self.num_queues > 1:
            # the official TSA query: [value of queue 0 (previous BEV), query]
            q_in = torch.cat([value.view(b, self.num_queues, -1, d)[:, 0], query], dim=-1)
        else:
            q_in = query
        shared = len(spatial_shapes) == 1 and self.num_levels > 1
        shapes = spatial_shapes * self.num_levels if shared else spatial_shapes
        loc = self.locations(q_in, reference_points, shapes)
        wts = self.weight_logits(q_in)  # (N, nH, L, P, Q)
        if shared:
            # the official map head's attention has L = 4 levels on a single BEV level: every
            # level samples that one map, i.e. L * P points on one level
            loc = loc.flatten(3, 4).unsqueeze(3)  # (N, Q, nH, 1, L * P, 2)
            wts = wts.flatten(2, 3).unsqueeze(2)  # (N, nH, 1, L * P, Q)
        # the value goes channels first in one matrix product (``project_channels_first``),
        # the heads' sum comes out channels first, and the output projection reads it with
        # the transpose folded in: no Transpose node of a (S, D) or (Q, D) tensor
        v = project_channels_first(self.value_proj, value, tokens=not channels_first)
        v = v.view(v.shape[0], self.num_heads, -1, v.shape[2])  # (B * queues, nH, Dh, S)
        out = ms_deform_attn(
            v,
            spatial_shapes,
            loc,
            wts,
            logits=True,
            channels_first=True,
            out_channels_first=True,
            weights_channels_first=True,
        )  # (B * queues, D, Q)
        if self.num_queues > 1:
            out = out.view(b, self.num_queues, d, nq).mean(1)
        return identity + linear_from_channels_first(self.output_proj, out)


class MSDeformableAttention3D(nn.Module):
    """BEVFormer's ``MSDeformableAttention3D``: pillar anchors share each head's points.

    Points per head and level P are split over the Z anchors of a pillar (P % Z == 0): anchor z
    gets P / Z points around its projection. No output projection (the spatial cross-attention
    applies one after averaging over cameras).
    """

    def __init__(
        self, *, embed_dims: int, num_heads: int, num_levels: int, num_points: int
    ) -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_levels, self.num_points = num_levels, num_points
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        init_deformable_projections(
            self.sampling_offsets,
            self.attention_weights,
            self.value_proj,
            self.num_heads,
            (self.num_levels,),
            self.num_points,
        )

    def forward(
        self,
        query: Tensor,
        value: Tensor | list[Tensor],
        reference_points: Tensor,
        spatial_shapes: SpatialShapes,
        channels_first: bool = False,
    ) -> Tensor:
        """Args: query (N, Q, D) with position added; value (N, S, D), or (N, D, S) with
        ``channels_first``, or with ``channels_first`` a list of one (N, D, h * w) per level
        (projected level by level, no split); reference_points (N, Q, Z, 2) in [0, 1] (image
        coordinates of the pillar anchors). Returns (N, Q, D)."""
        n, nq, _ = query.shape
        nh, nl, npnt = self.num_heads, self.num_levels, self.num_points
        z = reference_points.shape[2]
        if npnt % z:
            raise ValueError(f"num_points {npnt} must be a multiple of the {z} pillar anchors")
        # offsets in pixels -> normalised image coordinates: one multiply by a flat per-channel
        # scale; the anchors are added with the (P / Z, Z, xy) channels as (groups, Z * 2): a
        # 4-D broadcast (the 7-D one over interleaved size-1 axes took OpenVINO 70 ms per base
        # layer; on the same shapes alone, 132 against 85 ms for this form)
        off = self.sampling_offsets(query) * offset_scale(spatial_shapes, nh, npnt, query)
        off = off.view(n, nq, nh * nl * (npnt // z), z * 2)
        loc = (off + reference_points.reshape(n, nq, 1, z * 2)).view(n, nq, nh, nl, npnt, 2)
        # logits channels first, (N, nH, L, P, Q): no transpose (as weight_logits)
        wts = project_channels_first(self.attention_weights, query, tokens=True)
        wts = wts.view(n, nh, nl, npnt, nq)
        v: Tensor | list[Tensor]
        if isinstance(value, list):
            v = [
                project_channels_first(self.value_proj, x).view(n, nh, -1, x.shape[2])
                for x in value
            ]
        elif channels_first:
            v = project_channels_first(self.value_proj, value).view(n, nh, -1, value.shape[2])
        else:
            v = self.value_proj(value).view(n, value.shape[1], nh, -1)
        return ms_deform_attn(
            v,
            spatial_shapes,
            loc,
            wts,
            logits=True,
            channels_first=channels_first,
            weights_channels_first=True,
        )

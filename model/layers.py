"""Layers the task modules share: positional embeddings, DETR's MLP and prediction branches,
mmcv's FFN and ConvModule, multi-head attention with ``nn.MultiheadAttention``'s parameters and
the post-norm transformer layers built on it.

Parameter names are those of the official modules these stand for (``nn.MultiheadAttention``,
``nn.TransformerEncoderLayer`` / ``DecoderLayer``, mmcv's ``FFN`` and ``ConvModule``, mmdet's
``LearnedPositionalEncoding``), so official tensors load unchanged. Attention is written out
with matmul and softmax so that every graph exports to standard ONNX operators, with masks,
never dynamic selection.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.attention_fold import folded_scores, folded_values

#: Subtracted from the attention scores of masked keys (exp underflows to exactly 0 in float32;
#: finite, so that a row with every key masked stays NaN-free).
MASK_NEG = 1e9


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """logit(x) with x clamped to [eps, 1 - eps] (mmdet's ``inverse_sigmoid``)."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


# --- positional embeddings ----------------------------------------------------------------------
def pos2posemb2d(pos: Tensor, num_pos_feats: int = 128, temperature: float = 10000.0) -> Tensor:
    """Sine embedding of normalised 2D points (official ``pos2posemb2d``).

    The official code takes ``sin`` of the even and ``cos`` of the odd frequencies of x and y
    (strided slices, two stacks, a concat); written here as one product and one sine,
    ``sin(pos @ M + phase)`` with phase pi/2 on the odd channels (cos a = sin(a + pi/2)) and
    ``M`` (2, 2F) holding 2 pi / dim_t in y's block and x's: 3 operators in the graph instead of
    13 (the motion graph has 17 of these). Within 2e-6 of the official formula on [0, 1]
    (``tests/model/test_layers.py``).

    Args:
        pos: (..., 2) points in [0, 1] (x, y).
    Returns:
        (..., 2 * num_pos_feats): [embed(y), embed(x)].
    """
    m, phase = _posemb_constants(num_pos_feats, float(temperature))
    return torch.sin(torch.matmul(pos, m.to(pos.device)) + phase.to(pos.device))


@functools.lru_cache(maxsize=8)
def _posemb_constants(f: int, temperature: float) -> tuple[Tensor, Tensor]:
    """``pos2posemb2d``'s (2, 2F) frequencies and (2F,) phases (constants of the graph), made
    outside inference mode so that a training step may save them for backward."""
    with torch.inference_mode(False), torch.no_grad():
        dim_t = torch.arange(f, dtype=torch.float64)
        dim_t = temperature ** (2.0 * torch.div(dim_t, 2, rounding_mode="floor") / f)
        freq = (2.0 * math.pi / dim_t).to(torch.float32)
        m = torch.zeros(2, 2 * f, dtype=torch.float32)
        m[1, :f] = freq  # y first, as the official cat((pos_y, pos_x))
        m[0, f:] = freq
        phase = (torch.arange(2 * f) % 2).to(torch.float32) * (math.pi / 2)
    return m, phase


def sine_positional_encoding(h: int, w: int, num_feats: int, offset: float = -0.5) -> Tensor:
    """mmdet ``SinePositionalEncoding(normalize=True, offset=-0.5)`` of an unpadded H x W map.

    Returns (1, H * W, 2 * num_feats), channels [y | x], row-major over (H, W).
    """
    scale, eps, temperature = 2 * math.pi, 1e-6, 10000
    y = torch.arange(1, h + 1, dtype=torch.float32)[:, None].expand(h, w)
    x = torch.arange(1, w + 1, dtype=torch.float32)[None, :].expand(h, w)
    y = (y + offset) / (h + eps) * scale
    x = (x + offset) / (w + eps) * scale
    dim_t = torch.arange(num_feats, dtype=torch.float32)
    dim_t = temperature ** (2 * (dim_t // 2) / num_feats)
    px, py = x[..., None] / dim_t, y[..., None] / dim_t  # (H, W, F)
    px = torch.stack([px[..., 0::2].sin(), px[..., 1::2].cos()], dim=-1).flatten(2)
    py = torch.stack([py[..., 0::2].sin(), py[..., 1::2].cos()], dim=-1).flatten(2)
    return torch.cat([py, px], dim=-1).reshape(1, h * w, 2 * num_feats)


class LearnedPositionalEncoding(nn.Module):
    """mmdet ``LearnedPositionalEncoding``: ``row_embed`` (H, F), ``col_embed`` (W, F).

    Forward: () -> (1, H * W, 2F), row-major over (H, W), channels [col | row]; (H * W, 2F)
    with ``batch_dim=False``.
    """

    def __init__(self, num_feats: int, row_num_embed: int, col_num_embed: int) -> None:
        super().__init__()
        self.row_embed = nn.Embedding(row_num_embed, num_feats)
        self.col_embed = nn.Embedding(col_num_embed, num_feats)
        nn.init.uniform_(self.row_embed.weight)
        nn.init.uniform_(self.col_embed.weight)

    def forward(self, batch_dim: bool = True) -> Tensor:
        h, w = self.row_embed.num_embeddings, self.col_embed.num_embeddings
        x = self.col_embed.weight[None, :, :].expand(h, w, -1)  # (H, W, F)
        y = self.row_embed.weight[:, None, :].expand(h, w, -1)  # (H, W, F)
        pos = torch.cat([x, y], dim=-1)  # (H, W, 2F)
        return pos.reshape(1, h * w, -1) if batch_dim else pos.reshape(h * w, -1)


# --- MLPs and prediction branches -------------------------------------------------------------
class MLP(nn.Module):
    """DETR's MLP: ``num_layers`` linears (``layers.i``) with ReLU between them."""

    def __init__(self, input_dim: int, hidden_dim: int, output_dim: int, num_layers: int) -> None:
        super().__init__()
        dims_in = [input_dim] + [hidden_dim] * (num_layers - 1)
        dims_out = [hidden_dim] * (num_layers - 1) + [output_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims_in, dims_out, strict=True))

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x


def embedding_mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    """Linear-ReLU-Linear (indices 0 and 2, the official embedding layers)."""
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))


def cls_branch(d: int, out: int) -> nn.Sequential:
    """The official classification branch: (Linear, LayerNorm, ReLU) x 2, Linear(d, out)."""
    return nn.Sequential(
        nn.Linear(d, d),
        nn.LayerNorm(d),
        nn.ReLU(inplace=True),
        nn.Linear(d, d),
        nn.LayerNorm(d),
        nn.ReLU(inplace=True),
        nn.Linear(d, out),
    )


def reg_branch(d: int, out: int) -> nn.Sequential:
    """The official regression branch: (Linear, ReLU) x 2, Linear(d, out)."""
    return nn.Sequential(
        nn.Linear(d, d),
        nn.ReLU(inplace=True),
        nn.Linear(d, d),
        nn.ReLU(inplace=True),
        nn.Linear(d, out),
    )


class FFN(nn.Module):
    """mmcv ``FFN`` with identity residual: x + layers(x), (..., D) -> (..., D).

    Names ``layers.0.0`` (Linear D -> ffn_dim, ReLU, dropout) and ``layers.1`` (Linear back).
    """

    def __init__(self, embed_dims: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(
                nn.Linear(embed_dims, ffn_dim), nn.ReLU(inplace=True), nn.Dropout(dropout)
            ),
            nn.Linear(ffn_dim, embed_dims),
            nn.Dropout(dropout),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class ConvModule(nn.Module):
    """mmcv ``ConvModule``: ``conv``, then BatchNorm ``bn`` with ``norm`` (the conv has a bias
    only without it, mmcv's ``bias='auto'``), then ReLU with ``act``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: int = 0,
        *,
        norm: bool = False,
        act: bool = False,
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            in_channels, out_channels, kernel_size, stride, padding, bias=not norm
        )
        self.bn = nn.BatchNorm2d(out_channels) if norm else None
        self.act = act

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return F.relu(x) if self.act else x


# --- attention --------------------------------------------------------------------------------
class MultiheadAttention(nn.Module):
    """Batch-first multi-head attention with ``nn.MultiheadAttention``'s parameters.

    ``in_proj_weight`` (3D, D), ``in_proj_bias`` (3D,), ``out_proj`` (D, D): the official
    tensors load unchanged. Masks are float "allowed" masks (1 = attend) that broadcast to
    (B, heads, Q, S); a query whose keys are all masked gets a zero attention output (then
    ``out_proj``'s bias), never NaN.
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims {embed_dims} is not divisible by num_heads {num_heads}")
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dims, embed_dims))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dims))
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def in_projections(self, d: int) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...]]:
        """(W_q, W_k, W_v), (b_q, b_k, b_v): slices of the packed projection (plain ONNX Slice,
        not chunk), ``d`` the query's width as traced (the exported graphs slice by it)."""
        w, b = self.in_proj_weight, self.in_proj_bias
        return (w[:d], w[d : 2 * d], w[2 * d :]), (b[:d], b[d : 2 * d], b[2 * d :])

    def forward(
        self,
        query: Tensor,
        key: Tensor,
        value: Tensor,
        key_mask: Tensor | None = None,
        attn_mask: Tensor | None = None,
    ) -> Tensor:
        """Args: query (B, Q, D); key, value (B, S, D); key_mask (B, S) float, 1 = valid;
        attn_mask broadcastable to (B, heads, Q, S), 1 = allowed. Returns (B, Q, D)."""
        b, nq, d = query.shape
        ns = key.shape[1]
        h = self.num_heads
        (wq, wk, wv), (bq, bk, bv) = self.in_projections(d)
        dh = d // h
        q = F.linear(query, wq, bq).view(b, nq, h, dh).transpose(1, 2)  # (B, h, Q, dh)
        q = q * (1.0 / math.sqrt(dh))
        # few queries against many keys (the planner's one query on the BEV: h * Q < D < S):
        # the key and value projections fold into the query and the result
        # (``uniad.model.attention_fold``; short key sets keep the plain form: fewer, larger ops)
        fold = h * nq < d < ns
        if fold:
            scores = folded_scores(q, wk, bk, key.transpose(1, 2))  # (B, h, Q, S)
        else:
            k = F.linear(key, wk, bk).view(b, ns, h, dh).transpose(1, 2)  # (B, h, S, dh)
            scores = torch.matmul(q, k.transpose(-1, -2))  # (B, h, Q, S)
        allowed = None
        if key_mask is not None:
            allowed = key_mask.to(scores.dtype)[:, None, None, :]
        if attn_mask is not None:
            am = attn_mask.to(scores.dtype)
            allowed = am if allowed is None else allowed * am
        if allowed is not None:
            weights = torch.softmax(scores - (1.0 - allowed) * MASK_NEG, dim=-1) * allowed
        else:
            weights = torch.softmax(scores, dim=-1)
        weights = self.dropout(weights)
        if fold:  # masked rows may sum to less than one
            out = folded_values(weights, value.transpose(1, 2), wv, bv, rows_sum_to_one=False)
        else:
            v = F.linear(value, wv, bv).view(b, ns, h, dh).transpose(1, 2)
            out = torch.matmul(weights, v)  # (B, h, Q, dh)
        return self.out_proj(out.transpose(1, 2).reshape(b, nq, d))


class TrackAttention(MultiheadAttention):
    """``MultiheadAttention`` (same parameters and init) as the tracking modules run it: the
    TrackFormer decoder's self-attention, the memory bank and QIM.

    The products are the same; the form is the one their ``track`` and ``track_update`` graphs
    were exported with and the shipped models were trained with: the scale on the (Q, S)
    logits, the key mask as an additive bias (a query whose keys are all masked averages the
    values; the callers discard such rows), no dropout, no folding.
    """

    def __init__(self, embed_dims: int, num_heads: int) -> None:
        super().__init__(embed_dims, num_heads)

    def forward(  # type: ignore[override]
        self, query: Tensor, key: Tensor, value: Tensor, key_mask: Tensor | None = None
    ) -> Tensor:
        """query (B, Lq, D), key / value (B, Lk, D), key_mask (B, Lk) 1 = valid -> (B, Lq, D)."""
        b, lq, d = query.shape
        lk = key.shape[1]
        h, dh = self.num_heads, d // self.num_heads
        (w_q, w_k, w_v), (b_q, b_k, b_v) = self.in_projections(d)
        q = F.linear(query, w_q, b_q).view(b, lq, h, dh).transpose(1, 2)  # (B, h, Lq, dh)
        k = F.linear(key, w_k, b_k).view(b, lk, h, dh).transpose(1, 2)  # (B, h, Lk, dh)
        v = F.linear(value, w_v, b_v).view(b, lk, h, dh).transpose(1, 2)
        logits = torch.matmul(q, k.transpose(-2, -1)) * (1.0 / math.sqrt(dh))  # (B, h, Lq, Lk)
        if key_mask is not None:
            logits = logits + ((1.0 - key_mask) * -MASK_NEG)[:, None, None, :]
        out = torch.matmul(logits.softmax(-1), v)  # (B, h, Lq, dh)
        return self.out_proj(out.transpose(1, 2).reshape(b, lq, d))


# --- transformer layers -----------------------------------------------------------------------
class TransformerEncoderLayer(nn.Module):
    """Post-norm encoder layer, ``nn.TransformerEncoderLayer`` names (ReLU, batch-first)."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, nhead, dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """x (B, S, D) -> (B, S, D)."""
        x = self.norm1(x + self.dropout1(self.self_attn(x, x, x, key_mask=key_mask)))
        ff = self.linear2(self.dropout(F.relu(self.linear1(x))))
        return self.norm2(x + self.dropout2(ff))


class TransformerDecoderLayer(nn.Module):
    """Post-norm decoder layer, ``nn.TransformerDecoderLayer`` names (ReLU, batch-first)."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, nhead, dropout)
        self.multihead_attn = MultiheadAttention(d_model, nhead, dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def self_block(self, x: Tensor) -> Tensor:
        """x (N, S, D) -> norm1(x + self_attn(x))."""
        return self.norm1(x + self.dropout1(self.self_attn(x, x, x)))

    def cross_ffn_block(
        self, x: Tensor, memory: Tensor, memory_mask: Tensor | None = None
    ) -> Tensor:
        """x (B, Q, D), memory (B, S, D), memory_mask (B, S) 1 = valid -> (B, Q, D)."""
        ca = self.multihead_attn(x, memory, memory, key_mask=memory_mask)
        x = self.norm2(x + self.dropout2(ca))
        ff = self.linear2(self.dropout(F.relu(self.linear1(x))))
        return self.norm3(x + self.dropout3(ff))

    def forward(self, x: Tensor, memory: Tensor, memory_mask: Tensor | None = None) -> Tensor:
        """x (B, Q, D), memory (B, S, D) -> (B, Q, D)."""
        return self.cross_ffn_block(self.self_block(x), memory, memory_mask)

"""OccFormer (paper Sec. 3.4): future instance occupancy with agent identity, T_o sequential blocks.

Agent features G = MLP(max over modes of the motion queries Q_ctx, track queries Q_A, their
position embedding). The dense BEV feature is projected and downsampled to 1/``feat_downsample``;
block t downsamples it once more (1/``attn_downsample``), runs pixel self-attention and
pixel-agent cross-attention whose mask comes from this block's coarse occupancy prediction
(mask-guided: a pixel attends only to the agents predicted to occupy it), then upsamples and adds
the skip. Instance occupancy O_t = (per-agent occupancy features) x (decoded dense feature at full
BEV resolution), the paper's matrix product. Parameter names follow the official ``OccHead``
(``occ_head.*``); the shapes equal the official ones in ``base``.

The official ``BevFeatureSlicer`` resamples the 0.512 m BEV bilinearly onto the occupancy grid
(official: 200 x 200 cells of 0.5 m over +-50 m) before the projection; ``occ_grid`` gives that
grid (``build_occ_head``: the official one for official conventions) and ``BEVSlicer`` does the
resampling; without it (project conventions) the occupancy lives on the model's own BEV grid.

Differences from the official code, on purpose: the agent position embedding is the head's own
``boxes_query_embedding_layer`` of the box centres (official: the motion head's layer, detached,
on the same centres; convert by copying that tensor); the agents are fixed slots with a mask
(the official code takes only the vehicle tracks: a slot the mask excludes is left out of the
cross-attention exactly as if it were absent) and invalid slots get logits ``INVALID_LOGIT``;
up-sampling uses explicit output sizes so that odd grids (nano: 25 -> 13 -> 25) work with
fixed shapes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.conventions import BEVGrid
from uniad.model.config import UniADConfig
from uniad.model.layers import (
    FFN,
    MLP,
    ConvModule,
    MultiheadAttention,
    embedding_mlp,
    pos2posemb2d,
)
from uniad.official_planning import official_occ_grid

#: Occupancy logit of invalid agent slots (sigmoid ~ 2e-9).
INVALID_LOGIT = -20.0


def _half(n: int) -> int:
    """Size after one stride-2 3x3 conv with padding 1 (= the padded 2x2 max-pool skip)."""
    return (n + 1) // 2


def _axis_taps(src_min: float, src_res: float, n_src: int, centres: np.ndarray) -> tuple:
    """Linear-interpolation taps along one axis: for every destination cell centre (metres) the
    two source cells around it and their weights; a tap outside the source grid gets weight 0
    (zero padding) and a clamped index. Source cell i has its centre at src_min + (i + 0.5) res.

    Returns (i0, i1) int64 (n,), (w0, w1) float32 (n,).
    """
    p = (np.asarray(centres, dtype=np.float64) - src_min) / src_res - 0.5  # continuous index
    i0 = np.floor(p).astype(np.int64)
    w1 = p - i0
    w0 = 1.0 - w1
    i1 = i0 + 1
    w0 = np.where((i0 >= 0) & (i0 < n_src), w0, 0.0)
    w1 = np.where((i1 >= 0) & (i1 < n_src), w1, 0.0)
    i0, i1 = np.clip(i0, 0, n_src - 1), np.clip(i1, 0, n_src - 1)
    return i0, i1, w0.astype(np.float32), w1.astype(np.float32)


class BEVSlicer(nn.Module):
    """Bilinear resampling of a BEV feature map from grid ``src`` onto the cell centres of grid
    ``dst`` with zero padding outside ``src`` (the official ``BevFeatureSlicer``:
    ``grid_sample(align_corners=True)`` at the centres, which for centred grids is this
    formula). Separable: two gathers and weighted sums (plain ONNX Gather / Mul / Add).
    """

    def __init__(self, src: BEVGrid, dst: BEVGrid) -> None:
        super().__init__()
        self.src, self.dst = src, dst
        xs = dst.x_min + (np.arange(dst.nx) + 0.5) * dst.res_x
        ys = dst.y_min + (np.arange(dst.ny) + 0.5) * dst.res_y
        for axis, (lo, res, n, c) in {
            "x": (src.x_min, src.res_x, src.nx, xs),
            "y": (src.y_min, src.res_y, src.ny, ys),
        }.items():
            i0, i1, w0, w1 = _axis_taps(lo, res, n, c)
            self.register_buffer(f"{axis}_i0", torch.from_numpy(i0), persistent=False)
            self.register_buffer(f"{axis}_i1", torch.from_numpy(i1), persistent=False)
            self.register_buffer(f"{axis}_w0", torch.from_numpy(w0), persistent=False)
            self.register_buffer(f"{axis}_w1", torch.from_numpy(w1), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, src.ny, src.nx) -> (B, C, dst.ny, dst.nx)."""
        x = (
            x.index_select(2, self.y_i0) * self.y_w0[:, None]
            + x.index_select(2, self.y_i1) * self.y_w1[:, None]
        )
        return x.index_select(3, self.x_i0) * self.x_w0 + x.index_select(3, self.x_i1) * self.x_w1


class SimpleConv2d(nn.Module):
    """``num_conv - 1`` ConvModules then a 1x1 conv with bias (official ``bev_light_proj``)."""

    def __init__(self, in_channels: int, conv_channels: int, out_channels: int, num_conv: int):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for _ in range(num_conv - 1):
            layers.append(ConvModule(c, conv_channels, 3, padding=1, norm=True, act=True))
            c = conv_channels
        layers.append(nn.Conv2d(c, out_channels, 1, bias=True))
        self.conv_layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv_layers(x)


class Bottleneck(nn.Module):
    """FIERY's down-sampling bottleneck (official names ``layers.*``, ``projection.*``)."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        mid = in_channels // 2
        self.layers = nn.Sequential()
        self.layers.add_module("conv_down_project", nn.Conv2d(in_channels, mid, 1, bias=False))
        self.layers.add_module("abn_down_project", nn.Sequential(nn.BatchNorm2d(mid), nn.ReLU()))
        self.layers.add_module("conv", nn.Conv2d(mid, mid, 3, stride=2, padding=1, bias=False))
        self.layers.add_module("abn", nn.Sequential(nn.BatchNorm2d(mid), nn.ReLU()))
        self.layers.add_module("conv_up_project", nn.Conv2d(mid, in_channels, 1, bias=False))
        self.layers.add_module(
            "abn_up_project", nn.Sequential(nn.BatchNorm2d(in_channels), nn.ReLU())
        )
        self.projection = nn.Sequential()
        self.projection.add_module("upsample_skip_proj", nn.MaxPool2d(2, 2))
        self.projection.add_module(
            "conv_skip_proj", nn.Conv2d(in_channels, in_channels, 1, bias=False)
        )
        self.projection.add_module("bn_skip_proj", nn.BatchNorm2d(in_channels))

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, h, w) -> (B, C, ceil(h/2), ceil(w/2))."""
        residual = self.layers(x)
        # pad odd sizes so the max-pool skip matches the strided conv (static shapes)
        x = F.pad(x, (0, x.shape[-1] % 2, 0, x.shape[-2] % 2))
        return residual + self.projection(x)


class UpsamplingAdd(nn.Module):
    """Up-sample to the skip's size, 1x1 conv, BN, add the skip (``upsample_layer.1/2``)."""

    def __init__(self, channels: int, size: tuple[int, int]) -> None:
        super().__init__()
        self.upsample_layer = nn.Sequential(
            nn.Upsample(size=size, mode="bilinear", align_corners=False),
            nn.Conv2d(channels, channels, 1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        return self.upsample_layer(x) + skip


class CVTDecoderBlock(nn.Module):
    """Official ``CVT_DecoderBlock``: up-sample x2 (to ``size``), conv3x3-BN-ReLU-conv1x1-BN,
    plus a 1x1 projection of the block input ``skip`` (nearest-resized)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        skip_dim: int,
        size: tuple[int, int],
        with_relu: bool,
    ) -> None:
        super().__init__()
        dim = out_channels // 2
        self.size = size
        self.conv = nn.Sequential(
            nn.Upsample(size=size, mode="bilinear", align_corners=True),
            nn.Conv2d(in_channels, dim, 3, padding=1, bias=False),
            nn.BatchNorm2d(dim),
            nn.ReLU(),
            nn.Conv2d(dim, out_channels, 1, bias=False),
            nn.BatchNorm2d(out_channels),
        )
        self.up = nn.Conv2d(skip_dim, out_channels, 1)
        self.with_relu = with_relu

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        x = self.conv(x) + F.interpolate(self.up(skip), size=self.size, mode="nearest")
        return F.relu(x) if self.with_relu else x


class CVTDecoder(nn.Module):
    """Official ``CVT_Decoder``: up-sampling blocks, each with a skip from the decoder input."""

    def __init__(self, dim: int, sizes: list[tuple[int, int]]) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            *[
                CVTDecoderBlock(dim, dim, dim, s, with_relu=i < len(sizes) - 1)
                for i, s in enumerate(sizes)
            ]
        )

    def forward(self, x: Tensor) -> Tensor:
        """(B, T, C, h, w) -> (B, T, C, H, W)."""
        b, t = x.shape[:2]
        x = x.flatten(0, 1)
        y = x
        for layer in self.layers:
            y = layer(y, x)
        return y.view(b, t, *y.shape[1:])


class OccDecoderLayer(nn.Module):
    """DETR decoder layer ('self_attn', 'norm', 'cross_attn', 'norm', 'ffn', 'norm'), mmcv
    names (``attentions.0/1.attn``, ``norms.0..2``, ``ffns.0``); queries are BEV pixels, keys the
    agents."""

    def __init__(self, embed_dims: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.attentions = nn.ModuleList(
            [_MMCVAttention(embed_dims, num_heads, dropout) for _ in range(2)]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(3))
        self.ffns = nn.ModuleList([FFN(embed_dims, ffn_dim, dropout)])

    def forward(self, pixels: Tensor, agents: Tensor, allowed: Tensor) -> Tensor:
        """pixels (B, P, C), agents (B, Q, C), allowed (B, 1, P, Q) 1 = attend -> (B, P, C)."""
        x = self.norms[0](self.attentions[0](pixels, pixels))
        x = self.norms[1](self.attentions[1](x, agents, attn_mask=allowed))
        return self.norms[2](self.ffns[0](x))


class _MMCVAttention(nn.Module):
    """mmcv ``MultiheadAttention`` wrapper: ``attn`` + dropout + identity."""

    def __init__(self, embed_dims: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.attn = MultiheadAttention(embed_dims, num_heads, dropout)
        self.proj_drop = nn.Dropout(dropout)

    def forward(self, query: Tensor, key: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        return query + self.proj_drop(self.attn(query, key, key, attn_mask=attn_mask))


class _DecoderLayers(nn.Module):
    """Holds ``layers`` so names read ``transformer_decoder.layers.i`` as official."""

    def __init__(self, layers: list[OccDecoderLayer]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)


class OccHead(nn.Module):
    """OccFormer.

    Args:
        embed_dims: D of the queries and the BEV.
        hidden_dim: C, the occupancy feature width (official ``bev_proj_dim``).
        steps: T_o blocks (now and T_o - 1 future steps).
        grid: the BEV grid (H x W of ``bev``; also of the output without ``occ_grid``).
        feat_downsample: dense features at 1/this (power of two).
        attn_downsample: pixel-agent attention at 1/this (= 2 * feat_downsample).
        num_heads, ffn_dim: of the pixel-agent transformer layers.
        mask_threshold: sigmoid threshold of the attention mask.
        bev_proj_layers: convolutions of ``bev_light_proj`` (4 in the official base).
        dropout: of the transformer layers.
        occ_grid: the occupancy grid of the output (the official 0.5 m grid over +-50 m);
            ``bev`` is resampled onto it first (``BEVSlicer``). None: ``grid``.
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        hidden_dim: int,
        steps: int,
        grid: BEVGrid,
        feat_downsample: int,
        attn_downsample: int,
        num_heads: int,
        ffn_dim: int,
        mask_threshold: float = 0.5,
        bev_proj_layers: int = 4,
        dropout: float = 0.1,
        occ_grid: BEVGrid | None = None,
    ) -> None:
        super().__init__()
        if feat_downsample < 1 or feat_downsample & (feat_downsample - 1):
            raise ValueError(f"occ feat_downsample must be a power of two, got {feat_downsample}")
        if attn_downsample != 2 * feat_downsample:
            raise ValueError(
                f"occ attn_downsample ({attn_downsample}) must be 2 x feat_downsample "
                f"({feat_downsample}): each block down-samples its input once"
            )
        d, c = embed_dims, hidden_dim
        self.embed_dims, self.hidden_dim, self.steps = d, c, steps
        self.grid = grid
        self.bev_in_hw = (grid.ny, grid.nx)  # of the input BEV
        self.occ_grid = occ_grid or grid
        self.bev_hw = self.occ_grid.shape  # of the occupancy (output)
        self.slicer = BEVSlicer(grid, occ_grid) if occ_grid not in (None, grid) else None
        self.mask_threshold = mask_threshold
        n_down = int(math.log2(feat_downsample))
        sizes = [self.bev_hw]
        for _ in range(n_down):
            sizes.append((_half(sizes[-1][0]), _half(sizes[-1][1])))
        self.feat_hw = sizes[-1]
        self.attn_hw = (_half(self.feat_hw[0]), _half(self.feat_hw[1]))
        self.register_buffer(
            "pc_min", torch.tensor([grid.x_min, grid.y_min], dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "pc_size",
            torch.tensor([grid.x_max - grid.x_min, grid.y_max - grid.y_min], dtype=torch.float32),
            persistent=False,
        )

        self.boxes_query_embedding_layer = embedding_mlp(d, 2 * d, d)
        self.bev_light_proj = SimpleConv2d(d, d, c, bev_proj_layers)
        self.base_downscale = nn.Sequential(*[Bottleneck(c) for _ in range(n_down)])
        self.transformer_decoder = _DecoderLayers(
            [OccDecoderLayer(c, num_heads, ffn_dim, dropout) for _ in range(steps)]
        )
        self.temporal_mlps = nn.ModuleList(MLP(c, d, c, 2) for _ in range(steps))
        self.downscale_convs = nn.ModuleList(Bottleneck(c) for _ in range(steps))
        self.upsample_adds = nn.ModuleList(UpsamplingAdd(c, self.feat_hw) for _ in range(steps))
        self.dense_decoder = CVTDecoder(c, sizes[:-1][::-1])
        self.mode_fuser = nn.Sequential(nn.Linear(d, c), nn.LayerNorm(c), nn.ReLU())
        self.multi_query_fuser = nn.Sequential(
            nn.Linear(c + 2 * d, 2 * d), nn.LayerNorm(2 * d), nn.ReLU(), nn.Linear(2 * d, c)
        )
        self.query_to_occ_feat = MLP(c, d, c, 3)
        self.temporal_mlp_for_mask = MLP(c, d, c, 3)

    def forward(
        self,
        bev: Tensor,
        agent_queries: Tensor,
        motion_queries: Tensor,
        agent_boxes: Tensor,
        agent_mask: Tensor,
    ) -> dict[str, Tensor]:
        """Instance occupancy of every agent slot.

        Args:
            bev: B, (B, H*W, D).
            agent_queries: Q_A, (B, Na, D).
            motion_queries: Q_ctx of the last MotionFormer layer, (B, Na, K, D) (no ego row).
            agent_boxes: (B, Na, 9) ``BOX_FIELDS``, ego frame.
            agent_mask: (B, Na) 1.0 = valid slot.

        Returns:
            ``occ_logits`` (B, Na, T_o, Ho, Wo) instance occupancy logits at t, t+0.5 .. on
            ``occ_grid`` (invalid slots: ``INVALID_LOGIT``); ``mask_logits`` (B, Na, T_o, Ho,
            Wo) the attention-mask predictions (bilinearly up-sampled), for the auxiliary loss.
        """
        b, na, d = agent_queries.shape
        h, w = self.bev_hw
        valid = agent_mask > 0.5  # (B, Na)

        pos = pos2posemb2d((agent_boxes[..., :2] - self.pc_min) / self.pc_size, d // 2)
        pos = self.boxes_query_embedding_layer(pos)  # (B, Na, D)
        ins = self.mode_fuser(motion_queries).max(dim=2)[0]  # (B, Na, C)
        ins = self.multi_query_fuser(torch.cat([ins, agent_queries, pos], dim=-1))  # (B, Na, C)

        state = bev.transpose(1, 2).reshape(b, d, *self.bev_in_hw)  # (B, D, H, W)
        if self.slicer is not None:
            state = self.slicer(state)  # (B, D, Ho, Wo)
        state = self.base_downscale(self.bev_light_proj(state))  # (B, C, h4, w4)
        last = state
        states, mask_embeds, mask_logits = [], [], []
        ah, aw = self.attn_hw
        # agents that exist; a pixel with no agent predicted on it attends to all valid agents
        valid_f = valid.to(bev.dtype)[:, None, None, :]  # (B, 1, 1, Na)
        for i in range(self.steps):
            cur = self.downscale_convs[i](last)  # (B, C, h8, w8)
            q = self.temporal_mlps[i](ins)  # (B, Na, C)
            emb = self.temporal_mlp_for_mask(q)  # (B, Na, C)
            mask_pred = torch.einsum("bqc,bchw->bqhw", emb, cur)  # (B, Na, h8, w8)
            mask_embeds.append(emb)
            mask_logits.append(
                F.interpolate(mask_pred, size=(h, w), mode="bilinear", align_corners=False)
            )
            hit = (mask_pred.detach().sigmoid() >= self.mask_threshold).to(bev.dtype)
            hit = hit.flatten(2).transpose(1, 2)[:, None] * valid_f  # (B, 1, P, Na)
            none = (hit.sum(-1, keepdim=True) < 0.5).to(bev.dtype)  # (B, 1, P, 1)
            allowed = hit + none * valid_f  # (B, 1, P, Na)
            pixels = cur.flatten(2).transpose(1, 2)  # (B, P, C)
            pixels = self.transformer_decoder.layers[i](pixels, q, allowed)
            cur = pixels.transpose(1, 2).reshape(b, self.hidden_dim, ah, aw)
            last = self.upsample_adds[i](cur, last)  # (B, C, h4, w4)
            states.append(last)

        dense = self.dense_decoder(torch.stack(states, dim=1))  # (B, To, C, H, W)
        occ_feat = self.query_to_occ_feat(torch.stack(mask_embeds, dim=1))  # (B, To, Na, C)
        logits = torch.einsum("btqc,btchw->bqthw", occ_feat, dense)  # (B, Na, To, H, W)
        keep = valid[:, :, None, None, None]
        fill = torch.full_like(logits, INVALID_LOGIT)
        mask_all = torch.stack(mask_logits, dim=2)  # (B, Na, To, H, W)
        return {
            "occ_logits": torch.where(keep, logits, fill),
            "mask_logits": torch.where(keep, mask_all, fill),
        }


def build_occ_head(cfg: UniADConfig) -> OccHead:
    """The OccFormer head of a config; official conventions put its output on the official
    occupancy grid (``uniad.official_planning.official_occ_grid``: +-50 m, the BEV's cell
    count)."""
    o = cfg.occ
    official = cfg.conventions == "official"
    occ_grid = official_occ_grid(cfg.bev.bev_w, cfg.bev.bev_h) if official else None
    return OccHead(
        embed_dims=cfg.embed_dims,
        hidden_dim=o.hidden_dim,
        steps=o.steps,
        grid=cfg.grid(),
        feat_downsample=o.feat_downsample,
        attn_downsample=o.attn_downsample,
        num_heads=o.num_heads,
        ffn_dim=o.ffn_dim,
        mask_threshold=o.mask_threshold,
        occ_grid=occ_grid,
    )

"""BEV encoder (BEVFormer): learnable BEV queries refined by temporal self-attention over the
previous BEV and spatial cross-attention into the six cameras; output ``bev`` = B in the paper.

Differences from the official ``BEVFormerEncoder`` (same tensors, same math otherwise):

* The previous BEV is aligned to the current ego frame by ``grid_sample`` with the rigid
  ``prev2curr`` transform (the official code rotates the previous BEV and shifts the TSA
  reference points by the can-bus translation); both queues therefore use the same reference
  points.
* ``prev_bev_valid`` (1.0 / 0.0 per sample) replaces ``prev_bev is None``: the TSA values are
  ``[v * warped + (1 - v) * q_l, v * q_0 + (1 - v) * q_l]`` with ``q_0`` the encoder's input
  queries and ``q_l`` the layer's input, which is exactly the official value in both cases
  (history: ``[prev_bev, q_0]``; no history: ``[q_l, q_l]``), with one fixed-shape graph.
* Spatial cross-attention computes every BEV query against every camera and weights the
  per-camera results by the visibility mask (the official code gathers the visible queries per
  camera, a data-dependent shape); the averaged result is the same.
* Points are projected with ``ego2img`` (ego frame, not the LiDAR frame), see docs/DESIGN.md.

With ``temporal="official"`` (config ``conventions = "official"``, a converted official
checkpoint) the first two differences go: the previous BEV is rotated about the grid centre
by the ``can_bus`` yaw change (nearest neighbour, as torchvision's ``rotate``) and the TSA
reference points of both queues are shifted (``bev_shift``: ``uniad.official.bev_alignment``);
the official encoder shifts its 2-D reference points in place, so the current queue and a
frame without history sample at the shifted points as well. The spatial cross-attention
computes its offsets and weights from the query alone (the official encoder gives it no
``query_pos``; the temporal self-attention does add ``bev_pos``). ``ego2img`` is then the
official ``lidar2img`` (LiDAR frame).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.backbone import build_backbone
from uniad.model.config import UniADConfig
from uniad.model.deformable_attention import (
    MSDeformableAttention3D,
    MultiScaleDeformableAttention,
    SpatialShapes,
)
from uniad.model.fpn import build_neck
from uniad.model.layers import FFN, LearnedPositionalEncoding

NUM_CAMS = 6
EPS = 1e-5


class SpatialCrossAttention(nn.Module):
    """BEVFormer ``SpatialCrossAttention``: each BEV query attends to the cameras that see its
    pillar; results are averaged over those cameras, then projected (``output_proj``).
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        num_points: int,
        max_queries: int = 0,
    ) -> None:
        super().__init__()
        self.max_queries = int(max_queries)
        self.deformable_attention = MSDeformableAttention3D(
            embed_dims=embed_dims, num_heads=num_heads, num_levels=num_levels, num_points=num_points
        )
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(
        self,
        query: Tensor,
        value: list[Tensor],
        query_pos: Tensor | None,
        reference_points_cam: Tensor,
        bev_mask: Tensor,
        spatial_shapes: SpatialShapes,
    ) -> Tensor:
        """Args:
            query: (B, Q, D) BEV queries (Q = H * W).
            value: per level (B * 6, D, h * w) camera features (camera-minor), channels first.
            query_pos: (B, Q, D) added to the query for the offsets and weights, or None (the
                official encoder passes none to its spatial cross-attention).
            reference_points_cam: (B, 6, Q, Z, 2) pillar anchors in [0, 1] image coordinates.
            bev_mask: (B, 6, Q, Z) float, 1 where the anchor projects inside the camera.

        Returns:
            (B, Q, D) = query + output_proj(mean over visible cameras).

        With ``max_queries`` (K < Q) only K queries per camera are computed: the ones the
        camera sees, first (BEVFormer's ``max_len`` rebatch, with a static K for export); the
        results are scattered back. The same as computing all Q as long as no camera sees more
        than K queries, which is checked here in eager mode (``ValueError``) and by the runtime
        for every calibration (``bad_calibration``).
        """
        b, nq, d = query.shape
        ncam = reference_points_cam.shape[1]
        visible = (bev_mask.sum(-1) > 0).to(query.dtype)  # (B, 6, Q)
        count = visible.sum(1).clamp(min=1.0)[..., None]  # (B, Q, 1)
        k = self.max_queries
        qp = query if query_pos is None else query + query_pos
        if 0 < k < nq:
            return query + self.output_proj(
                self._rebatched(qp, value, reference_points_cam, visible,
                                spatial_shapes, k) / count
            )  # fmt: skip
        q = qp[:, None].expand(b, ncam, nq, d).reshape(b * ncam, nq, d)
        ref = reference_points_cam.reshape(b * ncam, nq, *reference_points_cam.shape[3:])
        out = self.deformable_attention(q, value, ref, spatial_shapes, channels_first=True).view(
            b, ncam, nq, d
        )
        slots = (out * visible[..., None]).sum(1)  # (B, Q, D)
        return query + self.output_proj(slots / count)

    def _rebatched(
        self,
        qp: Tensor,
        value: list[Tensor],
        reference_points_cam: Tensor,
        visible: Tensor,
        spatial_shapes: SpatialShapes,
        k: int,
    ) -> Tensor:
        """Sum over the cameras of the attention of the <= K queries each camera sees.

        qp (B, Q, D) query + pos; reference_points_cam (B, 6, Q, Z, 2); visible (B, 6, Q) ->
        (B, Q, D).
        """
        b, nq, d = qp.shape
        ncam, z = reference_points_cam.shape[1], reference_points_cam.shape[3]
        if visible.device.type != "meta" and not (
            torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()
        ):
            most = int(visible.sum(-1).max())
            if most > k:
                raise ValueError(
                    f"a camera sees {most} BEV queries, more than bev.sca_max_queries = {k}; "
                    "raise sca_max_queries in the config (0 computes every query)"
                )
        # Index arithmetic in int32, never in float: under OpenVINO's bf16 inference precision
        # every float tensor of the graph may be bfloat16 (8 significant bits), where a float
        # ranking key tied neighbouring queries and a float cumsum stopped counting exactly at
        # 256, so queries were gathered and scattered to the wrong cells (the trained nano's
        # tracks moved a median 6 m, docs/RUNTIME.md). Integers keep their precision there.
        vis = visible.to(torch.int32)  # (B, 6, Q) 0 / 1
        # visible queries first, in index order (distinct keys < 2**31: no ties for TopK)
        order = torch.arange(nq, 0, -1, dtype=torch.int32, device=qp.device)  # Q .. 1
        idx = (vis * (nq + 1) + order).topk(k, dim=-1).indices  # (B, 6, K)
        # row gathers (ONNX Gather on axis 0, a copy per row) rather than GatherElements
        b_off = (torch.arange(b, device=qp.device) * nq).view(b, 1, 1)
        q = qp.reshape(b * nq, d)[(idx + b_off).reshape(-1)].view(b * ncam, k, d)
        cam_off = (torch.arange(b * ncam, device=qp.device) * nq).view(b, ncam, 1)
        rc = reference_points_cam.reshape(b * ncam * nq, z, 2)
        ref = rc[(idx + cam_off).reshape(-1)].view(b * ncam, k, z, 2)
        out = self.deformable_attention(q, value, ref, spatial_shapes, channels_first=True).view(
            b, ncam, k, d
        )
        # back to the queries without a scatter: query q is row rank(q) = (visible cumsum - 1)
        # of its camera's list when the camera sees it, else a zero row (index K)
        rank = vis.cumsum(-1, dtype=torch.int32) - 1
        pos = torch.where(vis > 0, rank, torch.full_like(rank, k)).long()  # (B, 6, Q)
        padded = torch.cat([out, out.new_zeros(b, ncam, 1, d)], dim=2)  # (B, 6, K + 1, D)
        p_off = (torch.arange(b * ncam, device=qp.device) * (k + 1)).view(b, ncam, 1)
        back = padded.reshape(b * ncam * (k + 1), d)[(pos + p_off).reshape(-1)]
        return back.view(b, ncam, nq, d).sum(1)


class BEVFormerLayer(nn.Module):
    """One encoder layer: temporal self-attn, norm, spatial cross-attn, norm, FFN, norm.

    ``attentions.0`` is the temporal self-attention (2 queues, 1 level), ``attentions.1`` the
    spatial cross-attention, ``norms.0..2``, ``ffns.0`` as the official layer.
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        num_heads: int,
        num_levels: int,
        tsa_points: int,
        sca_points: int,
        ffn_dim: int,
        sca_max_queries: int = 0,
        sca_without_pos: bool = False,
    ) -> None:
        super().__init__()
        self.sca_without_pos = sca_without_pos
        self.attentions = nn.ModuleList(
            [
                MultiScaleDeformableAttention(
                    embed_dims=embed_dims,
                    num_heads=num_heads,
                    num_levels=1,
                    num_points=tsa_points,
                    num_queues=2,
                ),
                SpatialCrossAttention(
                    embed_dims=embed_dims,
                    num_heads=num_heads,
                    num_levels=num_levels,
                    num_points=sca_points,
                    max_queries=sca_max_queries,
                ),
            ]
        )
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dims) for _ in range(3))
        self.ffns = nn.ModuleList([FFN(embed_dims=embed_dims, ffn_dim=ffn_dim)])

    def forward(
        self,
        query: Tensor,
        tsa_value: Tensor,
        bev_pos: Tensor,
        ref_2d: Tensor,
        bev_hw: tuple[int, int],
        feats: list[Tensor],
        reference_points_cam: Tensor,
        bev_mask: Tensor,
        spatial_shapes: SpatialShapes,
    ) -> Tensor:
        """query (B, HW, D), tsa_value (B * 2, HW, D) -> (B, HW, D)."""
        x = self.attentions[0](query, tsa_value, ref_2d, [bev_hw], query_pos=bev_pos)
        x = self.norms[0](x)
        sca_pos = None if self.sca_without_pos else bev_pos
        x = self.attentions[1](x, feats, sca_pos, reference_points_cam, bev_mask, spatial_shapes)
        x = self.norms[1](x)
        return self.norms[2](self.ffns[0](x))


class BEVEncoder(nn.Module):
    """BEVFormer encoder producing the BEV feature B.

    Args:
        embed_dims: D.
        bev_h, bev_w: grid rows (y) and columns (x).
        x_range, y_range, z_range: (min, max) metres of the grid in the ego frame.
        image_size_hw: model input image size (pixels of ``ego2img``).
        num_levels: image feature levels (FPN outputs).
        num_layers, num_heads, num_points_in_pillar, sca_points, tsa_points, ffn_dim: as
            ``uniad.model.config.BEVConfig``.
        can_bus_dim: length of the can-bus vector.
        num_cams: cameras (6).
    """

    def __init__(
        self,
        *,
        embed_dims: int,
        bev_h: int,
        bev_w: int,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        z_range: tuple[float, float],
        image_size_hw: tuple[int, int],
        num_levels: int,
        num_layers: int,
        num_heads: int,
        num_points_in_pillar: int,
        sca_points: int,
        tsa_points: int,
        ffn_dim: int,
        can_bus_dim: int = 18,
        num_cams: int = NUM_CAMS,
        sca_max_queries: int = 0,
        temporal: str = "warp",
    ) -> None:
        super().__init__()
        if temporal not in ("warp", "official"):
            raise ValueError(f"temporal must be 'warp' or 'official', got {temporal!r}")
        self.temporal = temporal
        if sca_points % num_points_in_pillar:
            raise ValueError(
                f"sca_points {sca_points} must be a multiple of num_points_in_pillar "
                f"{num_points_in_pillar} (each pillar anchor gets sca_points / Z points)"
            )
        self.embed_dims, self.bev_h, self.bev_w = embed_dims, bev_h, bev_w
        self.x_range, self.y_range, self.z_range = tuple(x_range), tuple(y_range), tuple(z_range)
        self.image_size_hw = tuple(image_size_hw)
        self.num_levels, self.num_cams = num_levels, num_cams
        self.bev_embedding = nn.Embedding(bev_h * bev_w, embed_dims)
        self.positional_encoding = LearnedPositionalEncoding(
            num_feats=embed_dims // 2, row_num_embed=bev_h, col_num_embed=bev_w
        )
        self.level_embeds = nn.Parameter(torch.empty(num_levels, embed_dims))
        self.cams_embeds = nn.Parameter(torch.empty(num_cams, embed_dims))
        nn.init.normal_(self.level_embeds)
        nn.init.normal_(self.cams_embeds)
        self.can_bus_mlp = nn.Sequential(
            nn.Linear(can_bus_dim, embed_dims // 2),
            nn.ReLU(inplace=True),
            nn.Linear(embed_dims // 2, embed_dims),
            nn.ReLU(inplace=True),
        )
        self.can_bus_mlp.add_module("norm", nn.LayerNorm(embed_dims))
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList(
            BEVFormerLayer(
                embed_dims=embed_dims,
                num_heads=num_heads,
                num_levels=num_levels,
                tsa_points=tsa_points,
                sca_points=sca_points,
                ffn_dim=ffn_dim,
                sca_max_queries=sca_max_queries,
                sca_without_pos=temporal == "official",
            )
            for _ in range(num_layers)
        )
        self.register_buffer("ref_2d", self._ref_2d(), persistent=False)  # (1, HW, 1, 2)
        self.register_buffer("ref_3d", self._ref_3d(num_points_in_pillar), persistent=False)

    def _ref_2d(self) -> Tensor:
        ys = (torch.arange(self.bev_h, dtype=torch.float32) + 0.5) / self.bev_h
        xs = (torch.arange(self.bev_w, dtype=torch.float32) + 0.5) / self.bev_w
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        return torch.stack([gx, gy], -1).reshape(1, -1, 1, 2)

    def _ref_3d(self, z_anchors: int) -> Tensor:
        """Pillar anchors in metres, ego frame: (Z, HW, 4) homogeneous."""
        uv = self._ref_2d()[0, :, 0]  # (HW, 2)
        x = uv[:, 0] * (self.x_range[1] - self.x_range[0]) + self.x_range[0]
        y = uv[:, 1] * (self.y_range[1] - self.y_range[0]) + self.y_range[0]
        # as BEVFormer: Z anchors evenly from z_min + 0.5 m to z_max - 0.5 m
        # (linspace(0.5, Zr - 0.5, Z) / Zr with Zr the height of the range, in metres)
        zr = self.z_range[1] - self.z_range[0]
        zs = torch.linspace(0.5, zr - 0.5, z_anchors) + self.z_range[0]
        hw = uv.shape[0]
        pts = torch.stack(
            [
                x[None].expand(z_anchors, hw),
                y[None].expand(z_anchors, hw),
                zs[:, None].expand(z_anchors, hw),
                torch.ones(z_anchors, hw),
            ],
            -1,
        )
        return pts

    def project(self, ego2img: Tensor) -> tuple[Tensor, Tensor]:
        """Pillar anchors into every camera.

        Args:
            ego2img: (B, 6, 4, 4) ego -> pixels of the model input size.

        Returns:
            reference_points_cam (B, 6, HW, Z, 2) in [0, 1] image coordinates (x / Wi, y / Hi)
            and bev_mask (B, 6, HW, Z) float: 1 where depth > eps and the point is inside.
        """
        hi, wi = self.image_size_hw
        z, hw, _ = self.ref_3d.shape
        # pixels -> [0, 1] image coordinates folded into the projection (rows u / Wi, v / Hi)
        scale = torch.tensor(
            [1.0 / wi, 1.0 / hi, 1.0, 1.0], dtype=ego2img.dtype, device=ego2img.device
        )
        e2i = ego2img * scale[:, None]
        # (Z * HW, 4) @ (B, 6, 4, 4)^T -> (B, 6, Z, HW, 4): one matmul, not Z * HW tiny ones
        cam = (self.ref_3d.reshape(1, 1, z * hw, 4) @ e2i.transpose(-1, -2)).view(
            *ego2img.shape[:2], z, hw, 4
        )
        depth = cam[..., 2:3]
        xy = cam[..., 0:2] / depth.clamp(min=EPS)
        mask = (
            (depth[..., 0] > EPS)
            & (xy[..., 0] > 0.0)
            & (xy[..., 0] < 1.0)
            & (xy[..., 1] > 0.0)
            & (xy[..., 1] < 1.0)
        )
        return xy.permute(0, 1, 3, 2, 4), mask.permute(0, 1, 3, 2).to(cam.dtype)

    def warp_prev_bev(self, prev_bev: Tensor, prev2curr: Tensor) -> Tensor:
        """Resample the previous BEV on the current grid.

        Args:
            prev_bev: (B, HW, D) in the previous ego frame.
            prev2curr: (B, 4, 4) rigid transform previous ego -> current ego.

        Returns:
            (B, HW, D): for each current cell centre, the previous BEV bilinearly sampled where
            that point was in the previous frame (zeros outside the previous grid).
        """
        b, hw, d = prev_bev.shape
        rot, trans = prev2curr[:, :3, :3], prev2curr[:, :3, 3:]
        # inverse of a rigid transform (no matrix inverse op needed in ONNX): R^T (p - t)
        pts = self.ref_3d[0, :, :3].T[None]  # (1, 3, HW) current cell centres (z unused)
        prev_pts = rot.transpose(1, 2) @ (pts - trans)  # (B, 3, HW)
        gx = (prev_pts[:, 0] - self.x_range[0]) / (self.x_range[1] - self.x_range[0]) * 2 - 1
        gy = (prev_pts[:, 1] - self.y_range[0]) / (self.y_range[1] - self.y_range[0]) * 2 - 1
        grid = torch.stack([gx, gy], -1).view(b, self.bev_h, self.bev_w, 2)
        img = prev_bev.transpose(1, 2).reshape(b, d, self.bev_h, self.bev_w)
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return out.flatten(2).transpose(1, 2)

    def rotate_prev_bev(self, prev_bev: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        """The official alignment of the previous BEV: rotate it about the grid centre by the
        angle a with ``cos`` = cos(-a), ``sin`` = sin(-a) (B,) (a counter-clockwise in grid
        coordinates), nearest neighbour, zeros outside, as
        ``torchvision.transforms.functional.rotate(img, a, center=(W/2, H/2))``: the same
        float32 sampling grid when cos and sin are the float64 values rounded to float32
        (``uniad.official.bev_alignment``).

        (B, HW, D) -> (B, HW, D).
        """
        b, hw, d = prev_bev.shape
        h, w = self.bev_h, self.bev_w
        cos, sin = cos.to(prev_bev.dtype), sin.to(prev_bev.dtype)
        # output pixel centres relative to the image centre, as torchvision's affine grid
        xs = torch.arange(w, dtype=prev_bev.dtype, device=prev_bev.device) - (w * 0.5 - 0.5)
        ys = torch.arange(h, dtype=prev_bev.dtype, device=prev_bev.device) - (h * 0.5 - 0.5)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        gx, gy = gx[None], gy[None]
        c, s_ = cos.view(b, 1, 1), sin.view(b, 1, 1)
        sx = gx * (c / (0.5 * w)) + gy * (s_ / (0.5 * w))
        sy = gx * (-s_ / (0.5 * h)) + gy * (c / (0.5 * h))
        grid = torch.stack([sx, sy], -1)  # (B, H, W, 2)
        img = prev_bev.transpose(1, 2).reshape(b, d, h, w)
        out = F.grid_sample(img, grid, mode="nearest", padding_mode="zeros", align_corners=False)
        return out.flatten(2).transpose(1, 2)

    def flatten_feats(self, feats: list[Tensor]) -> tuple[list[Tensor], SpatialShapes]:
        """[(B, 6, D, h, w)] -> one value per level, (B * 6, D, h * w), channels first as the
        maps come, with camera and level embeddings (the spatial cross-attention projects them
        channels first, ``deformable_attention.project_channels_first``, level by level: no
        concatenation here and no split in every layer, which OpenVINO runs as reference-code
        nodes: its Concat + VariadicSplit time in the base BEV encoder went 0.61 -> 0.40 s)."""
        flat, shapes = [], []
        for lvl, f in enumerate(feats):
            b, n, d, h, w = f.shape
            x = f.flatten(3)  # (B, 6, D, hw)
            x = x + (self.cams_embeds[:n] + self.level_embeds[lvl])[None, :, :, None]
            flat.append(x.reshape(b * n, d, h * w))
            shapes.append((h, w))
        return flat, shapes

    def forward(
        self,
        feats: list[Tensor],
        ego2img: Tensor,
        prev_bev: Tensor,
        prev_bev_valid: Tensor,
        prev2curr: Tensor | None,
        can_bus: Tensor,
        bev_shift: Tensor | None = None,
    ) -> Tensor:
        """Compute the BEV feature B.

        Args:
            feats: ``num_levels`` maps (B, 6, D, h, w), cameras in ``CAMERAS`` order.
            ego2img: (B, 6, 4, 4).
            prev_bev: (B, HW, D) previous frame's BEV (anything finite when invalid).
            prev_bev_valid: (B,) 1.0 if ``prev_bev`` is real, 0.0 on a first frame.
            prev2curr: (B, 4, 4) previous ego frame -> current ego frame.
            can_bus: (B, 18) ``uniad.ego_motion.can_bus_vector`` (official: the model
                ``can_bus`` of ``uniad.official``; its last value is the yaw change in degrees).
            bev_shift: (B, 4) official only: ``uniad.official.bev_alignment`` (the TSA
                reference-point shift x, y, then cos and sin of the previous BEV's rotation).

        Returns:
            bev: (B, HW, D), row-major over (H, W).
        """
        if len(feats) != self.num_levels:
            raise ValueError(
                f"BEVEncoder expects {self.num_levels} feature levels, got {len(feats)}"
            )
        b = ego2img.shape[0]
        hw = self.bev_h * self.bev_w
        q0 = self.bev_embedding.weight[None].expand(b, hw, -1)
        q0 = q0 + self.can_bus_mlp(can_bus)[:, None, :]  # (B, HW, D)
        bev_pos = self.positional_encoding().expand(b, -1, -1)
        ref_2d = self.ref_2d.expand(b, -1, -1, -1)
        value, shapes = self.flatten_feats(feats)
        ref_cam, bev_mask = self.project(ego2img)
        v = prev_bev_valid.to(q0.dtype).view(b, 1, 1)
        if self.temporal == "official":
            if bev_shift is None:
                raise ValueError("the official BEV encoder needs bev_shift (B, 4)")
            warped = self.rotate_prev_bev(prev_bev, bev_shift[:, 2], bev_shift[:, 3])
            ref_2d = ref_2d + bev_shift[:, :2].to(ref_2d.dtype)[:, None, None, :]
        else:
            if prev2curr is None:
                raise ValueError("the BEV encoder needs prev2curr (B, 4, 4)")
            warped = self.warp_prev_bev(prev_bev, prev2curr)
        x = q0
        for layer in self.encoder.layers:
            prev = v * warped + (1 - v) * x
            curr = v * q0 + (1 - v) * x
            tsa_value = torch.stack([prev, curr], 1).reshape(b * 2, hw, -1)  # queue-major
            x = layer(
                x,
                tsa_value,
                bev_pos,
                ref_2d,
                (self.bev_h, self.bev_w),
                value,
                ref_cam,
                bev_mask,
                shapes,
            )
        return x


class ImageEncoder(nn.Module):
    """Backbone + FPN over the six cameras.

    Forward: images (B, 6, 3, Hi, Wi) normalised RGB -> list of ``num_outs`` maps
    (B, 6, D, h, w).
    """

    def __init__(self, *, backbone: nn.Module, neck: nn.Module) -> None:
        super().__init__()
        self.backbone = backbone
        self.neck = neck

    def forward(self, images: Tensor) -> list[Tensor]:
        b, n = images.shape[:2]
        feats = self.neck(self.backbone(images.flatten(0, 1)))
        return [f.view(b, n, *f.shape[1:]) for f in feats]


def build_image_encoder(cfg: UniADConfig) -> ImageEncoder:
    """Backbone + neck of a config (``img_backbone`` / ``img_neck`` in the official model)."""
    backbone = build_backbone(cfg)
    return ImageEncoder(backbone=backbone, neck=build_neck(cfg, backbone.out_channels))


def build_bev_encoder(cfg: UniADConfig) -> BEVEncoder:
    """The BEV encoder of a config (``cfg.bev``, ``cfg.neck.num_outs`` levels)."""
    c, g = cfg.bev, cfg.grid()
    return BEVEncoder(
        embed_dims=cfg.embed_dims,
        bev_h=c.bev_h,
        bev_w=c.bev_w,
        x_range=(g.x_min, g.x_max),
        y_range=(g.y_min, g.y_max),
        z_range=tuple(c.z_range),
        image_size_hw=tuple(cfg.image_size_hw),
        num_levels=cfg.neck.num_outs,
        num_layers=c.encoder_layers,
        num_heads=c.num_heads,
        num_points_in_pillar=c.num_points_in_pillar,
        sca_points=c.sca_points,
        tsa_points=c.tsa_points,
        ffn_dim=c.ffn_dim,
        can_bus_dim=c.can_bus_dim,
        sca_max_queries=c.sca_max_queries,
        temporal="official" if cfg.conventions == "official" else "warp",
    )

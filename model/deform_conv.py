"""Modulated deformable convolution (DCNv2) from standard operators only.

``ModulatedDeformConv2d`` computes what mmcv's ``ModulatedDeformConv2dPack`` computes (the 3x3
convolutions of the official UniAD ResNet-101 stages 3-4) with operators every ONNX runtime has:
a plain convolution for the offsets and the mask, ``GridSample`` (bilinear, zero padding,
``align_corners=False``) for the sampling, a multiplication by the mask and one ``MatMul`` with
the weight. Parameter names follow mmcv (``weight``, ``bias``, ``conv_offset.weight``,
``conv_offset.bias``), so an official ``...conv2.*`` tensor maps 1:1.

The formula, for output pixel p0 = (y0, x0) * stride - padding and kernel tap k = (i, j) (taps
row-major, pk = (i, j) * dilation), with deformable group g holding channels
[g * C / dg, (g + 1) * C / dg):

* ``conv_offset(x)`` gives ``3 * dg * K`` channels (K = kh * kw): the first ``2 * dg * K`` are
  the offsets, interleaved ``(dy, dx)`` per tap within each group; the last ``dg * K`` go through
  a sigmoid and are the mask m.
* v_k(p0) = bilinear(x_c, p0 + pk + offset_k(p0)) * m_k(p0): zero outside the image; a sample
  counts only when -1 < p < size and each of its four corners only when it lies inside (the
  corner weights that reach outside are dropped, the others are not renormalised).
* out[o, p0] = sum_{c, k} weight[o, c, k] * v_k(p0)[c] + bias[o].

``GridSample`` with ``align_corners=False`` reads the normalised coordinate g at the pixel
coordinate p = ((g + 1) * size - 1) / 2, so a pixel coordinate p is passed as
g = (2 p + 1) / size - 1. Zero padding drops exactly the corners outside the image, which is the
rule above (at p <= -1 or p >= size every corner is outside or has weight zero).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Sampling implementations of ``modulated_deform_conv2d``.
IMPLS = ("auto", "grid_sample", "gather")


def _pair(v: int | tuple[int, int]) -> tuple[int, int]:
    return (v, v) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _check(x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, groups: int, dg: int) -> None:
    c = int(x.shape[1])
    cout, cin_g, kh, kw = (int(v) for v in weight.shape)
    k = kh * kw
    if cin_g * groups != c or c % dg or cout % groups:
        raise ValueError(
            f"modulated_deform_conv2d: input has {c} channels but weight {tuple(weight.shape)} "
            f"with groups={groups} expects {cin_g * groups}, and the channels must divide by "
            f"deform_groups={dg}"
        )
    if int(offset.shape[1]) != 2 * dg * k or int(mask.shape[1]) != dg * k:
        raise ValueError(
            f"offset {tuple(offset.shape)} / mask {tuple(mask.shape)} must have "
            f"{2 * dg * k} / {dg * k} channels for a {kh}x{kw} kernel and deform_groups={dg}"
        )


def _regular_grid(
    ho: int,
    wo: int,
    kh: int,
    kw: int,
    stride: tuple[int, int],
    padding: tuple[int, int],
    dilation: tuple[int, int],
    like: Tensor,
) -> tuple[Tensor, Tensor]:
    """Pixel rows (K, Ho, 1) and columns (K, 1, Wo) of the regular convolution's taps."""
    # numpy, so that a trace records them as constants
    ho, wo, kh, kw = int(ho), int(wo), int(kh), int(kw)
    tap = np.arange(kh * kw)
    ti, tj = (tap // kw) * dilation[0], (tap % kw) * dilation[1]  # row-major taps
    ys = np.arange(ho) * stride[0] - padding[0]
    xs = np.arange(wo) * stride[1] - padding[1]
    by = (ti[:, None, None] + ys[None, :, None]).astype(np.float64)
    bx = (tj[:, None, None] + xs[None, None, :]).astype(np.float64)
    return (
        torch.from_numpy(by).to(device=like.device, dtype=like.dtype),
        torch.from_numpy(bx).to(device=like.device, dtype=like.dtype),
    )


def _sample_grid_sample(x: Tensor, py: Tensor, px: Tensor, mask: Tensor, dg: int) -> Tensor:
    """(N dg, K, Ho, Wo) pixel coordinates -> masked samples (N, C, K, Ho Wo) via grid_sample."""
    n, c, h, w = (int(v) for v in x.shape)
    ndg, k, ho, wo = (int(v) for v in py.shape)
    grid = torch.stack(((2 * px + 1) / w - 1, (2 * py + 1) / h - 1), dim=-1)
    cols = F.grid_sample(
        x.reshape(ndg, c // dg, h, w),
        grid.reshape(ndg, k * ho, wo, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    )  # (N dg, C / dg, K Ho, Wo)
    cols = cols * mask.reshape(ndg, 1, k * ho, wo)
    return cols.reshape(n, c, k, ho * wo)


def _sample_gather(x: Tensor, py: Tensor, px: Tensor, mask: Tensor, dg: int) -> Tensor:
    """(N dg, K, Ho, Wo) pixel coordinates -> masked samples (N, Ho Wo, K, C) by row gathers.

    The four corners of every sample are gathered as rows of the channels-last input and
    summed with their bilinear weights x mask x inside (one batched 1 x 4 matmul per sample).
    """
    n, c, h, w = (int(v) for v in x.shape)
    ndg, k, ho, wo = (int(v) for v in py.shape)
    cg = c // dg

    # order (N, Ho, Wo, K, dg); coordinates beyond one pixel outside are moved to exactly
    # two pixels outside (all corners outside either way), which keeps the int cast finite
    def order(t: Tensor) -> Tensor:
        return t.reshape(n, dg, k, ho, wo).permute(0, 3, 4, 2, 1)

    py = order(py).clamp(-2.0, float(h + 1))
    px = order(px).clamp(-2.0, float(w + 1))
    m = order(mask.reshape(ndg, k, ho, wo))
    y0, x0 = torch.floor(py), torch.floor(px)
    ly, lx = py - y0, px - x0
    cy = torch.stack((y0, y0, y0 + 1, y0 + 1), dim=-1)  # (N, Ho, Wo, K, dg, 4)
    cx = torch.stack((x0, x0 + 1, x0, x0 + 1), dim=-1)
    wy = torch.stack((1 - ly, 1 - ly, ly, ly), dim=-1)
    wx = torch.stack((1 - lx, lx, 1 - lx, lx), dim=-1)
    inside = (cy >= 0) & (cy <= h - 1) & (cx >= 0) & (cx <= w - 1)
    a = wy * wx * m[..., None] * inside.to(x.dtype)
    # row of (N, H, W, dg) for each corner, clamped inside (its weight is 0 when outside)
    cyi = cy.clamp(0, h - 1).to(torch.int64)
    cxi = cx.clamp(0, w - 1).to(torch.int64)
    nb = torch.arange(n, device=x.device).reshape(n, 1, 1, 1, 1, 1) * (h * w)
    gi = torch.arange(dg, device=x.device).reshape(1, 1, 1, 1, dg, 1)
    rows = ((nb + cyi * w + cxi) * dg + gi).reshape(-1)
    table = x.permute(0, 2, 3, 1).reshape(n * h * w * dg, cg)
    corners = torch.index_select(table, 0, rows).reshape(-1, 4, cg)
    cols = torch.matmul(a.reshape(-1, 1, 4), corners)  # (N Ho Wo K dg, 1, C / dg)
    return cols.reshape(n, ho * wo, k, c)


def _onnx_gather_graph(
    g: Any,
    x: Any,
    offset: Any,
    mask: Any,
    weight: Any,
    shapes: tuple[int, ...],
    conv: tuple[int, ...],
) -> Any:
    """The ONNX nodes of ``_sample_gather`` + the weight ``MatMul`` (groups 1), standard ops.

    ``shapes`` = (N, C, H, W, Ho, Wo, Cout, kh, kw); ``conv`` = (sh, sw, ph, pw, dh, dw, dg).
    """
    n, c, h, w, ho, wo, cout, kh, kw = shapes
    sh, sw, ph, pw, dh, dw, dg = conv
    k, cg = kh * kw, c // dg
    # float constants in the input's type (ONNX TensorProto numbers for the Cast)
    ftype, onnx_ftype = {
        "Float": (torch.float32, 1),
        "Double": (torch.float64, 11),
        "Half": (torch.float16, 10),
        "BFloat16": (torch.bfloat16, 16),
    }[x.type().scalarType()]

    def const(v: Any, dtype: torch.dtype | None = None) -> Any:
        return g.op("Constant", value_t=torch.as_tensor(v, dtype=dtype or ftype))

    def shape(*dims: int) -> Any:
        return const(list(dims), torch.int64)

    by, bx = _regular_grid(ho, wo, kh, kw, (sh, sw), (ph, pw), (dh, dw), torch.empty(0))
    off = g.op("Reshape", offset, shape(n * dg, k, 2, ho, wo))
    py = g.op("Add", g.op("Gather", off, const(0, torch.int64), axis_i=2), const(by))
    px = g.op("Add", g.op("Gather", off, const(1, torch.int64), axis_i=2), const(bx))

    def order(t: Any) -> Any:  # (N dg, K, Ho, Wo) -> (N, Ho, Wo, K, dg, 1)
        t = g.op("Transpose", g.op("Reshape", t, shape(n, dg, k, ho, wo)), perm_i=[0, 3, 4, 2, 1])
        return g.op("Unsqueeze", t, const([5], torch.int64))

    py = g.op("Clip", order(py), const(-2.0), const(float(h + 1)))
    px = g.op("Clip", order(px), const(-2.0), const(float(w + 1)))
    m = order(mask)
    y0, x0 = g.op("Floor", py), g.op("Floor", px)
    ly, lx = g.op("Sub", py, y0), g.op("Sub", px, x0)
    # corners (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1) on a last axis of 4
    cy = g.op("Add", y0, const([0.0, 0.0, 1.0, 1.0]))
    cx = g.op("Add", x0, const([0.0, 1.0, 0.0, 1.0]))
    wy = g.op("Add", const([1.0, 1.0, 0.0, 0.0]), g.op("Mul", ly, const([-1.0, -1.0, 1.0, 1.0])))
    wx = g.op("Add", const([1.0, 0.0, 1.0, 0.0]), g.op("Mul", lx, const([-1.0, 1.0, -1.0, 1.0])))
    inside = g.op(
        "And",
        g.op(
            "And", g.op("GreaterOrEqual", cy, const(0.0)), g.op("LessOrEqual", cy, const(h - 1.0))
        ),
        g.op(
            "And", g.op("GreaterOrEqual", cx, const(0.0)), g.op("LessOrEqual", cx, const(w - 1.0))
        ),
    )
    a = g.op("Mul", g.op("Mul", wy, wx), g.op("Mul", m, g.op("Cast", inside, to_i=onnx_ftype)))
    cyi = g.op("Cast", g.op("Clip", cy, const(0.0), const(h - 1.0)), to_i=7)
    cxi = g.op("Cast", g.op("Clip", cx, const(0.0), const(w - 1.0)), to_i=7)
    nb = (torch.arange(n) * (h * w)).reshape(n, 1, 1, 1, 1, 1)
    gi = torch.arange(dg).reshape(1, 1, 1, 1, dg, 1)
    pix = g.op("Add", g.op("Mul", cyi, const(w, torch.int64)), cxi)
    rows = g.op("Add", g.op("Mul", g.op("Add", pix, const(nb, torch.int64)), const(dg, torch.int64)),
                const(gi, torch.int64))  # fmt: skip
    table = g.op("Reshape", g.op("Transpose", x, perm_i=[0, 2, 3, 1]), shape(n * h * w * dg, cg))
    samples = n * ho * wo * k * dg
    corners = g.op("Gather", table, g.op("Reshape", rows, shape(samples * 4)), axis_i=0)
    corners = g.op("Reshape", corners, shape(samples, 4, cg))
    cols = g.op("MatMul", g.op("Reshape", a, shape(samples, 1, 4)), corners)
    cols = g.op("Reshape", cols, shape(n, ho * wo, k * c))
    wt = g.op("Transpose", g.op("Reshape", weight, shape(cout, c, k)), perm_i=[2, 1, 0])
    out = g.op("MatMul", cols, g.op("Reshape", wt, shape(k * c, cout)))  # (N, Ho Wo, Cout)
    return g.op("Reshape", g.op("Transpose", out, perm_i=[0, 2, 1]), shape(n, cout, ho, wo))


#: Gathered corners (bytes) above which the exported graph samples one image at a time.
_CHUNK_BYTES = 1 << 27


class _ExportDCN(torch.autograd.Function):
    """DCNv2 as one node while exporting: the forward computes with ``GridSample`` (no large
    intermediates for the tracer to hold), ``symbolic`` writes the row-gather graph."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, *conv: int
    ) -> Tensor:
        sh, sw, ph, pw, dh, dw, dg = conv
        return modulated_deform_conv2d(
            x, offset, mask, weight, stride=(sh, sw), padding=(ph, pw), dilation=(dh, dw),
            deform_groups=dg, impl="grid_sample",
        )  # fmt: skip

    @staticmethod
    def symbolic(g: Any, x: Any, offset: Any, mask: Any, weight: Any, *conv: int) -> Any:
        def dims(v: Any) -> list[int]:
            return list(v.type().sizes())

        n, c, h, w = dims(x)
        cout, _, kh, kw = dims(weight)
        ho, wo = dims(offset)[-2:]
        corner_bytes = n * ho * wo * kh * kw * 4 * c * 4
        if n == 1 or corner_bytes <= _CHUNK_BYTES:
            shapes = (n, c, h, w, ho, wo, cout, kh, kw)
            return _onnx_gather_graph(g, x, offset, mask, weight, shapes, tuple(conv))
        # one image at a time: onnxruntime frees each image's gathered corners before the
        # next one (peak memory / N, same arithmetic)
        one = (1, c, h, w, ho, wo, cout, kh, kw)
        split = g.op("Constant", value_t=torch.ones(n, dtype=torch.int64))
        parts = [
            g.op("Split", t, split, axis_i=0, outputs=n) for t in (x, offset, mask)
        ]  # fmt: skip
        outs = [
            _onnx_gather_graph(g, parts[0][i], parts[1][i], parts[2][i], weight, one, tuple(conv))
            for i in range(n)
        ]
        return g.op("Concat", *outs, axis_i=0)


def modulated_deform_conv2d(
    x: Tensor,
    offset: Tensor,
    mask: Tensor,
    weight: Tensor,
    bias: Tensor | None = None,
    *,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
    groups: int = 1,
    deform_groups: int = 1,
    impl: str = "auto",
) -> Tensor:
    """DCNv2 with given offsets and mask (the formula in the module docstring).

    Args:
        x: (N, C, H, W) input.
        offset: (N, 2 * deform_groups * K, Ho, Wo), (dy, dx) interleaved per tap, taps row-major.
        mask: (N, deform_groups * K, Ho, Wo), already through the sigmoid.
        weight: (Cout, C / groups, kh, kw); bias: (Cout,) or None.
        impl: "grid_sample" (``GridSample``, the faster one in PyTorch), "gather" (row
            ``Gather`` of the channels-last input + a batched 1 x 4 ``MatMul`` per sample, the
            faster one in onnxruntime), or "auto": "gather" while exporting to ONNX,
            "grid_sample" otherwise. Both compute the same formula (float rounding apart).
            While the legacy ONNX exporter runs, "gather" (groups 1) is one
            ``torch.autograd.Function`` whose forward computes with ``GridSample`` and whose
            ``symbolic`` writes the gather nodes, so the tracer does not hold the gathered
            corners (4 x C x K x Ho x Wo values per convolution).

    Returns:
        (N, Cout, Ho, Wo) with Ho = (H + 2 ph - dh (kh - 1) - 1) // sh + 1 (Wo likewise).
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    _check(x, offset, mask, weight, groups, deform_groups)
    # the legacy (TorchScript) ONNX exporter; the dynamo one traces the GridSample path
    exporting = torch.onnx.is_in_onnx_export() and torch.jit.is_tracing()
    if impl == "auto":
        impl = "gather" if exporting else "grid_sample"
    if exporting and impl == "gather" and groups == 1:
        conv = (*_pair(stride), *_pair(padding), *_pair(dilation), deform_groups)
        out = _ExportDCN.apply(x, offset, mask, weight, *conv)
        return out if bias is None else out + bias.view(1, -1, 1, 1)
    # Python ints (a trace records shape arithmetic otherwise)
    n, c = (int(v) for v in x.shape[:2])
    cout, cin_g, kh, kw = (int(v) for v in weight.shape)
    k, dg = kh * kw, deform_groups
    ho, wo = (int(v) for v in offset.shape[-2:])
    base_y, base_x = _regular_grid(
        ho, wo, kh, kw, _pair(stride), _pair(padding), _pair(dilation), x
    )
    off = offset.reshape(n * dg, k, 2, ho, wo)
    py, px = base_y + off[:, :, 0], base_x + off[:, :, 1]  # (N dg, K, Ho, Wo) pixels
    if impl == "grid_sample":
        cols = _sample_grid_sample(x, py, px, mask, dg)  # (N, C, K, Ho Wo)
        # (N, G, C / G * K, Ho Wo) @ weight (G, Cout / G, C / G * K) -> (N, Cout, Ho, Wo)
        cols = cols.reshape(n, groups, cin_g * k, ho * wo)
        out = torch.matmul(weight.reshape(groups, cout // groups, cin_g * k), cols)
    else:
        cols = _sample_gather(x, py, px, mask, dg)  # (N, Ho Wo, K, C)
        # (N, G, Ho Wo, K * C / G) @ weight (G, K * C / G, Cout / G) -> (N, Cout, Ho, Wo)
        if groups == 1:
            cols = cols.reshape(n, 1, ho * wo, k * c)
        else:
            cols = cols.reshape(n, ho * wo, k, groups, cin_g).permute(0, 3, 1, 2, 4)
            cols = cols.reshape(n, groups, ho * wo, k * cin_g)
        wt = weight.reshape(groups, cout // groups, cin_g, k).permute(0, 3, 2, 1)
        out = torch.matmul(cols, wt.reshape(groups, k * cin_g, cout // groups))
        out = out.transpose(2, 3)
    out = out.reshape(n, cout, ho, wo)
    if bias is not None:
        out = out + bias.view(1, -1, 1, 1)
    return out


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 with its offset / mask convolution (mmcv ``ModulatedDeformConv2dPack``).

    Args:
        in_channels, out_channels, kernel_size, stride, padding, dilation, groups: as
            ``nn.Conv2d``.
        deform_groups: channel groups with their own offsets and mask (official UniAD: 1).
        bias: a bias on the output (official UniAD: False).
        impl: the sampling implementation, see ``modulated_deform_conv2d`` (default "auto").

    ``conv_offset`` is a ``kernel_size`` convolution with the same stride / padding / dilation
    and ``3 * deform_groups * kh * kw`` outputs (offsets then mask logits), zero-initialised
    as mmcv does, so a fresh module samples the regular grid with mask 0.5.

    Forward: (N, in_channels, H, W) -> (N, out_channels, Ho, Wo) as ``nn.Conv2d``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int] = 3,
        *,
        stride: int | tuple[int, int] = 1,
        padding: int | tuple[int, int] = 1,
        dilation: int | tuple[int, int] = 1,
        groups: int = 1,
        deform_groups: int = 1,
        bias: bool = False,
        impl: str = "auto",
    ) -> None:
        super().__init__()
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        self.impl = impl
        if in_channels % groups or out_channels % groups or in_channels % deform_groups:
            raise ValueError(
                f"in_channels {in_channels} / out_channels {out_channels} must divide by "
                f"groups {groups}, and in_channels by deform_groups {deform_groups}"
            )
        kh, kw = _pair(kernel_size)
        self.stride, self.padding, self.dilation = _pair(stride), _pair(padding), _pair(dilation)
        self.groups, self.deform_groups = groups, deform_groups
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, kh, kw))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.conv_offset = nn.Conv2d(
            in_channels,
            3 * deform_groups * kh * kw,
            (kh, kw),
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            bias=True,
        )
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: Tensor) -> Tensor:
        om = self.conv_offset(x)
        n_off = 2 * self.deform_groups * self.weight.shape[2] * self.weight.shape[3]
        offset, mask = om[:, :n_off], om[:, n_off:].sigmoid()
        return modulated_deform_conv2d(
            x,
            offset,
            mask,
            self.weight,
            self.bias,
            stride=self.stride,
            padding=self.padding,
            dilation=self.dilation,
            groups=self.groups,
            deform_groups=self.deform_groups,
            impl=self.impl,
        )

    def extra_repr(self) -> str:
        o, i, kh, kw = self.weight.shape
        return (
            f"{i * self.groups}, {o}, kernel_size=({kh}, {kw}), stride={self.stride}, "
            f"padding={self.padding}, dilation={self.dilation}, groups={self.groups}, "
            f"deform_groups={self.deform_groups}, bias={self.bias is not None}"
        )

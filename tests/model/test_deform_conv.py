"""DCNv2 (``uniad.model.deform_conv``) against its formula written out, plain conv2d, and ONNX."""

import io
import itertools

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from uniad.export.exporter import non_standard_ops
from uniad.model.deform_conv import ModulatedDeformConv2d, modulated_deform_conv2d

pytestmark = pytest.mark.usefixtures("one_torch_thread")

IMPLS = ("grid_sample", "gather")


def reference_dcn(x, offset, mask, weight, bias, stride, padding, dilation, groups, dg):
    """DCNv2 one output value at a time, straight from the definition (numpy, float64).

    out[n, o, y, x] = bias[o] + sum over the input channels c of o's group and the taps
    (i, j) of weight[o, c, i, j] * mask * bilinear(x[n, c], p), with
    p = (y * sh - ph + i * dh + dy, x * sw - pw + j * dw + dx), (dy, dx) and the mask taken
    from the channels of c's deformable group; a sample counts only when -1 < p < size, each
    of its four corners only when inside the image.
    """
    n_, c_, h, w = x.shape
    cout, cin_g, kh, kw = weight.shape
    _, _, ho, wo = offset.shape
    k = kh * kw
    out = np.zeros((n_, cout, ho, wo))

    def pixel(n, c, yy, xx):
        return x[n, c, yy, xx] if 0 <= yy < h and 0 <= xx < w else 0.0

    def bilinear(n, c, py, px):
        if not (-1 < py < h and -1 < px < w):
            return 0.0
        y0, x0 = int(np.floor(py)), int(np.floor(px))
        ly, lx = py - y0, px - x0
        return (
            (1 - ly) * (1 - lx) * pixel(n, c, y0, x0)
            + (1 - ly) * lx * pixel(n, c, y0, x0 + 1)
            + ly * (1 - lx) * pixel(n, c, y0 + 1, x0)
            + ly * lx * pixel(n, c, y0 + 1, x0 + 1)
        )

    for n, o, yo, xo in itertools.product(range(n_), range(cout), range(ho), range(wo)):
        g = o // (cout // groups)
        acc = 0.0 if bias is None else bias[o]
        for ci in range(cin_g):
            c = g * cin_g + ci
            d = c // (c_ // dg)  # deformable group of channel c
            for i, j in itertools.product(range(kh), range(kw)):
                t = i * kw + j
                dy = offset[n, d * 2 * k + 2 * t, yo, xo]
                dx = offset[n, d * 2 * k + 2 * t + 1, yo, xo]
                m = mask[n, d * k + t, yo, xo]
                py = yo * stride - padding + i * dilation + dy
                px = xo * stride - padding + j * dilation + dx
                acc += weight[o, ci, i, j] * m * bilinear(n, c, py, px)
        out[n, o, yo, xo] = acc
    return out


def random_case(seed, c=4, h=6, w=7, cout=6, stride=1, padding=1, dilation=1, groups=1, dg=1):
    rng = np.random.default_rng(seed)
    ho = (h + 2 * padding - dilation * 2 - 1) // stride + 1
    wo = (w + 2 * padding - dilation * 2 - 1) // stride + 1
    x = rng.normal(size=(2, c, h, w))
    # offsets up to +-4 px: many samples land partly or wholly outside the image
    offset = rng.uniform(-4, 4, size=(2, 2 * dg * 9, ho, wo))
    offset[0, 0, 0, 0] = -1.0  # exactly on the -1 boundary (does not count)
    offset[0, 1, 0, 0] = 1e6  # far outside
    offset[1, 2, -1, -1] = float(h)  # exactly `size` beyond the tap
    offset[1, 3, 0, 1] = 0.5  # half a pixel: two corners
    mask = rng.uniform(0, 1, size=(2, dg * 9, ho, wo))
    weight = rng.normal(size=(cout, c // groups, 3, 3))
    bias = rng.normal(size=cout)
    return x, offset, mask, weight, bias


CASES = [
    dict(),
    dict(stride=2),
    dict(padding=2, dilation=2),
    dict(dg=2),
    dict(groups=2, dg=2, stride=2, padding=0),
]


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("case", CASES, ids=lambda c: ",".join(f"{k}{v}" for k, v in c.items()))
def test_matches_the_formula_with_offsets_inside_and_outside_the_image(impl, case):
    x, offset, mask, weight, bias = random_case(0, **case)
    kw = dict(
        stride=case.get("stride", 1),
        padding=case.get("padding", 1),
        dilation=case.get("dilation", 1),
        groups=case.get("groups", 1),
    )
    dg = case.get("dg", 1)
    want = reference_dcn(x, offset, mask, weight, bias, **kw, dg=dg)
    t = [torch.from_numpy(a) for a in (x, offset, mask, weight, bias)]
    got = modulated_deform_conv2d(*t, **kw, deform_groups=dg, impl=impl)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9, rtol=0)


@pytest.mark.parametrize("impl", IMPLS)
def test_zero_offsets_and_unit_mask_are_a_plain_convolution(impl):
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.normal(size=(2, 5, 9, 11)))
    weight = torch.from_numpy(rng.normal(size=(3, 5, 3, 3)))
    for stride, padding, dilation in ((1, 1, 1), (2, 1, 1), (1, 2, 2)):
        want = F.conv2d(x, weight, stride=stride, padding=padding, dilation=dilation)
        ho, wo = want.shape[-2:]
        got = modulated_deform_conv2d(
            x,
            torch.zeros(2, 18, ho, wo, dtype=x.dtype),
            torch.ones(2, 9, ho, wo, dtype=x.dtype),
            weight,
            stride=stride,
            padding=padding,
            dilation=dilation,
            impl=impl,
        )
        np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-12, rtol=0)


@pytest.mark.parametrize("impl", IMPLS)
def test_module_takes_offsets_then_sigmoid_mask_from_conv_offset(impl):
    """mmcv's layout: conv_offset's first 18 channels are the offsets, the last 9 the mask."""
    torch.manual_seed(0)
    m = ModulatedDeformConv2d(4, 6, 3, padding=1, impl=impl).double()
    with torch.no_grad():
        m.conv_offset.weight.normal_(0, 0.5)
        m.conv_offset.bias.normal_(0, 1.0)
    x = torch.randn(2, 4, 6, 7, dtype=torch.float64)
    with torch.no_grad():
        om = m.conv_offset(x).numpy()
        got = m(x).numpy()
    want = reference_dcn(
        x.numpy(), om[:, :18], 1 / (1 + np.exp(-om[:, 18:])), m.weight.detach().numpy(), None,
        stride=1, padding=1, dilation=1, groups=1, dg=1,
    )  # fmt: skip
    np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)


def test_fresh_module_is_half_a_plain_convolution_and_names_match_mmcv():
    m = ModulatedDeformConv2d(4, 6, 3, padding=1)
    assert sorted(m.state_dict()) == ["conv_offset.bias", "conv_offset.weight", "weight"]
    assert tuple(m.conv_offset.weight.shape) == (27, 4, 3, 3)
    x = torch.randn(1, 4, 5, 5)
    with torch.no_grad():
        want = 0.5 * F.conv2d(x, m.weight, padding=1)  # zero offsets, mask sigmoid(0)
        torch.testing.assert_close(m(x), want, atol=1e-5, rtol=0)


def test_bad_shapes_and_impl_raise_with_the_expected_values():
    x = torch.randn(1, 4, 5, 5)
    w = torch.randn(6, 4, 3, 3)
    with pytest.raises(ValueError, match="expects 8"):
        modulated_deform_conv2d(x, torch.zeros(1, 18, 5, 5), torch.ones(1, 9, 5, 5), w, groups=2)
    with pytest.raises(ValueError, match="must have 18 / 9 channels"):
        modulated_deform_conv2d(x, torch.zeros(1, 9, 5, 5), torch.ones(1, 9, 5, 5), w)
    with pytest.raises(ValueError, match="impl"):
        ModulatedDeformConv2d(4, 6, impl="cuda")


@pytest.mark.parametrize("impl", ("auto", "grid_sample"))
def test_onnx_export_runs_in_onnxruntime_with_standard_ops(impl):
    torch.manual_seed(0)
    m = torch.nn.Sequential(
        ModulatedDeformConv2d(8, 8, 3, padding=1, impl=impl),
        torch.nn.ReLU(),
        ModulatedDeformConv2d(8, 4, 3, stride=2, padding=1, impl=impl),
    ).eval()
    with torch.no_grad():
        for dcn in (m[0], m[2]):
            dcn.conv_offset.weight.normal_(0, 0.3)  # offsets of a few pixels, some outside
            dcn.conv_offset.bias.normal_(0, 0.5)
            dcn.weight.normal_(0, 0.5)
    x = torch.randn(2, 8, 10, 12)
    buf = io.BytesIO()
    torch.onnx.export(m, (x,), buf, opset_version=17, dynamo=False, input_names=["x"])
    model = onnx.load_from_string(buf.getvalue())
    assert non_standard_ops(model) == []
    ops = {n.op_type for n in model.graph.node}
    # "auto" exports the row-gather formulation, "grid_sample" the GridSample one
    assert ("GridSample" in ops) == (impl == "grid_sample")
    assert impl == "grid_sample" or "Gather" in ops
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {"x": x.numpy()})
    with torch.no_grad():
        want = m(x).numpy()
    assert np.abs(want).max() > 0.1
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max(), rtol=0)


def test_onnx_export_one_image_at_a_time_above_the_chunk_size(monkeypatch):
    import uniad.model.deform_conv as dc

    monkeypatch.setattr(dc, "_CHUNK_BYTES", 0)  # every batch of more than one image is split
    torch.manual_seed(1)
    m = ModulatedDeformConv2d(8, 6, 3, padding=1).eval()
    with torch.no_grad():
        m.conv_offset.weight.normal_(0, 0.3)
        m.weight.normal_(0, 0.5)
    x = torch.randn(3, 8, 9, 11)
    buf = io.BytesIO()
    torch.onnx.export(m, (x,), buf, opset_version=17, dynamo=False, input_names=["x"])
    model = onnx.load_from_string(buf.getvalue())
    ops = [n.op_type for n in model.graph.node]
    assert "Split" in ops and ops.count("MatMul") == 2 * 3  # corners + weight, per image
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {"x": x.numpy()})
    with torch.no_grad():
        want = m(x).numpy()
    np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max(), rtol=0)

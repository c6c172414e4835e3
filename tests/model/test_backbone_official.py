"""The official backbone options: caffe stride placement, DCNv2 stages, the official FPN's extra
level, the conv_offset names, and ONNX export of a DCN ResNet."""

import io

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from uniad.export.exporter import non_standard_ops
from uniad.model.backbone import Bottleneck, ResNet, build_backbone
from uniad.model.checkpoint import (
    convert_official_state_dict,
    coverage_report,
    official_name,
    read_official_tsv,
)
from uniad.model.config import base, nano, official
from uniad.model.deform_conv import ModulatedDeformConv2d
from uniad.model.fpn import FPN, build_neck
from uniad.model.uniad import build_uniad

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _eval_bn_random(net: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Random BatchNorm statistics and affine terms (eval mode), so BNs are not identities."""
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.1)
    return net.eval()


@pytest.mark.parametrize(("style", "s1", "s2"), [("pytorch", 1, 2), ("caffe", 2, 1)])
def test_bottleneck_stride_placement(style, s1, s2):
    down = torch.nn.Sequential(torch.nn.Conv2d(16, 32, 1, 2, bias=False), torch.nn.BatchNorm2d(32))
    blk = _eval_bn_random(Bottleneck(inplanes=16, planes=8, stride=2, downsample=down, style=style))
    assert blk.conv1.stride == (s1, s1) and blk.conv2.stride == (s2, s2)
    x = torch.randn(2, 16, 9, 11)
    # the block written out: stride s1 on the 1x1, s2 on the 3x3
    o = F.relu(blk.bn1(F.conv2d(x, blk.conv1.weight, stride=s1)))
    o = F.relu(blk.bn2(F.conv2d(o, blk.conv2.weight, stride=s2, padding=1)))
    want = F.relu(blk.bn3(F.conv2d(o, blk.conv3.weight)) + down(x))
    with torch.no_grad():
        got = blk(x)
    assert tuple(got.shape) == (2, 32, 5, 6)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_caffe_and_pytorch_styles_differ_only_in_where_the_stride_sits():
    torch.manual_seed(0)
    a = _eval_bn_random(ResNet(depth=50, base_width=8, out_stages=(2, 3, 4), style="pytorch"))
    b = _eval_bn_random(ResNet(depth=50, base_width=8, out_stages=(2, 3, 4), style="caffe"))
    b.load_state_dict(a.state_dict())  # same tensors, same shapes
    strided = [n for n, m in b.named_modules() if getattr(m, "stride", None) == (2, 2)]
    assert "layer2.0.conv1" in strided and "layer2.0.conv2" not in strided
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        oa, ob = a(x), b(x)
    assert [o.shape for o in oa] == [o.shape for o in ob]
    assert not torch.allclose(oa[-1], ob[-1])
    with pytest.raises(ValueError, match="style"):
        ResNet(depth=50, style="tf")


def test_dcn_stages_put_dcnv2_on_every_bottleneck_3x3_of_those_stages():
    net = ResNet(depth=101, base_width=8, out_stages=(2, 3, 4), style="caffe", dcn_stages=(3, 4))
    dcn = [n for n, m in net.named_modules() if isinstance(m, ModulatedDeformConv2d)]
    assert len(dcn) == 23 + 3
    assert all(n.startswith(("layer3.", "layer4.")) and n.endswith(".conv2") for n in dcn)
    assert not any(isinstance(m, ModulatedDeformConv2d) for m in net.layer2.modules())
    with pytest.raises(ValueError, match="bottleneck"):
        ResNet(depth=18, dcn_stages=(3,))
    with pytest.raises(ValueError, match="dcn_stages"):
        ResNet(depth=50, dcn_stages=(5,))


def test_factories_read_style_and_dcn_stages_from_the_config():
    cfg = official((64, 96))
    cfg.backbone.base_width = 8
    bb = build_backbone(cfg)
    assert bb.style == "caffe" and bb.dcn_stages == (3, 4)
    assert isinstance(bb.layer3[0].conv2, ModulatedDeformConv2d)
    assert bb.layer2[0].conv1.stride == (2, 2)
    nb = build_backbone(nano())
    assert nb.style == "pytorch" and nb.dcn_stages == ()
    assert not any(isinstance(m, ModulatedDeformConv2d) for m in nb.modules())


def test_official_backbone_has_exactly_the_official_img_backbone_tensors():
    with torch.device("meta"):
        bb = build_backbone(official())
    ours = {f"img_backbone.{k}": tuple(v.shape) for k, v in bb.state_dict().items()}
    want = {k: v for k, v in read_official_tsv().items() if k.startswith("img_backbone.")}
    assert ours == want
    assert sum(".conv_offset." in k for k in ours) == 52


def test_official_coverage_maps_every_backbone_tensor_and_base_still_explains_the_offsets():
    with torch.device("meta"):
        off_model = build_uniad(official())
        base_model = build_uniad(base())
    rep = coverage_report(off_model)
    bb = rep["modules"]["img_backbone"]
    assert bb["mapped"] == bb["total"] == 676 and bb["unmapped"] == []
    assert rep["unexplained_unmapped"] == 0
    rep_b = coverage_report(base_model)
    unm = rep_b["modules"]["img_backbone"]["unmapped"]
    assert len(unm) == 52 and all(".conv2.conv_offset." in u["key"] for u in unm)
    assert all("official config" in u["reason"] for u in unm)


def test_convert_official_state_dict_maps_the_conv_offset_tensors():
    shapes = read_official_tsv()
    g = torch.Generator().manual_seed(0)
    sd = {}
    for k, s in shapes.items():
        if ".conv_offset." in k or k.endswith("layer4.2.conv2.weight"):
            sd[k] = torch.randn(s, generator=g)
        else:  # every other tensor is only checked for its shape
            sd[k] = torch.empty(s, device="meta")
    out = convert_official_state_dict(sd, cfg=official())
    keys = [k for k in out if ".conv_offset." in k]
    assert len(keys) == 52
    for k in keys:
        name = official_name(k)
        assert name == k.replace("image_encoder.backbone.", "img_backbone.")
        assert torch.equal(out[k], sd[name])
    assert torch.equal(
        out["image_encoder.backbone.layer4.2.conv2.weight"],
        sd["img_backbone.layer4.2.conv2.weight"],
    )
    base_keys = convert_official_state_dict(sd, cfg=base())
    assert not any(".conv_offset." in k for k in base_keys)


def test_official_fpn_feeds_the_first_extra_conv_without_relu():
    torch.manual_seed(0)
    feats = [torch.randn(1, 16, 16, 20), torch.randn(1, 32, 8, 10), torch.randn(1, 64, 4, 5)]
    fpn = FPN(in_channels=[16, 32, 64], out_channels=8, num_outs=5, relu_before_first_extra=False)
    with torch.no_grad():
        outs = fpn(feats)
        # mmdet FPN, add_extra_convs="on_output", relu_before_extra_convs=True
        torch.testing.assert_close(outs[3], fpn.fpn_convs[3](outs[2]))
        torch.testing.assert_close(outs[4], fpn.fpn_convs[4](outs[3].relu()))
        assert (outs[2] < 0).any()  # the ReLU would have changed level 3
        proj = FPN(in_channels=[16, 32, 64], out_channels=8, num_outs=5)
        proj.load_state_dict(fpn.state_dict())
        torch.testing.assert_close(proj(feats)[3], fpn.fpn_convs[3](outs[2].relu()))
    assert not build_neck(official(), [512, 1024, 2048]).relu_before_first_extra
    assert build_neck(base(), [512, 1024, 2048]).relu_before_first_extra


def test_dcn_caffe_resnet_exports_to_onnx_and_matches_torch():
    torch.manual_seed(0)
    net = ResNet(depth=50, base_width=8, out_stages=(2, 3, 4), style="caffe", dcn_stages=(3, 4))
    net = _eval_bn_random(net)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, ModulatedDeformConv2d):
                m.conv_offset.weight.normal_(0, 0.05)
                m.conv_offset.bias.normal_(0, 0.5)
    x = torch.randn(2, 3, 64, 96)
    buf = io.BytesIO()
    torch.onnx.export(net, (x,), buf, opset_version=17, dynamo=False, input_names=["x"])
    assert non_standard_ops(onnx.load_from_string(buf.getvalue())) == []
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"x": x.numpy()})
    with torch.no_grad():
        want = [o.numpy() for o in net(x)]
    for g_, w_ in zip(got, want, strict=True):
        np.testing.assert_allclose(g_, w_, atol=1e-4 * np.abs(w_).max(), rtol=0)

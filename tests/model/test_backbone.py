"""ResNet stage shapes and freezing, FPN levels, and the official img_backbone / img_neck names."""

import io
import pathlib

import numpy as np
import onnxruntime as ort
import pytest
import torch

from uniad.model.backbone import ResNet, build_backbone
from uniad.model.config import base, nano
from uniad.model.fpn import FPN, build_neck

TSV = pathlib.Path(__file__).resolve().parents[2] / "model/reference/uniad_base_e2e_state_dict.tsv"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def official_shapes(prefixes: tuple[str, ...]) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` of the official checkpoint tensors under ``prefixes``."""
    out = {}
    for line in TSV.read_text().splitlines():
        name, shape = line.split("\t")
        if name.startswith(prefixes):
            inner = shape.strip("[]").strip()
            out[name] = tuple(int(x) for x in inner.split(",")) if inner else ()
    return out


@pytest.mark.parametrize(
    ("depth", "expansion"),
    [(18, 1), (50, 4), (101, 4)],
)
def test_stage_shapes(depth, expansion):
    net = ResNet(depth=depth, base_width=8, out_stages=(1, 2, 3, 4)).eval()
    with torch.no_grad():
        outs = net(torch.randn(1, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [
        (1, 8 * expansion * 2**i, 64 // 2 ** (i + 2), 96 // 2 ** (i + 2)) for i in range(4)
    ]
    assert net.out_channels == [8 * expansion * 2**i for i in range(4)]
    assert net.out_strides == [4, 8, 16, 32]


def test_out_stages_selects_maps_and_rejects_bad_values():
    net = ResNet(depth=18, base_width=8, out_stages=(3,))
    assert [o.shape[1] for o in net(torch.randn(1, 3, 32, 32))] == [32]
    with pytest.raises(ValueError, match="out_stages"):
        ResNet(depth=18, out_stages=(5,))
    with pytest.raises(ValueError, match="depth"):
        ResNet(depth=42)


def test_frozen_stages_and_norm_eval():
    net = ResNet(depth=18, base_width=8, frozen_stages=1, norm_eval=True)
    net.train()
    assert not any(p.requires_grad for p in net.conv1.parameters())
    assert not any(p.requires_grad for p in net.layer1.parameters())
    assert all(p.requires_grad for p in net.layer2.parameters())
    assert all(not m.training for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    free = ResNet(depth=18, base_width=8, frozen_stages=-1, norm_eval=False).train()
    assert all(p.requires_grad for p in free.parameters())
    assert all(m.training for m in free.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_fpn_levels_with_extra_output_conv():
    fpn = FPN(in_channels=[16, 32, 64], out_channels=8, num_outs=4)
    feats = [torch.randn(1, 16, 16, 20), torch.randn(1, 32, 8, 10), torch.randn(1, 64, 4, 5)]
    outs = fpn(feats)
    assert [tuple(o.shape) for o in outs] == [
        (1, 8, 16, 20),
        (1, 8, 8, 10),
        (1, 8, 4, 5),
        (1, 8, 2, 3),
    ]
    # top-down: the coarsest input influences the finest output
    feats2 = [feats[0], feats[1], feats[2] + 1]
    assert not torch.allclose(fpn(feats2)[0], outs[0])
    with pytest.raises(ValueError, match="num_outs"):
        FPN(in_channels=[16, 32], out_channels=8, num_outs=0)


def test_fpn_with_fewer_outputs_than_inputs_keeps_the_finest_with_top_down_context():
    fpn = FPN(in_channels=[16, 32], out_channels=8, num_outs=1)
    assert len(fpn.lateral_convs) == 2 and len(fpn.fpn_convs) == 1  # no unused 3x3 conv
    feats = [torch.randn(1, 16, 8, 14), torch.randn(1, 32, 4, 7)]
    (out,) = fpn(feats)
    assert tuple(out.shape) == (1, 8, 8, 14)
    assert not torch.allclose(fpn([feats[0], feats[1] + 1])[0], out)


def test_nano_image_stack_shapes():
    cfg = nano()
    bb = build_backbone(cfg)
    neck = build_neck(cfg, bb.out_channels)
    outs = neck(bb(torch.randn(2, 3, *cfg.image_size_hw)))
    # one stride-8 level from C3 + C4 (num_outs 1 below the 2 inputs)
    assert bb.out_strides == [8, 16] and len(neck.fpn_convs) == 1
    assert [tuple(o.shape) for o in outs] == [(2, cfg.neck.out_channels, 16, 28)]


def test_base_backbone_and_neck_match_official_tensors():
    cfg = base()
    bb = build_backbone(cfg)
    neck = build_neck(cfg, bb.out_channels)
    ours = {f"img_backbone.{k}": tuple(v.shape) for k, v in bb.state_dict().items()}
    ours |= {f"img_neck.{k}": tuple(v.shape) for k, v in neck.state_dict().items()}
    official = official_shapes(("img_backbone.", "img_neck."))
    unmapped = {k for k in official if k not in ours}
    # the only official tensors without a counterpart are the DCNv2 offset convolutions
    assert unmapped and all(".conv2.conv_offset." in k for k in unmapped)
    assert len(unmapped) == 2 * (23 + 3)
    assert set(ours) <= set(official)
    assert all(official[k] == s for k, s in ours.items())


class _FPNGraph(torch.nn.Module):
    def __init__(self, fpn):
        super().__init__()
        self.fpn = fpn

    def forward(self, a, b, c):
        return tuple(self.fpn([a, b, c]))


def test_fpn_exports_to_onnx():
    graph = _FPNGraph(FPN(in_channels=[16, 32, 64], out_channels=8, num_outs=4)).eval()
    x = (torch.randn(1, 16, 16, 20), torch.randn(1, 32, 8, 10), torch.randn(1, 64, 4, 5))
    buf = io.BytesIO()
    torch.onnx.export(graph, x, buf, opset_version=17, dynamo=False)
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    got = sess.run(None, {i.name: v.numpy() for i, v in zip(sess.get_inputs(), x, strict=True)})
    with torch.no_grad():
        want = graph(*x)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-5, rtol=0)

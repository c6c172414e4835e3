"""MapFormer outputs, official seg_head names, ONNX parity, and the map loss / matching."""

import pathlib

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import graph_specs
from uniad.model.config import base, nano
from uniad.model.losses.common import dice_loss, generalized_box_iou, sigmoid_focal_loss
from uniad.model.losses.map_loss import hungarian_match, map_loss, masks_to_boxes
from uniad.model.map_former import MapFormer, build_map_former

CFG = nano()
HW, D = CFG.bev.bev_h * CFG.bev.bev_w, CFG.embed_dims
TSV = pathlib.Path(__file__).resolve().parents[2] / "model/reference/uniad_base_e2e_state_dict.tsv"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_map_former(CFG)


def test_outputs_follow_graph_spec(model):
    spec = graph_specs(CFG.to_dict())["map"]["outputs"]
    model.eval()
    with torch.no_grad():
        out = model(torch.randn(1, HW, D))
    assert list(out) == [name for name, _, _ in spec]
    assert {k: tuple(v.shape) for k, v in out.items()} == {name: shape for name, shape, _ in spec}
    assert ((out["map_boxes"] > 0) & (out["map_boxes"] < 1)).all()
    model.train()
    out = model(torch.randn(1, HW, D))
    assert len(out["aux"]) == CFG.map.location_layers - 1
    assert len(out["aux_masks"]) == CFG.map.mask_layers + CFG.map.stuff_mask_layers


def test_base_matches_official_seg_head():
    ours = {
        f"seg_head.{k}": tuple(v.shape) for k, v in build_map_former(base()).state_dict().items()
    }
    official = {}
    for line in TSV.read_text().splitlines():
        name, shape = line.split("\t")
        if name.startswith("seg_head."):
            official[name] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    assert set(ours) <= set(official)
    assert all(official[k] == s for k, s in ours.items())
    # the only official tensor left out is the unused BEV embedding of the seg head
    assert set(official) - set(ours) == {"seg_head.bev_embedding.weight"}


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_onnx_export_matches_torch(model):
    model.eval()
    bev = torch.randn(1, HW, D)
    names = [n for n, _, _ in graph_specs(CFG.to_dict())["map"]["outputs"]]
    _, data = export_checked(model, (bev,), ["bev"], names)
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = dict(zip(names, sess.run(None, {"bev": bev.numpy()}), strict=True))
    with torch.no_grad():
        want = model(bev)
    for k in names:
        np.testing.assert_allclose(got[k], want[k].numpy(), atol=1e-4, rtol=0, err_msg=k)


def test_masks_to_boxes():
    m = torch.zeros(2, 10, 20, dtype=torch.bool)
    m[0, 2:4, 5:15] = True  # rows 2-3, cols 5-14
    box = masks_to_boxes(m)
    torch.testing.assert_close(box[0], torch.tensor([10 / 20, 3 / 10, 10 / 20, 2 / 10]))
    assert box[1].abs().sum() == 0


def test_common_losses():
    logits = torch.tensor([[5.0, -5.0]])
    assert sigmoid_focal_loss(logits, torch.tensor([[1.0, 0.0]])) < 1e-3
    assert sigmoid_focal_loss(logits, torch.tensor([[0.0, 1.0]])) > 1.0
    perfect = torch.full((1, 4, 4), -20.0)
    perfect[0, :2] = 20.0
    target = torch.zeros(1, 4, 4)
    target[0, :2] = 1
    assert dice_loss(perfect, target) < 1e-3 and dice_loss(-perfect, target) > 0.99
    boxes = torch.tensor([[0.5, 0.5, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1]])
    g = generalized_box_iou(boxes, boxes)
    torch.testing.assert_close(torch.diagonal(g), torch.ones(2))
    assert g[0, 1] < 0


def test_matching_assigns_the_obvious_pairs():
    # query 3 is a confident class-1 box on target 0, query 0 a class-2 box on target 1
    cls = torch.full((5, 3), -6.0)
    cls[3, 1], cls[0, 2] = 6.0, 6.0
    boxes = torch.full((5, 4), 0.5)
    boxes[3] = torch.tensor([0.2, 0.3, 0.1, 0.1])
    boxes[0] = torch.tensor([0.7, 0.8, 0.2, 0.05])
    gt_boxes = torch.tensor([[0.2, 0.3, 0.1, 0.1], [0.7, 0.8, 0.2, 0.05]])
    pi, gi = hungarian_match(cls, boxes, torch.tensor([1, 2]), gt_boxes)
    assert dict(zip(gi.tolist(), pi.tolist(), strict=True)) == {0: 3, 1: 0}
    empty_p, empty_g = hungarian_match(
        cls, boxes, torch.zeros(0, dtype=torch.long), torch.zeros(0, 4)
    )
    assert empty_p.numel() == empty_g.numel() == 0


def _targets(h, w):
    masks = torch.zeros(3, h, w, dtype=torch.bool)
    masks[0, h // 5 : h // 5 + 2, 2 : w - 4] = True  # a divider along x
    masks[1, h // 2 :, w // 2 : w // 2 + 2] = True  # a boundary along y
    masks[2, h // 3 : h // 2, w // 3 : w // 2] = True  # a crossing
    stuff = torch.zeros(1, h, w, dtype=torch.bool)
    stuff[0, 2 : h - 2] = True
    return torch.tensor([0, 1, 2]), masks, stuff


def test_loss_decreases_when_overfitting_one_sample():
    torch.manual_seed(0)
    # a smaller MapFormer than nano keeps this fast on a shared CPU
    model = MapFormer(
        embed_dims=32,
        bev_h=20,
        bev_w=20,
        num_thing_queries=8,
        num_stuff_queries=1,
        num_thing_classes=3,
        encoder_layers=1,
        location_layers=2,
        mask_layers=1,
        stuff_mask_layers=1,
        num_heads=4,
        num_points=4,
        ffn_dim=64,
    ).train()
    bev = torch.randn(1, 400, 32)
    labels, masks, stuff = _targets(20, 20)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    history = []
    for _ in range(40):
        losses = map_loss(model(bev), labels, masks, stuff)
        total = sum(losses.values())
        opt.zero_grad()
        total.backward()
        opt.step()
        history.append({k: v.item() for k, v in losses.items()} | {"total": total.item()})
    first, last = history[0], history[-1]
    assert last["total"] < 0.6 * first["total"]
    for k in ("map_cls", "map_bbox", "map_mask_dice", "map_stuff_bce"):
        assert last[k] < first[k], k


def test_loss_terms_are_finite_with_no_things_and_reject_wrong_sizes(model):
    model.train()
    out = model(torch.randn(1, HW, D))
    _, _, stuff = _targets(CFG.bev.bev_h, CFG.bev.bev_w)
    empty = torch.zeros(0, CFG.bev.bev_h, CFG.bev.bev_w, dtype=torch.bool)
    losses = map_loss(out, torch.zeros(0, dtype=torch.long), empty, stuff)
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["map_cls"] > 0 and losses["map_bbox"] == 0
    sum(losses.values()).backward()
    with pytest.raises(ValueError, match="mask grid"):
        map_loss(out, torch.tensor([0]), torch.ones(1, 10, 10, dtype=torch.bool), stuff)


def _official_mask_attention(att, query, memory):
    """The official ``Attention`` of the mask decoder, written out: project the keys and
    values, per-head scaled q.k, heads mixed by linear_l1 / linear into the mask."""
    b, n, c = query.shape
    nh = att.num_heads
    q = att.q(query).view(b, n, nh, c // nh).permute(0, 2, 1, 3)
    k = att.k(memory).view(b, -1, nh, c // nh).permute(0, 2, 1, 3)
    attn = (q @ k.transpose(-2, -1)) * att.scale
    mask = att.linear(att.linear_l1(attn.permute(0, 2, 3, 1))).squeeze(-1)
    v = att.v(memory).view(b, -1, nh, c // nh).permute(0, 2, 1, 3)
    x = (attn.softmax(-1) @ v).transpose(1, 2).reshape(b, n, c)
    return att.proj(x), mask


@pytest.mark.parametrize("queries", [1, 3, 8])  # 4 heads x N < 16 dims: the folded form
def test_mask_attention_equals_the_official_math(queries):
    from uniad.model.map_former import MaskAttention

    torch.manual_seed(queries)
    att = MaskAttention(16, 4)
    for p in att.parameters():
        torch.nn.init.normal_(p, std=0.3)
    query, memory = torch.randn(2, queries, 16), torch.randn(2, 30, 16)
    with torch.no_grad():
        x, mask = att(query, memory, memory.transpose(1, 2).contiguous())
        ex, emask = _official_mask_attention(att, query, memory)
        _, only_mask = att(query, memory, memory.transpose(1, 2), with_value=False)
        no_mask = att(query, memory, memory.transpose(1, 2), with_mask=False)[1]
    torch.testing.assert_close(x, ex, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(mask, emask, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(only_mask, emask, atol=1e-5, rtol=1e-4)
    assert no_mask is None

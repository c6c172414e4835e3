"""The official map head (``MapFormer(official=True)``): the seg attention's one-level-stride read
of 4-level weights against the read written out, the one-level variant, ReLU masks of the top-k
(query, class) pairs, the official class channels, and the exported graph of both variants."""

from __future__ import annotations

import types

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import OFFICIAL_MAP_THINGS, graph_specs
from uniad.model.config import nano
from uniad.model.deformable_attention import MultiScaleDeformableAttention, ms_deform_attn_naive
from uniad.model.graphs import OfficialMapGraph, build_graph, example_inputs
from uniad.model.map_former import (
    MapFormer,
    OfficialSegAttention,
    build_map_former,
    one_level_read,
)
from uniad.runtime.official_map import decode_official_map

pytestmark = pytest.mark.usefixtures("one_torch_thread")

D, NH, P = 16, 4, 2


def _attention(levels: int, seed: int = 0) -> OfficialSegAttention:
    torch.manual_seed(seed)
    a = OfficialSegAttention(embed_dims=D, num_heads=NH, num_levels=levels, num_points=P)
    with torch.no_grad():  # offsets of a few cells and uneven weights (the init has neither)
        a.sampling_offsets.weight.normal_(0, 0.5)
        a.attention_weights.weight.normal_(0, 0.5)
        a.attention_weights.bias.normal_(0, 0.5)
    return a.eval()


def _read_written_out(a: OfficialSegAttention, query, value, ref, hw):
    """The official CUDA kernel given L-level tensors and one spatial level, written out: every
    query computes its (nH, L, P) locations and softmax(L * P) weights; the kernel reads entry
    (q, h, p) of a one-level layout, i.e. flat entry (q * nH + h) * P + p of the (Q, nH, L, P)
    tensors; then the bilinear sampling (``ms_deform_attn_naive``) and the output projection."""
    h_, w_ = hw
    nl, q_n = a.num_levels, query.shape[1]
    x = query[0]
    off = a.sampling_offsets(x).view(q_n, NH, nl, P, 2)
    wts = a.attention_weights(x).view(q_n, NH, nl * P).softmax(-1).view(q_n, NH, nl, P)
    r = ref[0, :, 0]  # (Q, 2 | 4)
    if r.shape[-1] == 2:
        loc = r[:, None, None, None, :] + off / torch.tensor([w_, h_], dtype=torch.float32)
    else:
        loc = r[:, None, None, None, :2] + off / P * r[:, None, None, None, 2:] * 0.5
    flat_loc, flat_w = loc.reshape(-1, 2), wts.reshape(-1)
    read_loc = torch.zeros(1, q_n, NH, 1, P, 2)
    read_w = torch.zeros(1, q_n, NH, 1, P)
    for q in range(q_n):
        for h in range(NH):
            for p in range(P):
                i = (q * NH + h) * P + p
                read_loc[0, q, h, 0, p] = flat_loc[i]
                read_w[0, q, h, 0, p] = flat_w[i]
                # the closed form of the docstring: query q // L, head k // L, level k % L
                k = (q % nl) * NH + h
                assert torch.equal(flat_loc[i], loc[q // nl, k // nl, k % nl, p])
    v = a.value_proj(value).view(1, -1, NH, D // NH)
    out = ms_deform_attn_naive(v, [hw], read_loc, read_w)
    return query + a.output_proj(out)


@pytest.mark.parametrize("ref_dims", [2, 4])
@pytest.mark.parametrize("q_n", [30, 7])  # every BEV cell (encoder) and a few queries (decoder)
def test_four_levels_on_one_level_read_with_one_level_strides(ref_dims, q_n):
    hw = (5, 6)
    a = _attention(4)
    g = torch.Generator().manual_seed(1)
    query = torch.randn(1, q_n, D, generator=g)
    value = torch.randn(1, hw[0] * hw[1], D, generator=g)
    ref = torch.rand(1, q_n, 1, ref_dims, generator=g) * 0.8 + 0.1
    if ref_dims == 4:
        ref[..., 2:] *= 0.5
    with torch.no_grad():
        got = a(query, value, ref, [hw])
        want = _read_written_out(a, query, value, ref, hw)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
        # the project's reading (every level samples the map) computes something else
        plain = MultiScaleDeformableAttention.forward(a, query, value, ref, [hw])
    assert (plain - want).abs().max() > 1e-2


def test_one_level_variant_is_plain_deformable_attention():
    hw = (4, 5)
    a = _attention(1)
    g = torch.Generator().manual_seed(2)
    query = torch.randn(1, 20, D, generator=g)
    value = torch.randn(1, 20, D, generator=g)
    ref = torch.rand(1, 20, 1, 2, generator=g)
    with torch.no_grad():
        got = a(query, value, ref, [hw])
        want = MultiScaleDeformableAttention.forward(a, query, value, ref, [hw])
    assert torch.equal(got, want)
    with pytest.raises(ValueError, match="one spatial level"):
        _attention(4)(query, value, ref, [hw, hw])


def test_one_level_read_refuses_a_short_tensor():
    assert one_level_read(torch.arange(12.0), 1, 2, 5).tolist() == [
        [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    ]
    with pytest.raises(ValueError, match="needs 15 numbers"):
        one_level_read(torch.arange(12.0), 1, 3, 5)


def _map_former(official: bool, levels: int, seed: int = 0, m: int = 12, hw: int = 8) -> MapFormer:
    torch.manual_seed(seed)
    return MapFormer(
        embed_dims=D,
        bev_h=hw,
        bev_w=hw,
        num_thing_queries=m,
        num_stuff_queries=1,
        num_thing_classes=3,
        encoder_layers=1,
        location_layers=2,
        mask_layers=1,
        stuff_mask_layers=1,
        num_heads=NH,
        num_points=P,
        ffn_dim=32,
        attn_levels=levels,
        official=official,
    ).eval()


def test_official_masks_are_the_relu_masks_of_the_top_k_pairs():
    """With the same weights (one level: the attention is the same in both), the official head's
    k-th mask is the ReLU of the project head's mask logits of query index[k] // MC, and the
    index is the top-k of the sigmoid class scores flattened as query * MC + class."""
    off, ours = _map_former(True, 1), _map_former(False, 1)
    ours.load_state_dict(off.state_dict())
    bev = torch.randn(1, 64, D, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        o, p = off(bev), ours(bev)
    scores = torch.sigmoid(p["map_cls_logits"][0]).reshape(-1).numpy()
    k = min(OFFICIAL_MAP_THINGS, scores.size)
    order = np.argsort(-scores, kind="stable")[:k]
    assert o["map_thing_index"].shape == (1, k) and o["map_thing_index"].dtype == torch.int64
    assert o["map_thing_index"][0].tolist() == order.tolist()
    np.testing.assert_allclose(o["map_thing_scores"][0].numpy(), scores[order], rtol=1e-6)
    masks = p["map_thing_masks"][0][torch.from_numpy(order // 3)]
    torch.testing.assert_close(o["map_thing_masks"][0], torch.relu(masks), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        o["map_stuff_masks"], torch.relu(p["map_stuff_masks"]), atol=1e-5, rtol=0
    )
    assert (o["map_thing_masks"] >= 0).all() and (o["map_thing_masks"] == 0).any()
    assert torch.equal(o["map_query_pos"][0], off.query_embedding.weight[:, :D])
    torch.testing.assert_close(o["map_queries"], p["map_queries"])


def test_labels_are_the_class_channels_in_official_order():
    """The label of a pair is its class channel (official order: 0 divider, 1 ped_crossing,
    2 contours), not remapped in the graph."""
    m = _map_former(True, 4)
    with torch.no_grad():
        m.cls_branches[-1].weight.zero_()
        m.cls_branches[-1].bias.copy_(torch.tensor([-5.0, 3.0, -5.0]))
        o = m(torch.randn(1, 64, D))
    labels = o["map_thing_index"][0] % 3
    assert labels.shape == (36,) and labels[:12].tolist() == [1] * 12
    assert set(labels[12:].tolist()) == {0, 2}


def test_official_head_refuses_downsampled_masks_and_batches():
    with pytest.raises(ValueError, match="mask_downsample must be 1"):
        MapFormer(
            embed_dims=D,
            bev_h=8,
            bev_w=8,
            num_thing_queries=4,
            num_stuff_queries=1,
            num_thing_classes=3,
            encoder_layers=1,
            location_layers=1,
            mask_layers=1,
            stuff_mask_layers=1,
            num_heads=NH,
            num_points=P,
            ffn_dim=32,
            mask_downsample=2,
            official=True,
        )
    with pytest.raises(ValueError, match="batch 1"):
        _map_former(True, 4)(torch.randn(2, 64, D))


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.parametrize("levels", [4, 1])
def test_both_variants_export_and_run(levels):
    """The official map graph of both checkpoint variants (nano sizes) exports with standard
    operators and the spec's names and shapes; onnxruntime gives the torch outputs and the
    same decode."""
    cfg = nano()
    cfg.conventions = "official"
    cfg.map.attn_levels = levels
    torch.manual_seed(levels)
    m = build_map_former(cfg).eval()
    with torch.no_grad():  # masks about 0.5 and scores about 0.5 (the init's masks are 0 and
        # its scores 0.01): things that pass the decode's thresholds
        for head in (m.things_mask_head, m.stuff_mask_head):
            head.attnen.linear[0].bias.fill_(0.5)
        m.cls_branches[-1].bias.zero_()
    assert m.official and m.transformer.encoder.layers[0].attentions[0].num_levels == levels
    spec = graph_specs(cfg.to_dict())["map"]
    names = [n for n, _, _ in spec["outputs"]]
    graph = OfficialMapGraph(types.SimpleNamespace(seg_head=m)).eval()
    (bev,) = example_inputs(cfg, "map", seed=4)
    with torch.no_grad():
        want = {n: v.numpy() for n, v in zip(names, graph(bev), strict=True)}
    assert {n: v.shape for n, v in want.items()} == {n: s for n, s, _ in spec["outputs"]}
    model, data = export_checked(graph, (bev,), ["bev"], names)
    assert [o.name for o in model.graph.output] == names
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = dict(zip(names, sess.run(None, {"bev": bev.numpy()}), strict=True))
    assert got["map_thing_index"].dtype == np.int64
    np.testing.assert_array_equal(got["map_thing_index"], want["map_thing_index"])
    for n in names:
        np.testing.assert_allclose(got[n], want[n], atol=1e-4, rtol=0, err_msg=n)
    a, b = decode_official_map(got), decode_official_map(want)
    assert b["lane"].any() and b["drivable"].any() and not b["drivable"].all()
    for key in ("drivable", "lane", "panoptic"):
        assert np.mean(a[key] == b[key]) >= 0.999, key


def test_an_official_model_gets_the_official_map_graph():
    from uniad.model.uniad import build_uniad

    cfg = nano()
    cfg.conventions = "official"
    torch.manual_seed(0)
    graph = build_graph(build_uniad(cfg).eval(), "map")
    assert isinstance(graph, OfficialMapGraph)
    spec = graph_specs(cfg.to_dict())["map"]["outputs"]
    with torch.no_grad():
        out = graph(*example_inputs(cfg, "map"))
    assert [tuple(o.shape) for o in out] == [s for _, s, _ in spec]
    assert [str(o.dtype).removeprefix("torch.") for o in out] == [d for _, _, d in spec]

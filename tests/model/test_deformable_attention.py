"""The grid_sample deformable attention against a naive bilinear reference."""

import pytest
import torch

from uniad.model.deformable_attention import (
    MSDeformableAttention3D,
    MultiScaleDeformableAttention,
    ms_deform_attn,
    ms_deform_attn_naive,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _random_inputs(shapes, b=2, q=5, nh=2, dh=3, p=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = sum(h * w for h, w in shapes)
    value = torch.randn(b, s, nh, dh, generator=g)
    # locations partly outside [0, 1] so the zero padding is exercised too
    loc = torch.rand(b, q, nh, len(shapes), p, 2, generator=g) * 1.4 - 0.2
    wts = torch.rand(b, q, nh, len(shapes), p, generator=g)
    return value, loc, wts


@pytest.mark.parametrize("shapes", [[(4, 6)], [(5, 7), (3, 2), (1, 1)]])
def test_grid_sample_matches_naive(shapes):
    value, loc, wts = _random_inputs(shapes)
    fast = ms_deform_attn(value, shapes, loc, wts)
    slow = ms_deform_attn_naive(value, shapes, loc, wts)
    assert fast.shape == (2, 5, 6)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("shapes", [[(4, 6)], [(5, 7), (3, 2), (1, 1)]])
def test_logits_are_softmaxed_over_levels_and_points(shapes):
    value, loc, wts = _random_inputs(shapes)
    logits = 5.0 * torch.randn(wts.shape, generator=torch.Generator().manual_seed(1)) + 30.0
    b, q, nh, nl, p = logits.shape
    norm = logits.reshape(b, q, nh, nl * p).softmax(-1).view_as(logits)
    got = ms_deform_attn(value, shapes, loc, logits, logits=True)
    torch.testing.assert_close(
        got, ms_deform_attn_naive(value, shapes, loc, norm), atol=1e-5, rtol=1e-5
    )


def test_sample_at_pixel_centre_reads_that_pixel():
    h, w = 3, 4
    value = torch.arange(h * w, dtype=torch.float32).view(1, h * w, 1, 1)
    # pixel (row 1, col 2) has its centre at ((2 + 0.5) / w, (1 + 0.5) / h)
    loc = torch.tensor([(2 + 0.5) / w, (1 + 0.5) / h]).view(1, 1, 1, 1, 1, 2)
    out = ms_deform_attn(value, [(h, w)], loc, torch.ones(1, 1, 1, 1, 1))
    assert out.item() == pytest.approx(1 * w + 2)


def test_level_count_mismatch_is_an_error():
    value, loc, wts = _random_inputs([(4, 6)])
    with pytest.raises(ValueError, match="levels"):
        ms_deform_attn(value, [(4, 6), (2, 3)], loc, wts)


def test_module_uses_naive_math_for_centre_and_box_references():
    torch.manual_seed(0)
    attn = MultiScaleDeformableAttention(embed_dims=8, num_heads=2, num_levels=2, num_points=3)
    for p in attn.parameters():  # non-trivial offsets and weights
        torch.nn.init.normal_(p, std=0.3)
    shapes = [(4, 5), (2, 3)]
    query = torch.randn(1, 4, 8)
    value = torch.randn(1, 26, 8)
    for ref in (torch.rand(1, 4, 2, 2), torch.rand(1, 4, 2, 4) * 0.5 + 0.25):
        out = attn(query, value, ref, shapes)
        loc, wts = attn.sampling(query, ref, shapes)
        v = attn.value_proj(value).view(1, 26, 2, 4)
        expected = query + attn.output_proj(ms_deform_attn_naive(v, shapes, loc, wts))
        torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_levels_on_one_map_equal_the_map_repeated_per_level():
    torch.manual_seed(1)
    attn = MultiScaleDeformableAttention(embed_dims=8, num_heads=2, num_levels=3, num_points=2)
    for p in attn.parameters():
        torch.nn.init.normal_(p, std=0.3)
    query, value, ref = torch.randn(1, 6, 8), torch.randn(1, 12, 8), torch.rand(1, 6, 1, 2)
    shared = attn(query, value, ref, [(3, 4)])
    repeated = attn(query, value.repeat(1, 3, 1), ref.expand(1, 6, 3, 2), [(3, 4)] * 3)
    torch.testing.assert_close(shared, repeated, atol=1e-5, rtol=1e-5)


def test_temporal_queues_average_over_previous_and_current():
    torch.manual_seed(2)
    attn = MultiScaleDeformableAttention(
        embed_dims=8, num_heads=2, num_levels=1, num_points=2, num_queues=2
    )
    assert attn.sampling_offsets.weight.shape == (2 * 2 * 1 * 2 * 2, 16)
    q, ref = torch.randn(1, 12, 8), torch.rand(1, 12, 1, 2)
    prev = torch.randn(1, 12, 8)
    value = torch.stack([prev, q], 1).reshape(2, 12, 8)
    out = attn(q, value, ref, [(3, 4)])
    # changing the previous queue changes the result (it is attended to) ...
    value2 = torch.stack([prev + 1, q], 1).reshape(2, 12, 8)
    assert not torch.allclose(out, attn(q, value2, ref, [(3, 4)]))
    # ... and the output is the mean of the two queues' attention
    loc, wts = attn.sampling(torch.cat([prev, q], -1), ref, [(3, 4)])
    v = attn.value_proj(value).view(2, 12, 2, 4)
    per_queue = ms_deform_attn_naive(v, [(3, 4)], loc, wts)
    torch.testing.assert_close(
        out, q + attn.output_proj(per_queue.mean(0, keepdim=True)), atol=1e-5, rtol=1e-5
    )


def test_pillar_anchors_share_points():
    torch.manual_seed(3)
    attn = MSDeformableAttention3D(embed_dims=8, num_heads=2, num_levels=1, num_points=4)
    for p in attn.parameters():
        torch.nn.init.normal_(p, std=0.3)
    q, value = torch.randn(1, 3, 8), torch.randn(1, 20, 8)
    ref = torch.rand(1, 3, 2, 2)  # 2 anchors -> 2 points each
    out = attn(q, value, ref, [(4, 5)])
    off = attn.sampling_offsets(q).view(1, 3, 2, 1, 2, 2, 2) / torch.tensor([5.0, 4.0])
    loc = (ref[:, :, None, None, None] + off).view(1, 3, 2, 1, 4, 2)
    wts = attn.attention_weights(q).view(1, 3, 2, 4).softmax(-1).view(1, 3, 2, 1, 4)
    expected = ms_deform_attn_naive(attn.value_proj(value).view(1, 20, 2, 4), [(4, 5)], loc, wts)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="multiple"):
        attn(q, value, torch.rand(1, 3, 3, 2), [(4, 5)])


@pytest.mark.parametrize("shapes", [[(4, 6)], [(5, 7), (3, 2), (1, 1)]])
def test_channels_first_value_gives_the_token_layout_result(shapes):
    from uniad.model.deformable_attention import project_channels_first

    value, loc, wts = _random_inputs(shapes)
    tokens = ms_deform_attn(value, shapes, loc, wts, logits=True)
    cf = ms_deform_attn(
        value.permute(0, 2, 3, 1), shapes, loc, wts, logits=True, channels_first=True
    )
    torch.testing.assert_close(cf, tokens)
    # the projection: nn.Linear's weights along the channels of (N, D, S)
    lin = torch.nn.Linear(6, 4)
    x = torch.randn(3, 10, 6)
    torch.testing.assert_close(
        project_channels_first(lin, x.transpose(1, 2)), lin(x).transpose(1, 2)
    )


def test_modules_take_a_channels_first_value():
    torch.manual_seed(0)
    b, q, d, shapes = 2, 7, 8, [(4, 5), (2, 3)]
    s = sum(h * w for h, w in shapes)
    query, value = torch.randn(b, q, d), torch.randn(b, s, d)
    ref = torch.rand(b, q, len(shapes), 2)
    attn = MultiScaleDeformableAttention(embed_dims=d, num_heads=2, num_levels=2, num_points=3)
    with torch.no_grad():
        attn.sampling_offsets.bias.normal_()  # spread the points: not all on the reference
        a = attn(query, value, ref, shapes)
        c = attn(query, value.transpose(1, 2), ref, shapes, channels_first=True)
    torch.testing.assert_close(c, a)
    tsa = MultiScaleDeformableAttention(
        embed_dims=d, num_heads=2, num_levels=1, num_points=2, num_queues=2
    )
    with pytest.raises(ValueError, match="one queue"):
        tsa(query, torch.randn(2 * b, d, 20), ref[:, :, :1], [(4, 5)], channels_first=True)
    sca = MSDeformableAttention3D(embed_dims=d, num_heads=2, num_levels=2, num_points=4)
    pillars = torch.rand(b, q, 2, 2)
    with torch.no_grad():
        sca.sampling_offsets.bias.normal_()
        a = sca(query, value, pillars, shapes)
        c = sca(query, value.transpose(1, 2), pillars, shapes, channels_first=True)
        levels = list(value.transpose(1, 2).split([h * w for h, w in shapes], dim=2))
        per_level = sca(query, levels, pillars, shapes, channels_first=True)
    torch.testing.assert_close(c, a)
    torch.testing.assert_close(per_level, a)
    with pytest.raises(ValueError, match="channels first"):
        ms_deform_attn(levels, shapes, torch.rand(b, q, 2, 2, 4, 2), torch.rand(b, q, 2, 2, 4))


def test_projections_with_the_transpose_folded_in():
    from uniad.model.deformable_attention import linear_from_channels_first, project_channels_first

    torch.manual_seed(4)
    lin = torch.nn.Linear(6, 4)
    x = torch.randn(3, 10, 6)  # (N, S, D) token-major
    expected = lin(x).transpose(1, 2)  # (N, D_out, S)
    torch.testing.assert_close(project_channels_first(lin, x, tokens=True), expected)
    torch.testing.assert_close(
        project_channels_first(lin, x.transpose(1, 2).contiguous()), expected
    )
    torch.testing.assert_close(linear_from_channels_first(lin, x.transpose(1, 2)), lin(x))
    nobias = torch.nn.Linear(6, 4, bias=False)
    torch.testing.assert_close(
        project_channels_first(nobias, x, tokens=True), nobias(x).transpose(1, 2)
    )


def test_channels_first_weights_give_the_token_layout_result():
    shapes = [(5, 7), (3, 2)]
    value, loc, wts = _random_inputs(shapes)  # wts (B, Q, nH, L, P)
    tokens = ms_deform_attn(value, shapes, loc, wts, logits=True)
    cf = ms_deform_attn(
        value, shapes, loc, wts.permute(0, 2, 3, 4, 1), logits=True, weights_channels_first=True
    )
    torch.testing.assert_close(cf, tokens)
    out_cf = ms_deform_attn(value, shapes, loc, wts, logits=True, out_channels_first=True)
    torch.testing.assert_close(out_cf, tokens.transpose(1, 2))


def test_weight_logits_are_the_sampling_weights_channels_first():
    torch.manual_seed(5)
    b, q, d = 2, 5, 8
    for queues in (1, 2):
        attn = MultiScaleDeformableAttention(
            embed_dims=d, num_heads=2, num_levels=3, num_points=2, num_queues=queues
        )
        for p in attn.parameters():
            torch.nn.init.normal_(p, std=0.3)
        query = torch.randn(b, q, queues * d)
        _, wts = attn.sampling(query, torch.rand(b, q, 3, 2), [(2, 2)] * 3, normalise=False)
        # (B * queues, Q, nH, L, P) -> (B * queues, nH, L, P, Q)
        torch.testing.assert_close(attn.weight_logits(query), wts.permute(0, 2, 3, 4, 1))


def test_temporal_queues_with_a_batch_keep_each_element_apart():
    torch.manual_seed(6)
    attn = MultiScaleDeformableAttention(
        embed_dims=8, num_heads=2, num_levels=1, num_points=2, num_queues=2
    )
    for p in attn.parameters():
        torch.nn.init.normal_(p, std=0.3)
    b, q = 2, 12
    query, prev, ref = torch.randn(b, q, 8), torch.randn(b, q, 8), torch.rand(b, q, 1, 2)
    value = torch.stack([prev, query], 1).reshape(2 * b, q, 8)  # queue-major per element
    batched = attn(query, value, ref, [(3, 4)])
    for i in range(b):
        one = attn(query[i : i + 1], value[2 * i : 2 * i + 2], ref[i : i + 1], [(3, 4)])
        torch.testing.assert_close(batched[i : i + 1], one, atol=1e-5, rtol=1e-5)

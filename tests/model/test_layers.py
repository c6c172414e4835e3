"""The shared layers (model/layers.py): official names, equality with torch's own modules and
the official formulas."""

from __future__ import annotations

import math

import pytest
import torch

from uniad.model.layers import (
    ConvModule,
    LearnedPositionalEncoding,
    MultiheadAttention,
    TrackAttention,
    inverse_sigmoid,
    pos2posemb2d,
    sine_positional_encoding,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

D = 32


def official_pos2posemb2d(pos: torch.Tensor, f: int, temperature: float = 10000.0) -> torch.Tensor:
    """The official ``pos2posemb2d`` (UniAD ``models/utils/functional.py``), written out."""
    scale = 2 * math.pi
    pos = pos * scale
    dim_t = torch.arange(f, dtype=torch.float32)
    dim_t = temperature ** (2 * (dim_t // 2) / f)
    pos_x = pos[..., 0, None] / dim_t
    pos_y = pos[..., 1, None] / dim_t
    pos_x = torch.stack((pos_x[..., 0::2].sin(), pos_x[..., 1::2].cos()), dim=-1).flatten(-2)
    pos_y = torch.stack((pos_y[..., 0::2].sin(), pos_y[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((pos_y, pos_x), dim=-1)


@pytest.mark.parametrize("feats", [16, 128])
def test_pos2posemb2d_matches_the_official_sine_embedding(feats: int) -> None:
    torch.manual_seed(feats)
    pos = torch.rand(3, 7, 5, 2) * 1.2 - 0.1  # a little outside [0, 1] too
    ours = pos2posemb2d(pos, feats)
    assert ours.shape == (3, 7, 5, 2 * feats)
    torch.testing.assert_close(ours, official_pos2posemb2d(pos, feats), atol=2e-6, rtol=0)
    # the channels are [y | x]: moving x leaves the first half alone
    moved = pos2posemb2d(pos + torch.tensor([0.3, 0.0]), feats)
    torch.testing.assert_close(moved[..., :feats], ours[..., :feats], atol=0, rtol=0)
    assert not torch.allclose(moved[..., feats:], ours[..., feats:])


def test_masked_attention_matches_torch() -> None:
    torch.manual_seed(0)
    ours = MultiheadAttention(32, 4).eval()
    ref = torch.nn.MultiheadAttention(32, 4, batch_first=True).eval()
    ref.load_state_dict(ours.state_dict())
    q, k = torch.randn(2, 5, 32), torch.randn(2, 7, 32)
    mask = torch.ones(2, 7)
    mask[:, 4:] = 0
    with torch.no_grad():
        a = ours(q, k, k, key_mask=mask)
        b = ref(q, k, k, key_padding_mask=mask < 0.5)[0]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


@pytest.mark.parametrize("queries", [1, 3])  # 4 heads x Q < 32 dims < 40 keys: the folded form
def test_few_queries_on_many_keys_fold_the_projections_exactly(queries: int) -> None:
    torch.manual_seed(queries)
    ours = MultiheadAttention(32, 4).eval()
    ref = torch.nn.MultiheadAttention(32, 4, batch_first=True).eval()
    with torch.no_grad():
        ours.in_proj_bias.normal_()  # the folded bias terms must count
        ref.load_state_dict(ours.state_dict())
        q, k, v = torch.randn(2, queries, 32), torch.randn(2, 40, 32), torch.randn(2, 40, 32)
        mask = torch.ones(2, 40)
        mask[0, 30:] = 0
        torch.testing.assert_close(ours(q, k, v), ref(q, k, v)[0], atol=1e-5, rtol=1e-5)
        a = ours(q, k, v, key_mask=mask)
        b = ref(q, k, v, key_padding_mask=mask < 0.5)[0]
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
        # every key masked: zero attention output (out_proj's bias only), never NaN
        none = ours(q, k, v, key_mask=torch.zeros(2, 40))
        torch.testing.assert_close(none, ours.out_proj.bias.expand_as(none))


def test_track_attention_matches_torch_with_official_names():
    torch.manual_seed(0)
    ours = TrackAttention(D, 4)
    ref = torch.nn.MultiheadAttention(D, 4, batch_first=True)
    ref.load_state_dict(ours.state_dict())  # same tensor names and shapes
    q, k = torch.randn(2, 5, D), torch.randn(2, 7, D)
    mask = torch.ones(2, 7)
    mask[1, 4:] = 0
    exp, _ = ref(q, k, k, key_padding_mask=mask == 0)
    assert torch.allclose(ours(q, k, k, mask), exp, atol=1e-5)


def test_track_attention_is_multihead_attention_but_for_a_query_with_no_key():
    torch.manual_seed(1)
    general = MultiheadAttention(D, 4)
    torch.manual_seed(1)
    track = TrackAttention(D, 4)  # the same parameters from the same seed
    for (na, a), (nb, b) in zip(
        general.state_dict().items(), track.state_dict().items(), strict=True
    ):
        assert na == nb and torch.equal(a, b)
    q, k = torch.randn(2, 3, D), torch.randn(2, 6, D)
    mask = torch.ones(2, 6)
    mask[0, 2:] = 0
    mask[1] = 0  # sample 1: every key masked
    with torch.no_grad():
        a, b = general(q, k, k, key_mask=mask), track(q, k, k, key_mask=mask)
    torch.testing.assert_close(a[0], b[0], atol=1e-5, rtol=0)
    # no key: zero attention (out_proj's bias) in one, the mean of all values in the other
    torch.testing.assert_close(a[1], general.out_proj.bias.expand(3, D))
    assert not torch.allclose(b[1], a[1])


def test_positional_encodings_have_the_mmdet_layouts():
    torch.manual_seed(0)
    learned = LearnedPositionalEncoding(8, 3, 5)  # num_feats, rows H, cols W
    pos = learned()
    assert pos.shape == (1, 3 * 5, 16)
    # row-major over (H, W), channels [col | row]
    r, c = 2, 4
    torch.testing.assert_close(pos[0, r * 5 + c, :8], learned.col_embed.weight[c])
    torch.testing.assert_close(pos[0, r * 5 + c, 8:], learned.row_embed.weight[r])
    sine = sine_positional_encoding(3, 5, 8)
    assert sine.shape == (1, 15, 16)
    # channels [y | x]: along a row the y half is constant
    torch.testing.assert_close(sine[0, 5:10, :8], sine[0, 5:6, :8].expand(5, 8))
    assert not torch.allclose(sine[0, 5:10, 8:], sine[0, 5:6, 8:].expand(5, 8))


def test_inverse_sigmoid_inverts_the_sigmoid_inside_its_clamp():
    x = torch.tensor([-3.0, 0.0, 2.5])
    torch.testing.assert_close(inverse_sigmoid(x.sigmoid()), x, atol=1e-4, rtol=0)
    assert torch.isfinite(inverse_sigmoid(torch.tensor([0.0, 1.0, -1.0, 2.0]))).all()


def test_conv_module_has_mmcv_names_and_bias_only_without_norm():
    plain = ConvModule(3, 4, 1)
    assert set(plain.state_dict()) == {"conv.weight", "conv.bias"}
    normed = ConvModule(3, 4, 3, padding=1, norm=True, act=True).eval()
    assert {k.split(".")[0] for k in normed.state_dict()} == {"conv", "bn"}
    assert "conv.bias" not in normed.state_dict()
    x = torch.randn(1, 3, 5, 5)
    with torch.no_grad():
        ref = torch.relu(normed.bn(normed.conv(x)))
    torch.testing.assert_close(normed(x), ref)

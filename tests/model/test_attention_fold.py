"""The folded few-query attention products equal projecting every key and value."""

from __future__ import annotations

import pytest
import torch

from uniad.model.attention_fold import folded_scores, folded_values


def _setup(seed: int, b: int = 2, h: int = 4, nq: int = 3, d: int = 32, s: int = 50):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, h, nq, d // h, generator=g)
    w_k, w_v = torch.randn(d, d, generator=g), torch.randn(d, d, generator=g)
    b_k, b_v = torch.randn(d, generator=g), torch.randn(d, generator=g)
    memory = torch.randn(b, s, d, generator=g)  # token-major
    return q, w_k, b_k, w_v, b_v, memory


def test_folded_scores_equal_the_projected_keys() -> None:
    q, w_k, b_k, _, _, memory = _setup(0)
    b, h, nq, dh = q.shape
    k = torch.nn.functional.linear(memory, w_k, b_k).view(b, -1, h, dh).transpose(1, 2)
    ref = q @ k.transpose(-1, -2)  # (B, h, Q, S)
    out = folded_scores(q, w_k, b_k, memory.transpose(1, 2))
    assert out.shape == ref.shape
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("masked", [False, True])
def test_folded_values_equal_the_projected_values(masked: bool) -> None:
    q, w_k, b_k, w_v, b_v, memory = _setup(1)
    b, h, nq, dh = q.shape
    p = torch.softmax(torch.randn(b, h, nq, memory.shape[1]), -1)
    if masked:  # masks leave rows summing to less than one, one row to zero
        keep = (torch.rand(p.shape) > 0.5).float()
        keep[0, 0, 0] = 0.0
        p = p * keep
    v = torch.nn.functional.linear(memory, w_v, b_v).view(b, -1, h, dh).transpose(1, 2)
    ref = p @ v  # (B, h, Q, dh)
    out = folded_values(p, memory.transpose(1, 2), w_v, b_v, rows_sum_to_one=not masked)
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-5)
    if masked:  # the all-masked row is exactly zero, bias included
        assert torch.equal(out[0, 0, 0], torch.zeros(dh))
        # adding the bias once would be wrong there
        wrong = folded_values(p, memory.transpose(1, 2), w_v, b_v, rows_sum_to_one=True)
        assert not torch.allclose(wrong, ref, atol=1e-3)

"""Few-query attention with the key and value projections folded into the query and the result.

Exact identities, for attention of a few queries over many keys (heads x queries < D): with
``k_s = W_k m_s + b_k`` and ``v_s = W_v m_s + b_v`` projected from S memory tokens ``m_s``,

    q . k_s = (W_k^T q) . m_s + q . b_k
    sum_s p_s v_s = W_v (sum_s p_s m_s) + b_v sum_s p_s

cost h * Q * D * S multiply-adds where projecting every key costs S * D * D. Shared by
MapFormer's mask attention (the stuff head's one query on the BEV, ``uniad.model.map_former``) and the
shared ``MultiheadAttention`` (the planner's one query on the BEV, ``uniad.model.layers``); both read
the memory channels first, (B, D, S), so neither product needs a transpose of an (S, D) tensor.
"""

from __future__ import annotations

from torch import Tensor


def folded_scores(q: Tensor, w_k: Tensor, b_k: Tensor, memory_cf: Tensor) -> Tensor:
    """Attention logits of ``q`` over keys projected by (``w_k``, ``b_k``) from ``memory_cf``.

    Args:
        q: (B, h, Q, dh) projected (and scaled) queries.
        w_k: (D, D) the key projection's weight, rows (head, channel); b_k: (D,) its bias.
        memory_cf: (B, D, S) the unprojected keys, channels first.
    Returns:
        (B, h, Q, S), ``q . (W_k m + b_k)`` per head.
    """
    b, h, nq, dh = q.shape
    d = w_k.shape[1]
    qk = (q @ w_k.view(h, dh, d)).reshape(b, h * nq, d)  # W_k^T q per head
    qb = (q * b_k.view(h, 1, dh)).sum(-1).reshape(b, h * nq, 1)
    return (qk @ memory_cf + qb).view(b, h, nq, -1)


def folded_values(
    weights: Tensor, memory_cf: Tensor, w_v: Tensor, b_v: Tensor, rows_sum_to_one: bool
) -> Tensor:
    """The attention-weighted values projected by (``w_v``, ``b_v``) from ``memory_cf``.

    Args:
        weights: (B, h, Q, S) attention weights.
        memory_cf: (B, D, S) the unprojected values, channels first.
        w_v: (D, D) the value projection's weight; b_v: (D,) its bias.
        rows_sum_to_one: the weights are a plain softmax (the bias is added once); False where
            masks may leave a row summing to less (the bias is scaled by the row's sum).
    Returns:
        (B, h, Q, dh), ``sum_s p_s (W_v m_s + b_v)`` per head.
    """
    b, h, nq, ns = weights.shape
    d = memory_cf.shape[1]
    dh = d // h
    flat = weights.reshape(b, h * nq, ns)
    pm = (memory_cf @ flat.transpose(1, 2)).transpose(1, 2)  # (B, h*Q, D): one plain product
    out = pm.reshape(b, h, nq, d) @ w_v.view(h, dh, d).transpose(1, 2)  # (B, h, Q, dh)
    if rows_sum_to_one:
        return out + b_v.view(h, 1, dh)
    return out + b_v.view(h, 1, dh) * flat.sum(-1).view(b, h, nq, 1)

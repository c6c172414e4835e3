"""``uniad.runtime.official_motion``: the official motion graph's feed from the tracker state and
the decode of its outputs into the official rows (kept tracks in kept order, then the ego), on
synthetic arrays (torch-free)."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.runtime.official_motion import (
    absolute_xy,
    decode_official_motion,
    mode_probabilities,
    official_motion_inputs,
    sdc_label,
)

NT, NA, D, M, K, T, C, HW = 9, 7, 4, 5, 6, 12, 10, 16


def _state(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "bev": rng.normal(size=(1, HW, D)).astype(np.float32),
        "track_queries": rng.normal(size=(NT, D)).astype(np.float32),
        "track_boxes": rng.normal(size=(NT, 9)).astype(np.float32),
        "track_labels": rng.integers(0, C, NT),
        "sdc_query": rng.normal(size=(1, 1, D)).astype(np.float32),
        "sdc_box": rng.normal(size=(1, 9)).astype(np.float32),
        "sdc_cls_logits": rng.normal(size=(1, 1, C)).astype(np.float32),
        "map_queries": rng.normal(size=(1, M, D)).astype(np.float32),
        "map_query_pos": rng.normal(size=(1, M, D)).astype(np.float32),
    }


def test_feed_puts_the_kept_tracks_in_kept_order_then_masks_the_rest() -> None:
    rng = np.random.default_rng(0)
    st = _state(rng)
    kept = np.array([6, 2, 8, 0])
    feed = official_motion_inputs(**st, kept=kept, num_agents=NA)
    n = len(kept)
    for i, slot in enumerate(kept):
        np.testing.assert_array_equal(feed["agent_queries"][0, i], st["track_queries"][slot])
        np.testing.assert_array_equal(feed["agent_boxes"][0, i], st["track_boxes"][slot])
        assert feed["agent_labels"][0, i] == st["track_labels"][slot]
    assert feed["agent_mask"].tolist() == [[1.0] * n + [0.0] * (NA - n)]
    assert not feed["agent_queries"][0, n:].any() and not feed["agent_boxes"][0, n:].any()
    assert feed["agent_labels"].dtype == np.int64 and feed["sdc_label"].dtype == np.int64
    assert feed["sdc_label"].shape == (1, 1)
    assert feed["sdc_label"][0, 0] == int(np.argmax(st["sdc_cls_logits"]))
    assert feed["sdc_box"].shape == (1, 1, 9) and feed["sdc_query"].shape == (1, 1, D)
    names = [
        "bev",
        "agent_queries",
        "agent_boxes",
        "agent_labels",
        "agent_mask",
        "sdc_query",
        "sdc_box",
        "sdc_label",
        "map_queries",
        "map_query_pos",
    ]
    assert list(feed) == names
    assert all(v.dtype in (np.float32, np.int64) for v in feed.values())


def test_feed_refuses_more_kept_tracks_than_agent_rows() -> None:
    st = _state(np.random.default_rng(1))
    with pytest.raises(ValueError, match="agent rows"):
        official_motion_inputs(**st, kept=np.arange(NA + 1), num_agents=NA)


def test_sdc_label_is_the_argmax_class() -> None:
    logits = np.full((1, 1, C), -4.0, np.float32)
    logits[0, 0, 5] = 0.3
    assert sdc_label(logits) == 5
    logits[0, 0, 2] = 0.3  # tie: the first, as argmax of the scores
    assert sdc_label(logits) == 2
    with pytest.raises(ValueError, match="empty"):
        sdc_label(np.zeros((1, 1, 0)))


def test_decode_takes_the_kept_rows_then_the_ego_row() -> None:
    rng = np.random.default_rng(2)
    traj = rng.normal(size=(1, NA + 1, K, T, 5)).astype(np.float32)
    scores = rng.normal(size=(1, NA + 1, K)).astype(np.float32)
    mq = rng.normal(size=(1, NA + 1, K, D)).astype(np.float32)
    out = decode_official_motion({"traj": traj, "traj_scores": scores, "motion_queries": mq}, 3)
    rows = [0, 1, 2, NA]
    np.testing.assert_array_equal(out["traj"], traj[0, rows])
    np.testing.assert_array_equal(out["traj_scores"], scores[0, rows])
    np.testing.assert_array_equal(out["sdc_motion_queries"], mq[:, NA])
    assert out["traj"].shape == (4, K, T, 5) and out["sdc_motion_queries"].shape == (1, K, D)
    # no kept track: the ego row only
    only = decode_official_motion({"traj": traj, "traj_scores": scores}, 0)
    np.testing.assert_array_equal(only["traj"], traj[0, [NA]])
    assert "sdc_motion_queries" not in only
    with pytest.raises(ValueError, match="agent rows"):
        decode_official_motion({"traj": traj, "traj_scores": scores}, NA + 1)
    with pytest.raises(ValueError, match="traj must be"):
        decode_official_motion({"traj": traj[0], "traj_scores": scores}, 1)


def test_absolute_positions_and_mode_probabilities() -> None:
    rng = np.random.default_rng(3)
    traj = rng.normal(size=(3, K, T, 5))
    centres = rng.normal(size=(3, 9)) * 20
    got = absolute_xy(traj, centres)
    for r in range(3):
        for k in range(K):
            for t in range(T):
                np.testing.assert_allclose(got[r, k, t], traj[r, k, t, :2] + centres[r, :2])
    with pytest.raises(ValueError, match="centres"):
        absolute_xy(traj, centres[:2])
    logits = rng.normal(size=(3, K))
    log_softmax = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    p = mode_probabilities(log_softmax)
    np.testing.assert_allclose(p.sum(-1), 1.0)
    np.testing.assert_allclose(p, np.exp(logits) / np.exp(logits).sum(-1, keepdims=True))

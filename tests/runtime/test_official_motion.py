"""``uniad.runtime.official_motion``: the official motion rows and feed from the tracker state and
the decode of its outputs into the official rows (kept tracks in kept order, then the ego), on
synthetic arrays (torch-free)."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.runtime.official_motion import (
    absolute_xy,
    decode_official_motion,
    mode_probabilities,
    official_agents,
    official_motion_inputs,
    sdc_label,
)
from uniad.runtime.stream_state import StreamState

NT, NA, D, M, K, T, C, HW = 9, 7, 4, 5, 6, 12, 10, 16


SYM = {"Nt": NT, "D": D, "L": 4, "H": 4, "W": 4}


def _tracker_state(rng: np.random.Generator) -> tuple[StreamState, np.ndarray]:
    """A state with 5 live slots (scores 0.9, 0.5, 0.36, 0.34, 0.7) and one out of range."""
    st = StreamState.empty("m", SYM)
    live = [6, 2, 8, 0, 4, 3]
    st.track_mask[live] = True
    st.track_scores[live] = [0.5, 0.9, 0.36, 0.7, 0.34, 0.8]
    st.track_ids[live] = [11, 12, 13, 14, 15, 16]
    st.track_labels[:] = rng.integers(0, C, NT)
    st.track_boxes[:] = rng.normal(size=(NT, 9)).astype(np.float32) * 5
    st.track_boxes[:, 2] = -1.0
    st.track_boxes[3, 0] = 70.0  # outside the official post-centre range: not kept
    return st, rng.normal(size=(NT, D)).astype(np.float32)


def _feed_inputs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "bev": rng.normal(size=(1, HW, D)).astype(np.float32),
        "sdc_query": rng.normal(size=(1, 1, D)).astype(np.float32),
        "sdc_box": rng.normal(size=(1, 9)).astype(np.float32),
        "sdc_cls_logits": rng.normal(size=(1, 1, C)).astype(np.float32),
        "map_queries": rng.normal(size=(1, M, D)).astype(np.float32),
        "map_query_pos": rng.normal(size=(1, M, D)).astype(np.float32),
    }


def test_agents_are_the_kept_tracks_in_kept_order_then_masked_rows() -> None:
    rng = np.random.default_rng(0)
    st, queries = _tracker_state(rng)
    agents = official_agents(st, queries, NA)
    kept = [2, 0, 6, 8]  # score >= 0.35, highest first, centre in range
    assert agents.slots.tolist() == kept and agents.n == 4
    assert agents.reported.tolist() == sorted(kept, key=lambda s: st.track_ids[s])
    for i, slot in enumerate(kept):
        np.testing.assert_array_equal(agents.queries[i], queries[slot])
        np.testing.assert_array_equal(agents.boxes[i], st.track_boxes[slot])
        assert agents.labels[i] == st.track_labels[slot]
    assert agents.mask.tolist() == [1.0] * 4 + [0.0] * (NA - 4)
    assert not agents.queries[4:].any() and not agents.boxes[4:].any()
    with pytest.raises(ValueError, match="agent rows"):
        official_agents(st, queries, 3)


def test_feed_has_the_spec_inputs_with_the_egos_argmax_class() -> None:
    rng = np.random.default_rng(1)
    st, queries = _tracker_state(rng)
    agents = official_agents(st, queries, NA)
    ins = _feed_inputs(rng)
    feed = official_motion_inputs(agents=agents, **ins)
    assert list(feed) == [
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
    np.testing.assert_array_equal(feed["agent_queries"][0], agents.queries)
    np.testing.assert_array_equal(feed["agent_mask"][0], agents.mask)
    assert feed["agent_labels"].dtype == np.int64 and feed["sdc_label"].dtype == np.int64
    assert feed["sdc_label"].shape == (1, 1)
    assert feed["sdc_label"][0, 0] == int(np.argmax(ins["sdc_cls_logits"]))
    assert feed["sdc_box"].shape == (1, 1, 9) and feed["sdc_query"].shape == (1, 1, D)
    np.testing.assert_array_equal(feed["map_query_pos"], ins["map_query_pos"])
    assert all(v.dtype in (np.float32, np.int64) for v in feed.values())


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

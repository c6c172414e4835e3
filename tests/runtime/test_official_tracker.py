"""The official tracker of ``uniad.runtime.tracker`` against its rule written out per track.

The rule (UniAD ``RuntimeTrackerBase`` with the ``base_e2e`` values and the ``MemoryBank``
save schedule), kept here as a plain per-track loop over ids: a track's miss counter is reset
at score >= 0.4, grows by one at score < 0.35, the track dies at 5 misses; every detection
query with score >= 0.4 is born with the next id in query order; a track saves its memory on
its birth frame and then every 4th frame.
"""

from __future__ import annotations

import numpy as np

from uniad.runtime.stream_state import StreamState
from uniad.runtime.tracker import (
    decode_boxes_official,
    official_counters,
    output_order_official,
    push_memory_where,
    update_tracks_official,
)

ND, NT, D, L = 12, 24, 4, 4
SYM = {"Nt": NT, "D": D, "L": L, "H": 2, "W": 2}


def _state() -> StreamState:
    return StreamState.empty("m", SYM)


class _Reference:
    """The official rule over track ids (no slots, no capacity)."""

    def __init__(self) -> None:
        self.next_id = 0
        self.tracks: dict[int, dict[str, int]] = {}  # id -> misses, period

    def step(self, det_scores: np.ndarray, track_scores: dict[int, float]) -> dict[str, object]:
        for tid, s in track_scores.items():
            t = self.tracks[tid]
            if s >= 0.4:
                t["misses"] = 0
            if s < 0.35:
                t["misses"] += 1
        dead = [tid for tid, t in self.tracks.items() if t["misses"] >= 5]
        for tid in dead:
            del self.tracks[tid]
        born = {}
        for q, s in enumerate(det_scores):
            if s >= 0.4:
                born[self.next_id] = q
                self.tracks[self.next_id] = {"misses": 0, "period": 0}
                self.next_id += 1
        saved = set()
        for tid, t in self.tracks.items():
            if t["period"] == 0:
                saved.add(tid)
                t["period"] = 3
            else:
                t["period"] -= 1
        return {"born": born, "dead": set(dead), "saved": saved}


def test_lifecycle_over_a_sequence_follows_the_official_rule() -> None:
    rng = np.random.default_rng(0)
    st, ref = _state(), _Reference()
    ref.next_id = int(st.next_track_id)  # ids count from the state's counter (0 = free slot)
    labels = np.zeros(ND + NT, np.int64)
    boxes = np.zeros((ND + NT, 9), np.float32)
    n_born = n_dead = n_saved_later = 0
    for frame in range(40):
        det = np.where(rng.random(ND) < 0.05, 0.45, 0.1)  # about 0.6 births a frame
        # slot scores straddle the three bands (< 0.35, [0.35, 0.4), >= 0.4)
        slot = rng.choice([0.2, 0.37, 0.6], size=NT, p=[0.5, 0.2, 0.3])
        scores = np.concatenate([det, slot]).astype(np.float32)
        live_ids = {int(st.track_ids[i]): float(slot[i]) for i in np.flatnonzero(st.track_mask)}
        assert set(live_ids) == set(ref.tracks), frame
        expect = ref.step(det, live_ids)
        src, save = update_tracks_official(st, scores, labels, boxes, ND)
        ids = {int(st.track_ids[i]): i for i in np.flatnonzero(st.track_mask)}
        assert set(ids) == set(ref.tracks), frame
        for tid, q in expect["born"].items():
            assert src[ids[tid]] == q
        misses, period = official_counters(st)
        for tid, i in ids.items():
            assert misses[i] == ref.tracks[tid]["misses"]
            assert period[i] == ref.tracks[tid]["period"]
        assert {int(st.track_ids[i]) for i in np.flatnonzero(save)} == expect["saved"]
        n_born += len(expect["born"])
        n_dead += len(expect["dead"])
        n_saved_later += len(expect["saved"] - set(expect["born"]))
    assert n_born > 10 and n_dead > 3 and n_saved_later > 3  # every rule was exercised
    assert len(ref.tracks) < NT  # the sequence never ran out of slots


def test_a_missed_track_dies_at_the_fifth_miss_and_mid_scores_keep_the_count() -> None:
    st = _state()
    labels = np.zeros(ND + NT, np.int64)
    boxes = np.zeros((ND + NT, 9), np.float32)
    det = np.zeros(ND, np.float32)
    det[3] = 0.9
    src, _ = update_tracks_official(st, np.concatenate([det, np.zeros(NT)]), labels, boxes, ND)
    slot = int(np.flatnonzero(src == 3)[0])
    quiet = np.zeros(ND + NT, np.float32)
    for score, alive, misses in [
        (0.2, True, 1),
        (0.37, True, 1),  # between the thresholds: neither reset nor counted
        (0.2, True, 2),
        (0.2, True, 3),
        (0.2, True, 4),
        (0.2, False, 0),  # the fifth miss
    ]:
        s = quiet.copy()
        s[ND + slot] = score
        update_tracks_official(st, s, labels, boxes, ND)
        assert bool(st.track_mask[slot]) is alive
        assert official_counters(st)[0][slot] == misses


def test_births_beyond_the_capacity_keep_the_best_in_query_order() -> None:
    nt = 4
    st = StreamState.empty("m", {**SYM, "Nt": nt})
    det = np.full(ND, 0.5, np.float32)
    det[[9, 2, 7]] = [0.95, 0.9, 0.8]
    det[[4, 10]] = 0.6  # a tie: the earlier query goes first
    scores = np.concatenate([det, np.zeros(nt, np.float32)])
    src, save = update_tracks_official(
        st, scores, np.zeros(ND + nt, np.int64), np.zeros((ND + nt, 9), np.float32), ND
    )
    np.testing.assert_array_equal(src, [2, 4, 7, 9])  # the best four, slots in query order
    np.testing.assert_array_equal(st.track_ids, 1 + np.arange(nt))
    assert save.all()  # a new track saves on its birth frame


def test_output_order_and_limits() -> None:
    st = _state()
    st.track_mask[:6] = True
    st.track_scores[:6] = [0.5, 0.36, 0.9, 0.34, 0.7, 0.8]
    st.track_boxes[:6, :3] = [[0, 0, 0], [1, 1, 0], [2, 2, 0], [3, 3, 0], [4, 4, 0], [70, 0, 0]]
    # slot 3 is under 0.35, slot 5 outside the post-centre range
    np.testing.assert_array_equal(output_order_official(st), [2, 4, 0, 1])


def test_push_memory_where_appends_only_the_saved_slots() -> None:
    st = _state()
    st.track_mask[:3] = True
    st.memory[:3, -1] = 7.0
    st.memory_mask[:3, -1] = 1.0
    entry = np.full((NT, D), 2.0, np.float32)
    push_memory_where(st, entry, np.array([True, False, True] + [True] * (NT - 3)))
    np.testing.assert_array_equal(st.memory[0, -2:, 0], [7.0, 2.0])
    np.testing.assert_array_equal(st.memory[1, -2:, 0], [0.0, 7.0])  # not saved: unchanged
    np.testing.assert_array_equal(st.memory_mask[2], [0, 0, 1, 1])
    assert not st.memory[3:].any() and not st.memory_mask[3:].any()  # free slots stay empty


def test_decode_boxes_official_is_denormalize_bbox() -> None:
    code = np.array([[1.0, -2.0, 0.5, 1.5, -1.0, 0.2, 0.6, 0.8, 3.0, -4.0]], np.float32)
    want = [1.0, -2.0, -1.0, np.exp(0.5), np.exp(1.5), np.exp(0.2), np.arctan2(0.6, 0.8), 3, -4]
    np.testing.assert_allclose(decode_boxes_official(code)[0], want, rtol=1e-6)

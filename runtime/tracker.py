"""Track lifecycle and memory bank over the fixed track slots (numpy, in place on a state).

Rules (values from ``uniad.conventions``):

- A live slot is *hit* on a frame when its candidate score is >= ``TRACK_OUTPUT_SCORE``; its
  missed time is then 0, otherwise it grows by the time since the previous frame.
- A live slot is kept while it is hit or its missed time is < ``TRACK_MISS_S``; else it is
  freed (id 0, memory cleared).
- Duplicates (not in the official runtime, which relies on the decoder's self-attention
  alone): a hit slot whose centre lies within the duplicate radius of an older hit slot of its
  class (older: a lower id) is the same object tracked twice and is freed now; a detection
  candidate within that radius of a hit slot of its class, or of a candidate born before it in
  this frame, is not born. The radius is ``TRACK_DUPLICATE_M`` (the tracking metric's match
  distance) or the kept box's width where that is smaller: two objects of one class whose
  centres are closer than a box width would overlap (docs/RUNTIME.md, "Track lifecycle").
- Detection candidates with score >= ``TRACK_NEW_SCORE`` take the free slots in descending
  score order (ties by query index), lowest slot index first, each with a new id
  (``next_track_id``, ids never repeat within a stream). When the slots are full, the lowest
  scoring candidates are dropped, so the shapes never change.
- A live slot is reported (and forecast) when its score is >= ``TRACK_OUTPUT_SCORE``.

Symbols: Nd detection queries, Nt slots, Nq = Nd + Nt candidates (detections first).

Models with the official conventions use the official tracker instead
(``update_tracks_official``: UniAD's RuntimeTrackerBase and the MemoryBank's save schedule;
``output_order_official``; ``push_memory_where``).
"""

from __future__ import annotations

import numpy as np

from uniad.conventions import (
    TRACK_DUPLICATE_M,
    TRACK_MISS_S,
    TRACK_NEW_SCORE,
    TRACK_OUTPUT_SCORE,
    BEVGrid,
)
from uniad.runtime.stream_state import StreamState


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty_like(x)
    pos = x >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-x[pos]))
    e = np.exp(x[~pos])
    out[~pos] = e / (1.0 + e)
    return out


def update_tracks(
    state: StreamState,
    scores: np.ndarray,
    labels: np.ndarray,
    boxes: np.ndarray,
    num_det: int,
    dt_s: float,
) -> np.ndarray:
    """Apply the lifecycle for one frame to ``state`` (in place).

    ``scores`` (Nq,), ``labels`` (Nq,) int, ``boxes`` (Nq, 9) are the decoded candidates of the
    ``track`` graph (detection queries first, then the Nt slots); ``dt_s`` is the time since
    the previous frame (0 on a first frame). Returns ``src`` (Nt,) int64: for each slot the
    candidate index whose query / reference point it takes, or -1 for a free slot.
    """
    nt = state.track_mask.shape[0]
    slot_idx = np.arange(nt)
    live = state.track_mask.copy()
    slot_scores = scores[num_det : num_det + nt]
    hit = live & (slot_scores >= TRACK_OUTPUT_SCORE)
    # the same object tracked twice: the younger slot goes (oldest id first)
    order = np.flatnonzero(hit)
    order = order[np.argsort(state.track_ids[order], kind="stable")]
    dup = np.zeros(nt, bool)
    dup[order[_greedy_duplicates(num_det + order, labels, boxes)]] = True
    hit &= ~dup
    missed = np.where(hit, 0.0, state.track_missed_s + dt_s)
    keep = live & ~dup & (hit | (missed < TRACK_MISS_S))

    src = np.where(keep, num_det + slot_idx, -1).astype(np.int64)
    det_scores = scores[:num_det]
    cand = np.flatnonzero(det_scores >= TRACK_NEW_SCORE)
    cand = cand[np.argsort(-det_scores[cand], kind="stable")]
    # an object already tracked (a hit slot) or just born (a better candidate) is not born again
    kept = num_det + order[~dup[order]]
    cand = cand[~_near(cand, kept, labels, boxes).any(axis=1)]
    cand = cand[~_greedy_duplicates(cand, labels, boxes)]
    free = slot_idx[~keep]
    n_new = min(len(cand), len(free))
    born = np.zeros(nt, bool)
    born[free[:n_new]] = True
    src[free[:n_new]] = cand[:n_new]

    changed = (live & ~keep) | born  # slots whose history must be forgotten
    state.memory[changed] = 0.0
    state.memory_mask[changed] = 0.0

    new_ids = state.next_track_id + np.arange(n_new, dtype=np.int64)
    state.next_track_id += n_new
    mask = src >= 0
    state.track_ids = np.where(keep, state.track_ids, 0).astype(np.int64)
    state.track_ids[free[:n_new]] = new_ids
    state.track_missed_s = np.where(keep, missed, 0.0)
    safe = np.where(mask, src, 0)
    state.track_scores = np.where(mask, scores[safe], 0.0).astype(np.float32)
    state.track_labels = np.where(mask, labels[safe], 0).astype(np.int64)
    state.track_boxes = np.where(mask[:, None], boxes[safe], 0.0).astype(np.float32)
    state.track_mask = mask
    return src


def _near(
    cands: np.ndarray, anchors: np.ndarray, labels: np.ndarray, boxes: np.ndarray
) -> np.ndarray:
    """(len(cands), len(anchors)) bool: the candidate lies within the duplicate radius of the
    anchor of its class: ``TRACK_DUPLICATE_M`` or the anchor's box width (a kept track or
    candidate), whichever is smaller."""
    gap = np.linalg.norm(boxes[cands, None, :2] - boxes[None, anchors, :2], axis=2)
    radius = np.minimum(TRACK_DUPLICATE_M, np.maximum(boxes[anchors, 3], 0.0))
    return (gap < radius[None, :]) & (labels[cands, None] == labels[None, anchors])


def _greedy_duplicates(cands: np.ndarray, labels: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(len(cands),) bool: in the given order (first = kept first), each candidate that lies
    within the duplicate radius of an earlier kept one."""
    near = _near(cands, cands, labels, boxes)  # [i, j]: i is near kept j
    later = np.triu(np.ones((len(cands), len(cands)), bool), k=1).T  # [i, j]: j before i
    near &= later
    dup = np.zeros(len(cands), bool)
    for j in np.flatnonzero(near.any(axis=0)):  # only candidates that some later one is near
        if not dup[j]:
            dup |= near[:, j]
    return dup


def output_mask(state: StreamState) -> np.ndarray:
    """(Nt,) bool: live slots whose score is >= ``TRACK_OUTPUT_SCORE`` (reported tracks)."""
    return state.track_mask & (state.track_scores >= TRACK_OUTPUT_SCORE)


def push_memory(state: StreamState, entry: np.ndarray) -> None:
    """Append ``entry`` (Nt, D) as the newest memory of every live slot (oldest drops out)."""
    live = state.track_mask
    state.memory[:, :-1] = state.memory[:, 1:]
    state.memory[:, -1] = entry
    state.memory_mask[:, :-1] = state.memory_mask[:, 1:]
    state.memory_mask[:, -1] = 1.0
    state.memory[~live] = 0.0
    state.memory_mask[~live] = 0.0


def compensate_refs(
    ref: np.ndarray,
    prev2curr: np.ndarray,
    grid: BEVGrid,
    z_range: tuple[float, float],
    velocity: np.ndarray | None = None,
    dt_s: float = 0.0,
) -> np.ndarray:
    """Move reference points (Nt, 3) in [0, 1] from the previous into the current ego frame.

    x, y are normalised over the grid extent and z over ``z_range``; the result is clipped
    to [0, 1] (a point that left the grid stays on its border). With ``velocity`` (Nt, 2) m/s
    in the previous ego frame, each point first moves by ``velocity * dt_s`` (the official
    ``velo_update``).
    """
    ref = np.asarray(ref, dtype=np.float64)
    xy = grid.denormalize(ref[:, :2])
    z0, z1 = z_range
    z = ref[:, 2] * (z1 - z0) + z0
    if velocity is not None:
        xy = xy + np.asarray(velocity, dtype=np.float64).reshape(-1, 2) * dt_s
    p = np.concatenate([xy, z[:, None]], axis=1) @ prev2curr[:3, :3].T + prev2curr[:3, 3]
    out = np.concatenate([grid.normalize(p[:, :2]), ((p[:, 2] - z0) / (z1 - z0))[:, None]], 1)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


# --- the official UniAD tracker (``conventions: official``) ------------------------------------
#: RuntimeTrackerBase of the official ``base_e2e`` config: a track's miss counter is reset where
#: its score is >= OFFICIAL_SCORE_THRESH (also the birth score), grows by one where the score is
#: < OFFICIAL_FILTER_SCORE_THRESH, and the track dies when it reaches OFFICIAL_MISS_TOLERANCE
OFFICIAL_SCORE_THRESH = 0.4
OFFICIAL_FILTER_SCORE_THRESH = 0.35
OFFICIAL_MISS_TOLERANCE = 5
#: the official MemoryBank saves a track's embedding when its save period is 0, then waits this
#: many frames (``save_period = 3``: every 4th frame, starting on the frame of birth)
OFFICIAL_SAVE_PERIOD = 3
#: the official track coder's output limits: at most OFFICIAL_MAX_OUTPUT tracks (highest scores)
#: whose centre lies in OFFICIAL_POST_CENTER_RANGE (x, y, z min, then max; LiDAR frame, metres)
OFFICIAL_MAX_OUTPUT = 300
OFFICIAL_POST_CENTER_RANGE = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)
#: ``track_missed_s`` of an official model packs two counters per slot:
#: misses * _PACK + save period (both small integers, exact in float64)
_PACK = OFFICIAL_SAVE_PERIOD + 1


def decode_boxes_official(code: np.ndarray) -> np.ndarray:
    """(N, 10) official box code (x, y, log w, log l, z, log h, sin, cos, vx, vy; metres, LiDAR
    frame) -> (N, 9) (x, y, z, w, l, h, yaw, vx, vy) float32, the official ``denormalize_bbox``
    (no clipping of the log sizes)."""
    c = np.asarray(code, dtype=np.float32).reshape(-1, 10)
    with np.errstate(over="ignore"):
        size = np.exp(c[:, [2, 3, 5]])
    yaw = np.arctan2(c[:, 6], c[:, 7])
    out = np.concatenate([c[:, 0:2], c[:, 4:5], size, yaw[:, None], c[:, 8:10]], axis=1)
    return out.astype(np.float32)


def official_counters(state: StreamState) -> tuple[np.ndarray, np.ndarray]:
    """(misses, save_period), each (Nt,) int64, of an official model's slots (packed in
    ``state.track_missed_s``)."""
    v = np.rint(state.track_missed_s).astype(np.int64)
    return v // _PACK, v % _PACK


def update_tracks_official(
    state: StreamState,
    scores: np.ndarray,
    labels: np.ndarray,
    boxes: np.ndarray,
    num_det: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The official RuntimeTrackerBase and the MemoryBank's save schedule for one frame, on
    ``state`` (in place).

    Args:
        state: the stream state; its live slots are the official active tracks (obj_idx >= 0,
            including those missed fewer than OFFICIAL_MISS_TOLERANCE frames).
        scores: (Nq,) max-sigmoid scores of the ``track`` graph's candidates (detection
            queries first, then the Nt slots); labels (Nq,) int; boxes (Nq, 9)
            ``decode_boxes_official`` (LiDAR frame).
        num_det: Nd.

    Rules (each as the official code orders them): a live slot's miss counter is reset where
    its score is >= OFFICIAL_SCORE_THRESH and grows by one where it is <
    OFFICIAL_FILTER_SCORE_THRESH; at OFFICIAL_MISS_TOLERANCE misses the track dies. Every
    detection query with score >= OFFICIAL_SCORE_THRESH is born with the next id, in query
    order. When the births exceed the free slots (the official tracker has no limit), the
    lowest-scoring births (ties: the later query) are dropped. A track saves its memory entry
    on the frame its save period is 0 (its birth frame, then every OFFICIAL_SAVE_PERIOD + 1
    frames).

    Returns:
        src (Nt,) int64: the candidate each slot takes (-1: free);
        save (Nt,) bool: the slots whose memory entry of this frame is appended.
    """
    nt = state.track_mask.shape[0]
    slot_idx = np.arange(nt)
    live = state.track_mask.copy()
    misses, period = official_counters(state)
    slot_scores = scores[num_det : num_det + nt]
    misses = np.where(live & (slot_scores >= OFFICIAL_SCORE_THRESH), 0, misses)
    low = live & (slot_scores < OFFICIAL_FILTER_SCORE_THRESH)
    misses = np.where(low, misses + 1, misses)
    keep = live & (misses < OFFICIAL_MISS_TOLERANCE)

    src = np.where(keep, num_det + slot_idx, -1).astype(np.int64)
    det_scores = scores[:num_det]
    cand = np.flatnonzero(det_scores >= OFFICIAL_SCORE_THRESH)  # query order
    free = slot_idx[~keep]
    if len(cand) > len(free):  # over capacity: the best births, still in query order
        best = np.argsort(-det_scores[cand], kind="stable")[: len(free)]
        cand = np.sort(cand[best])
    n_new = len(cand)
    born = free[:n_new]
    src[born] = cand

    state.memory[born] = 0.0
    state.memory_mask[born] = 0.0
    state.memory[live & ~keep] = 0.0
    state.memory_mask[live & ~keep] = 0.0
    misses = np.where(keep, misses, 0)
    period = np.where(keep, period, 0)  # a new track saves on its birth frame
    mask = src >= 0
    safe = np.where(mask, src, 0)
    save = mask & (period == 0) & (scores[safe] > 0.0)
    period = np.where(period > 0, period - 1, period)
    period = np.where(save, OFFICIAL_SAVE_PERIOD, period)

    state.track_ids = np.where(keep, state.track_ids, 0).astype(np.int64)
    state.track_ids[born] = state.next_track_id + np.arange(n_new, dtype=np.int64)
    state.next_track_id += n_new
    state.track_missed_s = np.where(mask, misses * _PACK + period, 0).astype(np.float64)
    state.track_scores = np.where(mask, scores[safe], 0.0).astype(np.float32)
    state.track_labels = np.where(mask, labels[safe], 0).astype(np.int64)
    state.track_boxes = np.where(mask[:, None], boxes[safe], 0.0).astype(np.float32)
    state.track_mask = mask
    return src, save


def output_order_official(state: StreamState) -> np.ndarray:
    """Slot indices of the tracks an official model reports, in the official order: live
    slots with score >= OFFICIAL_FILTER_SCORE_THRESH, highest score first (ties: lower slot),
    at most OFFICIAL_MAX_OUTPUT, whose box centre lies in OFFICIAL_POST_CENTER_RANGE."""
    sel = np.flatnonzero(state.track_mask & (state.track_scores >= OFFICIAL_FILTER_SCORE_THRESH))
    sel = sel[np.argsort(-state.track_scores[sel], kind="stable")][:OFFICIAL_MAX_OUTPUT]
    lo = np.asarray(OFFICIAL_POST_CENTER_RANGE[:3], np.float32)
    hi = np.asarray(OFFICIAL_POST_CENTER_RANGE[3:], np.float32)
    c = state.track_boxes[sel, :3]
    return sel[((c >= lo) & (c <= hi)).all(axis=1)]


def push_memory_where(state: StreamState, entry: np.ndarray, save: np.ndarray) -> None:
    """Append ``entry`` (Nt, D) as the newest memory of the slots where ``save`` (Nt,) bool
    (the official MemoryBank's schedule); other slots keep theirs, free slots are cleared."""
    s = save & state.track_mask
    state.memory[s, :-1] = state.memory[s, 1:]
    state.memory[s, -1] = entry[s]
    state.memory_mask[s, :-1] = state.memory_mask[s, 1:]
    state.memory_mask[s, -1] = 1.0
    state.memory[~state.track_mask] = 0.0
    state.memory_mask[~state.track_mask] = 0.0

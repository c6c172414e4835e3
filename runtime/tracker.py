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

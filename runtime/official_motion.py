"""The ``motion`` graph of an official-conventions model: its inputs from the tracker state and
the decode of its outputs into the official ``traj`` / ``traj_scores`` (torch-free).

The official ``MotionHead.forward_test`` forecasts the kept tracks (the tracker's reported
tracks, in the reported order) and the ego, appended as the last row. The graph
(``uniad.graph_spec.official_motion_graph``) has Na agent rows and the ego row Na: the kept
tracks go to rows 0..n-1 in kept order (``official_agents``, also the occupancy graph's rows),
rows n..Na-1 are masked (never attended; their outputs
are meaningless). Every agent row depends only on the attended rows, so the rows beyond n change
nothing.

The official outputs, per row and mode: ``traj`` (K, T, 5) = x, y offsets from the agent's box
centre (LiDAR-frame axes, metres, cumulative over the T steps of 0.5 s), sigma x, sigma y
(metres) and rho of a bivariate Gaussian; ``traj_scores`` (K,) log-probabilities of the modes
(log-softmax). Absolute LiDAR-frame positions are the offsets plus the box centre
(``absolute_xy``); ``uniad.runtime.official_frame`` takes them to the ego frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uniad.runtime.decode import Agents
from uniad.runtime.stream_state import StreamState
from uniad.runtime.tracker import output_order_official, sigmoid

F32 = np.float32


def sdc_label(sdc_cls_logits: np.ndarray) -> int:
    """The ego query's predicted class: argmax of its class scores (the official track coder's
    label, which picks the ego's anchor group), from the ``track`` graph's ``sdc_cls_logits``
    (..., C)."""
    logits = np.asarray(sdc_cls_logits).reshape(-1)
    if logits.size == 0:
        raise ValueError("sdc_cls_logits is empty; pass the track graph's (1, 1, C) output")
    return int(np.argmax(sigmoid(logits)))


def official_agents(state: StreamState, agent_queries: np.ndarray, num_agents: int) -> Agents:
    """The motion / occupancy rows of an official model: the kept tracks
    (``uniad.runtime.tracker.output_order_official``) in kept order in rows 0..n-1, the other
    rows zero and masked.

    Args:
        state: the stream state after the official tracker of this frame.
        agent_queries: (Nt, D) the slots' decoder output embeddings (before the memory bank;
            ``Tracked.agent_queries`` of an official model).
        num_agents: Na, the graphs' agent rows.

    Returns:
        ``Agents`` with ``slots`` the kept slots in kept order (not ascending), ``reported``
        the same slots ordered by track id.
    """
    kept = output_order_official(state)
    n = int(kept.size)
    if n > num_agents:
        raise ValueError(
            f"{n} kept tracks but the motion graph has {num_agents} agent rows; export with "
            f"motion.max_agents (or track.track_capacity) >= {n}"
        )
    q = np.asarray(agent_queries, F32)
    queries = np.zeros((num_agents, q.shape[-1]), F32)
    boxes = np.zeros((num_agents, 9), F32)
    labels = np.zeros((num_agents,), np.int64)
    mask = np.zeros((num_agents,), F32)
    queries[:n] = q[kept]
    boxes[:n] = state.track_boxes[kept]
    labels[:n] = state.track_labels[kept]
    mask[:n] = 1.0
    reported = kept[np.argsort(state.track_ids[kept], kind="stable")]
    return Agents(kept, queries, boxes, labels, mask, reported)


def official_motion_inputs(
    *,
    bev: np.ndarray,
    agents: Agents,
    sdc_query: np.ndarray,
    sdc_box: np.ndarray,
    sdc_cls_logits: np.ndarray,
    map_queries: np.ndarray,
    map_query_pos: np.ndarray,
) -> dict[str, np.ndarray]:
    """The official ``motion`` graph's feed.

    Args:
        bev: (1, H*W, D) the ``bev_encoder`` output.
        agents: ``official_agents`` of this frame (Na rows).
        sdc_query: (1, 1, D) the ``track`` graph's ``sdc_query``; sdc_box (1, 9) or (9,) its
            decoded box (``decode_boxes_official``); sdc_cls_logits (1, 1, C) its class logits.
        map_queries, map_query_pos: (1, M, D) the ``map`` graph's outputs.

    Returns:
        ``{input name: array}`` for every input of the spec, in spec order.
    """
    d = agents.queries.shape[-1]
    return {
        "bev": np.asarray(bev, F32),
        "agent_queries": agents.queries[None].astype(F32),
        "agent_boxes": agents.boxes[None].astype(F32),
        "agent_labels": agents.labels[None].astype(np.int64),
        "agent_mask": agents.mask[None].astype(F32),
        "sdc_query": np.asarray(sdc_query, F32).reshape(1, 1, d),
        "sdc_box": np.asarray(sdc_box, F32).reshape(1, 1, 9),
        "sdc_label": np.array([[sdc_label(sdc_cls_logits)]], np.int64),
        "map_queries": np.asarray(map_queries, F32),
        "map_query_pos": np.asarray(map_query_pos, F32),
    }


def decode_official_motion(outputs: dict[str, Any], n: int) -> dict[str, np.ndarray]:
    """The official ``traj`` and ``traj_scores`` of a frame from the graph's outputs.

    Args:
        outputs: the ``motion`` graph's outputs: ``traj`` (1, Na+1, K, T, 5), ``traj_scores``
            (1, Na+1, K), ``motion_queries`` (1, Na+1, K, D).
        n: the number of kept tracks (graph rows 0..n-1, ``official_agents``).

    Returns:
        ``traj`` (n+1, K, T, 5) float32 and ``traj_scores`` (n+1, K) float32: the kept tracks
        in kept order, then the ego (the official rows); ``sdc_motion_queries`` (1, K, D) the
        ego row's last-layer queries (the planner's ``sdc_motion_queries``).
    """
    traj = np.asarray(outputs["traj"])
    scores = np.asarray(outputs["traj_scores"])
    if traj.ndim != 5 or traj.shape[0] != 1 or traj.shape[-1] != 5:
        raise ValueError(f"traj must be (1, Na+1, K, T, 5), got {traj.shape}")
    na = traj.shape[1] - 1
    if not 0 <= n <= na:
        raise ValueError(f"n = {n} kept tracks does not fit the graph's {na} agent rows")
    rows = np.concatenate([np.arange(n), [na]])
    out = {
        "traj": traj[0, rows].astype(F32),
        "traj_scores": scores[0, rows].astype(F32),
    }
    if "motion_queries" in outputs:
        out["sdc_motion_queries"] = np.asarray(outputs["motion_queries"])[:, na].astype(F32)
    return out


def absolute_xy(traj: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N, K, T, 2) float64 absolute LiDAR-frame positions of decoded trajectories ``traj``
    (N, K, T, >=2) whose rows have box centres ``centres`` (N, >=2) (kept boxes, then the ego
    box)."""
    t = np.asarray(traj, np.float64)
    c = np.asarray(centres, np.float64)
    if c.shape[0] != t.shape[0]:
        raise ValueError(f"{t.shape[0]} trajectory rows but {c.shape[0]} centres")
    return t[..., :2] + c[:, None, None, :2]


def mode_probabilities(traj_scores: np.ndarray) -> np.ndarray:
    """(N, K) mode probabilities of the official log-softmax ``traj_scores`` (N, K)."""
    return np.exp(np.asarray(traj_scores, np.float64))

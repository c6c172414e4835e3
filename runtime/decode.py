"""Decoding the graphs' outputs in numpy, apart from building the result message (as
openpilot's modeld keeps ``parse_model_outputs`` apart from ``fill_model_msg``).

What tracking hands on (``Tracked``), the agents that motion and occupancy take (``Agents``,
``select_agents``), the map queries' classes and which are kept and attended
(``MapDecoded``, ``decode_map``), the merged occupancy (``merge_occupancy``) and the map's
masks (``map_masks``). Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uniad.runtime.manifest import RuntimeSettings
from uniad.runtime.stream_state import StreamState
from uniad.runtime.tracker import output_mask, sigmoid

F32 = np.float32


@dataclass
class Tracked:
    """What tracking hands on: the track graph's ego outputs and the track_update outputs.

    ``sdc_query`` (1, 1, D) the ego query; ``sdc_box`` (1, 9) its decoded box;
    ``agent_queries`` (Nt, D) the updated track queries Q_A of every slot;
    ``sdc_cls_logits`` (1, 1, C) the ego query's class logits (official-conventions models:
    its predicted class picks its motion anchors), else None.
    """

    sdc_query: np.ndarray
    sdc_box: np.ndarray
    agent_queries: np.ndarray
    sdc_cls_logits: np.ndarray | None = None


@dataclass
class Agents:
    """The reported tracks, padded to the graphs' ``Na`` rows (motion and occupancy inputs).

    ``slots`` (n,) the state slots of the n agents (ascending); ``queries`` (Na, D),
    ``boxes`` (Na, 9), ``labels`` (Na,) int64, ``mask`` (Na,) 1.0 for the first n rows;
    ``reported`` the slots of every reported track, ordered by track id.
    """

    slots: np.ndarray
    queries: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    mask: np.ndarray
    reported: np.ndarray

    @property
    def n(self) -> int:
        return len(self.slots)


@dataclass
class MapDecoded:
    """The map graph's outputs with, per thing query, its best class and score, whether the
    result's map keeps it (``keep``) and whether motion attends to it (``attend``)."""

    outputs: dict[str, np.ndarray]
    labels: np.ndarray
    scores: np.ndarray
    keep: np.ndarray
    attend: np.ndarray


def select_agents(state: StreamState, agent_queries: np.ndarray, na: int, d: int) -> Agents:
    """The reported tracks of ``state`` (``tracker.output_mask``) as the motion / occupancy
    rows: the top-``na`` by score when there are more (ascending slots)."""
    out = output_mask(state)
    reported = np.flatnonzero(out)
    reported = reported[np.argsort(state.track_ids[reported], kind="stable")]  # by id
    slots = np.flatnonzero(out)
    if len(slots) > na:
        order = np.argsort(-state.track_scores[slots], kind="stable")[:na]
        slots = np.sort(slots[order])
    n = len(slots)
    queries = np.zeros((na, d), F32)
    queries[:n] = agent_queries[slots]
    boxes = np.zeros((na, 9), F32)
    boxes[:n] = state.track_boxes[slots]
    labels = np.zeros((na,), np.int64)
    labels[:n] = state.track_labels[slots]
    mask = np.zeros((na,), F32)
    mask[:n] = 1.0
    return Agents(slots, queries, boxes, labels, mask, reported)


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Softmax in float64 (the motion modes' probabilities)."""
    z = np.asarray(x, dtype=np.float64)
    z = z - z.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=axis, keepdims=True)


def decode_map(mp: dict[str, np.ndarray], settings: RuntimeSettings) -> MapDecoded:
    """Best class and score per thing query; which the result's map keeps and which motion
    attends (the manifest's ``map_query_score`` and ``motion_map_score``)."""
    probs = sigmoid(mp["map_cls_logits"][0])  # (M, MC)
    scores = probs.max(axis=1)
    labels = probs.argmax(axis=1)
    keep = scores >= settings.map_query_scores[labels]
    attend = scores >= settings.motion_map_score
    return MapDecoded(mp, labels, scores, keep, attend)


def merge_occupancy(occ_logits: np.ndarray, n: int, settings: RuntimeSettings) -> np.ndarray:
    """``occ_logits`` (Na, T_o, H, W) of the agents -> (T_o, H, W) bool: a cell of step t is
    occupied when one of the first ``n`` (real) agents' logits passes that step's threshold."""
    return (occ_logits[:n] > settings.occ_logit_threshold).any(axis=0)


def map_masks(mp: MapDecoded, settings: RuntimeSettings) -> tuple[np.ndarray, np.ndarray]:
    """(thing masks (N, Hm, Wm) bool of the N kept thing queries, stuff masks (S, Hm, Wm)
    bool) at the manifest's per-class mask thresholds."""
    keep, labels = mp.keep, mp.labels
    cut = settings.map_mask_logits[labels[keep]][:, None, None]
    things = mp.outputs["map_thing_masks"][0][keep] > cut
    stuff = mp.outputs["map_stuff_masks"][0] > settings.map_stuff_logit
    return things, stuff

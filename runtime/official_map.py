"""The ``map`` graph of an official-conventions model: the decode of its outputs into what the
official ``PansegformerHead.get_bboxes`` returns (torch-free).

The graph (``uniad.graph_spec.official_map_graph``, ``MapFormer.forward_official``) gives the
location decoder's class logits and boxes of the M thing queries, the K best (query, class)
pairs by sigmoid score (``map_thing_index`` = query * MC + class, best first, as the official
top-k) and the ReLU mask scores of those K pairs and of the stuff query (drivable area), on the
H x W BEV grid of the official model's LiDAR frame (row = y, column = x). ``decode_official_map``
then does what the official ``get_bboxes`` does after its mask heads:

1. boxes of the K pairs: (cx, cy, w, h) -> (x1, y1, x2, y2) in cells (x times W, y times H),
   clamped to the grid, with the pair's score as a fifth column;
2. a mask is its score > 0.5 (raw: the masks end in a ReLU, no sigmoid); ``drivable`` is the
   stuff mask's;
3. each pair's score times the square of its mask's mean score over the mask's cells
   (sum / (cells + 1)); the pairs sorted by it, best first;
4. the panoptic merge in that order: a pair is skipped below ``QUALITY_THINGS`` (0.1), when its
   mask is empty or more than ``OVERLAP_THINGS`` (0.4) of it already taken; the free cells of
   its mask then get its label (``panoptic[..., 0]``), a running id from 1 (``panoptic[..., 1]``),
   ``lane[label] = 1`` and ``lane_score[label]`` = its mask score. As in the official code a
   cell is "taken" where ``panoptic[..., 0] > 0``, so cells of class 0 (divider) stay free for
   later pairs.

Classes in the official order (``OFFICIAL_MAP_THING_CLASSES``): 0 divider, 1 ped_crossing,
2 contours (road boundary). ``project_labels`` maps them to ``MAP_THING_CLASSES``.

The official ``torch.sort`` orders equal scores in no defined order; here equal scores keep the
top-k order (a stable sort). Equal scores are in practice those of pairs whose mask has no cell
above 0.5 (score 0, skipped by the merge): ``bbox``, ``labels`` and ``segm`` may then list those
rows in another order than the official run, and nothing else differs.

The official motion head takes, from the seg result, the last decoder layer's queries of all M
thing queries and their learned positions: the graph's ``map_queries`` and ``map_query_pos``
as they are (no mask, no selection).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from uniad.conventions import MAP_THING_CLASSES

F32 = np.float32

#: The official seg head's thing classes, in its label order.
OFFICIAL_MAP_THING_CLASSES: tuple[str, ...] = ("lane_divider", "ped_crossing", "road_boundary")
#: Official ``PansegformerHead`` thresholds (``quality_threshold_things`` is set to 0.1 in its
#: constructor, whatever the config says; ``overlap_threshold_things`` 0.4).
QUALITY_THINGS = 0.1
OVERLAP_THINGS = 0.4
#: A mask cell is on where its ReLU score exceeds this.
MASK_THRESHOLD = 0.5


def project_labels(labels: np.ndarray) -> np.ndarray:
    """Official thing labels (0 divider, 1 ped_crossing, 2 contours) -> indices into
    ``MAP_THING_CLASSES`` (int64, same shape)."""
    lut = np.array([MAP_THING_CLASSES.index(c) for c in OFFICIAL_MAP_THING_CLASSES], np.int64)
    labels = np.asarray(labels, np.int64)
    if labels.size and (labels.min() < 0 or labels.max() >= len(lut)):
        raise ValueError(
            f"official map labels must be in 0..{len(lut) - 1}, got {labels.min()}..{labels.max()}"
        )
    return lut[labels]


def _output(outputs: Mapping[str, Any], name: str) -> np.ndarray:
    if name not in outputs:
        raise KeyError(
            f"the map graph outputs lack {name!r} (have {sorted(outputs)}); an official model's "
            "map graph is exported from a config with conventions 'official'"
        )
    return np.asarray(outputs[name])


def thing_boxes(boxes: np.ndarray, grid_hw: tuple[int, int]) -> np.ndarray:
    """Normalised (cx, cy, w, h) (N, 4) -> (x1, y1, x2, y2) (N, 4) float32 in grid cells
    (x times W, y times H), clamped to [0, W] and [0, H] (the official ``_get_bboxes_single``
    with ``img_shape`` the BEV canvas)."""
    b = np.asarray(boxes, F32).reshape(-1, 4)
    h, w = grid_hw
    c, half = b[:, :2], b[:, 2:] * F32(0.5)
    xyxy = np.concatenate([c - half, c + half], axis=1)
    xyxy[:, 0::2] = np.clip(xyxy[:, 0::2] * F32(w), 0, w)
    xyxy[:, 1::2] = np.clip(xyxy[:, 1::2] * F32(h), 0, h)
    return xyxy.astype(F32)


def decode_official_map(outputs: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The official ``get_bboxes`` result from the map graph's outputs (batch 1).

    Args:
        outputs: the graph outputs by name: ``map_cls_logits`` (1, M, MC), ``map_boxes``
            (1, M, 4), ``map_thing_index`` (1, K) int64, ``map_thing_scores`` (1, K),
            ``map_thing_masks`` (1, K, H, W), ``map_stuff_masks`` (1, S, H, W).

    Returns (the official keys; N = min(K, 100) things):
        ``bbox`` (N, 5) float32 x1, y1, x2, y2 (cells) and the merged score, best first;
        ``labels`` (N,) int64 official classes; ``segm`` (N, H, W) bool their masks;
        ``panoptic`` (H, W, 2) int64 label and instance id (0: none) per cell;
        ``drivable`` (H, W) bool; ``score_list`` (K + S, H, W) float32 the mask scores in
        top-k order, then the stuff masks; ``lane`` (MC, H, W) int64 0 / 1 per class;
        ``lane_score`` (MC, H, W) float32; ``stuff_score_list`` (0,) float32 (no stuff
        labels among the things, as in the official head).
    """
    logits = _output(outputs, "map_cls_logits")
    mc = logits.shape[-1]
    boxes = _output(outputs, "map_boxes").reshape(-1, 4)
    index = _output(outputs, "map_thing_index").reshape(-1).astype(np.int64)
    scores = _output(outputs, "map_thing_scores").reshape(-1).astype(F32)
    tm = _output(outputs, "map_thing_masks")
    sm = _output(outputs, "map_stuff_masks")
    k, h, w = tm.shape[-3:]
    masks = tm.reshape(k, h, w).astype(F32)
    stuff = sm.reshape(-1, h, w).astype(F32)
    if len(index) != k or len(scores) != k:
        raise ValueError(
            f"map_thing_index has {len(index)} and map_thing_scores {len(scores)} entries for "
            f"{k} thing masks; they must match"
        )
    if k and (index.min() < 0 or index.max() >= boxes.shape[0] * mc):
        raise ValueError(f"map_thing_index must be in 0..{boxes.shape[0] * mc - 1}")
    labels = index % mc
    bbox = np.concatenate([thing_boxes(boxes[index // mc], (h, w)), scores[:, None]], axis=1)

    seg = masks > MASK_THRESHOLD
    cells = seg.sum(axis=(1, 2)).astype(F32) + F32(1)
    seg_scores = (masks * seg).sum(axis=(1, 2), dtype=F32) / cells
    merged = (scores * seg_scores * seg_scores).astype(F32)
    order = np.argsort(-merged, kind="stable")
    merged, labels, seg, masks_s = merged[order], labels[order], seg[order], masks[order]
    bbox = bbox[order]
    bbox[:, -1] = merged

    panoptic = np.zeros((2, h, w), np.int64)
    lane = np.zeros((mc, h, w), np.int64)
    lane_score = np.zeros((mc, h, w), F32)
    next_id = 1
    for i in range(k):
        if merged[i] < F32(QUALITY_THINGS):  # float32, as torch compares a float32 score
            continue
        m = seg[i]
        area = int(m.sum())
        overlap = int((m & (panoptic[0] > 0)).sum())
        if area == 0 or overlap / area > OVERLAP_THINGS:
            continue
        if overlap > 0:
            m = m & (panoptic[0] == 0)
        label = int(labels[i])
        panoptic[0, m] = label
        lane[label, m] = 1
        lane_score[label, m] = masks_s[i][m]
        panoptic[1, m] = next_id
        next_id += 1
    n = min(k, 100)
    return {
        "bbox": bbox[:n].astype(F32),
        "segm": seg[:n],
        "labels": labels[:n].astype(np.int64),
        "panoptic": panoptic.transpose(1, 2, 0).copy(),
        "drivable": stuff[-1] > MASK_THRESHOLD,
        "score_list": np.concatenate([masks, stuff], axis=0),
        "lane": lane,
        "lane_score": lane_score,
        "stuff_score_list": np.zeros((0,), F32),
    }


def motion_map_inputs(outputs: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """What the official motion head takes from the seg result: ``map_queries`` (1, M, D), the
    last decoder layer's queries of all M thing queries, and ``map_query_pos`` (1, M, D), their
    learned positions (float32, unchanged)."""
    return (
        _output(outputs, "map_queries").astype(F32),
        _output(outputs, "map_query_pos").astype(F32),
    )

"""The stages of ``Runtime.step`` that an official-conventions model runs in its own way.

``Runtime.step`` (``uniad.runtime.orchestrator``) is the same sequence for every model:
prepare, ``bev_encoder``, ``track``, the heads, the result. Where an official model differs,
the orchestrator calls these functions:

- ``official_can_bus`` (in ``prepare``): the official 18-value ``can_bus`` (``uniad.official``:
  the frame's CAN signals where it sent them, else signals from the poses by backward
  differences; then ``forward_test``'s deltas) and the BEV alignment of the previous BEV;
- ``official_track`` (after the ``track`` graph): the official lifecycle
  (``tracker.update_tracks_official``), then ``track_update`` with the memory appended on the
  official save schedule;
- ``official_result`` (after ``uniad.runtime.official_heads.official_heads``): the result in
  the API's ego frame, turned from the model's LiDAR frame with the stream's extrinsic.

Torch-free (numpy only).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from uniad.conventions import COMMANDS, BEVGrid
from uniad.official import bev_alignment, can_bus_delta, can_bus_raw, motion_signals_step
from uniad.runtime.backend import RunGraph
from uniad.runtime.decode import Tracked
from uniad.runtime.official_frame import boxes_to_ego
from uniad.runtime.official_heads import (
    OfficialHeads,
    forecasts_ego,
    map_ego,
    occupancy_ego,
    plan_ego,
)
from uniad.runtime.result import tracks_json
from uniad.runtime.stream_state import StreamState
from uniad.runtime.tracker import (
    decode_boxes_official,
    output_order_official,
    push_memory_where,
    sigmoid,
    update_tracks_official,
)

F32 = np.float32
Trace = dict[str, dict[str, dict[str, np.ndarray]]]


def official_can_bus(
    new: StreamState,
    ego2global: np.ndarray,
    pos: np.ndarray,
    quat: np.ndarray,
    dt: float,
    signals: Mapping[str, np.ndarray] | None,
    grid: BEVGrid,
    bev_hw: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """``(can_bus (18,), bev_shift)`` of this frame; updates ``new.official_prev`` (the
    previous position, yaw and velocity that the next frame's deltas start from).

    ``signals``: the frame's ``velocity`` / ``acceleration`` / ``rotation_rate`` (ego frame),
    or None to estimate them from ``new.prev_ego2global`` and ``ego2global`` over ``dt`` s."""
    op = new.official_prev
    prev_pose = new.prev_ego2global
    prev_vel = op[4:7].copy() if op[7] else None
    sig = signals or motion_signals_step(ego2global, prev_pose, dt, prev_vel)
    raw = can_bus_raw(pos, quat, sig["velocity"], sig["acceleration"], sig["rotation_rate"])
    can, prev_pos, prev_angle = can_bus_delta(raw, op[0:3], float(op[3]))
    op[0:3], op[3] = prev_pos, prev_angle
    op[4:7], op[7] = sig["velocity"], 1.0 if prev_pose is not None else 0.0
    align = bev_alignment(can, (grid.x_max - grid.x_min) / grid.nx, bev_hw)
    return can, align


def official_track(
    new: StreamState,
    tr: dict[str, np.ndarray],
    num_detections: int,
    run: RunGraph,
    timing: dict[str, float],
    trace: Trace | None,
) -> Tracked:
    """The official tracker on the ``track`` graph's outputs ``tr``, then ``track_update``
    (through ``run``: memory bank, QIM on the slots' input content queries); updates the slots
    of ``new``. Motion and occupancy take the decoder output embeddings selected before the
    memory bank (official ``select_active_track_query``). With ``trace``, the lifecycle's
    outputs go to ``trace["tracker"]`` under the official key names."""
    t0 = time.perf_counter()
    nd = num_detections
    was_live = new.track_mask.copy()
    probs = sigmoid(tr["cls_logits"][0])  # (Nq, C)
    scores = probs.max(axis=1).astype(F32)
    labels = probs.argmax(axis=1).astype(np.int64)
    boxes = decode_boxes_official(tr["box_code"][0])  # (Nq, 9) LiDAR frame
    src, save = update_tracks_official(new, scores, labels, boxes, nd)
    live = new.track_mask
    safe = np.where(live, src, 0)

    def pick(name: str) -> np.ndarray:
        return np.where(live[:, None], tr[name][0][safe], 0.0).astype(F32)

    qf, qp, qc = pick("query_feat"), pick("query_pos"), pick("query_content")
    new.track_ref = pick("ref_points")
    timing["lifecycle"] = round((time.perf_counter() - t0) * 1000.0, 3)
    if trace is not None:
        sdc_score = sigmoid(tr["sdc_cls_logits"][0, 0]).max()
        kept = output_order_official(new)
        trace["tracker"] = {
            "inputs": {},
            "outputs": {
                # every query the official decoder sees: detections, ego, active tracks
                "scores_all": np.concatenate(
                    [scores[:nd], [sdc_score], scores[nd:][was_live]]
                ).astype(F32),
                "kept_slots": kept,
                "kept_boxes_3d": new.track_boxes[kept],
                "kept_scores_3d": new.track_scores[kept],
                "kept_labels_3d": new.track_labels[kept],
                "kept_track_scores": new.track_scores[kept],
                "kept_track_ids": new.track_ids[kept],
                "sdc_boxes_3d": decode_boxes_official(tr["sdc_box_code"][0]),
                "sdc_scores_3d": np.array([sdc_score], F32),
            },
        }
    tu = run(
        "track_update",
        {
            "query_feat": qf[None],
            "query_pos": qp[None],
            "query_content": qc[None],
            "track_mask": live[None].astype(F32),
            "memory": new.memory[None],
            "memory_mask": new.memory_mask[None],
        },
    )
    push_memory_where(new, tu["memory_entry"][0], save)
    new.track_query = np.where(live[:, None], tu["next_track_query"][0], 0.0).astype(F32)
    sdc_box = decode_boxes_official(tr["sdc_box_code"][0])  # (1, 9)
    return Tracked(tr["sdc_query"], sdc_box, qf, tr["sdc_cls_logits"])


def official_result(
    header: dict[str, Any],
    heads: OfficialHeads,
    new: StreamState,
    lidar2ego: np.ndarray,
    grid: BEVGrid,
    command: int,
    include_map: bool,
    include_occupancy: bool,
) -> dict[str, Any]:
    """The result dict (docs/ARCHITECTURE.md, ego frame) of an official model's frame:
    ``header`` (``Runtime._result_header``) then the tracks, forecasts, occupancy, map and plan
    of ``heads`` turned from the LiDAR frame with ``lidar2ego`` (4, 4)."""
    out = heads.agents.reported
    plan_raw, plan = plan_ego(heads, lidar2ego)
    return {
        **header,
        "tracks": tracks_json(
            new.track_ids[out],
            new.track_labels[out],
            new.track_scores[out],
            boxes_to_ego(new.track_boxes[out], lidar2ego),
        ),
        "forecasts": forecasts_ego(heads, new, lidar2ego),
        "occupancy": occupancy_ego(heads, lidar2ego) if include_occupancy else None,
        "map": map_ego(heads, grid, lidar2ego) if include_map else None,
        "plan": {
            "command": COMMANDS[command],
            "trajectory": plan.tolist(),
            "trajectory_raw": plan_raw.tolist(),
        },
    }

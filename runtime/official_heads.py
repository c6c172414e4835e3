"""The heads of an official-conventions model after tracking: map, motion, occupancy and the
planner with the official collision optimizer, and their results in the API's ego frame.

``Runtime.step`` of an official model runs ``official_heads`` where a project model runs its own
decode, forecast and plan stages. The order is the official ``UniAD.forward_test``'s: the seg
head's decode (``uniad.runtime.official_map``), the motion head on the kept tracks and all the
map queries (``uniad.runtime.official_motion``), the planner beside the occupancy head
(``uniad.runtime.official_occ``), then the collision optimizer on the occupancy
(``uniad.official_planning``). Everything is computed in the model's LiDAR frame; the result
is turned into the ego frame last (``uniad.runtime.official_frame``), with the stream's LiDAR
extrinsic.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from uniad.conventions import BEVGrid
from uniad.official_planning import collision_optimize, official_occ_grid
from uniad.runtime.backend import RunGraph, SubmitGraph
from uniad.runtime.decode import Agents, Tracked
from uniad.runtime.official_frame import points_to_ego, raster_to_ego
from uniad.runtime.official_map import (
    QUALITY_THINGS,
    decode_official_map,
    motion_map_inputs,
    project_labels,
)
from uniad.runtime.official_motion import (
    absolute_xy,
    decode_official_motion,
    mode_probabilities,
    official_agents,
    official_motion_inputs,
)
from uniad.runtime.official_occ import (
    OfficialOccupancy,
    decode_official_occ,
    occupancy_agent_mask,
)
from uniad.runtime.result import forecasts_json, map_json, occupancy_json

F32 = np.float32


@dataclass
class OfficialHeads:
    """One frame's official head outputs, LiDAR frame.

    ``agents``: the kept tracks in rows 0..n-1 (kept order); ``map``: the official
    ``get_bboxes`` keys (``decode_official_map``); ``motion``: ``traj`` (n+1, K, T, 5) offsets
    and ``traj_scores`` (n+1, K) (kept tracks then the ego); ``occ``: the official occupancy;
    ``plan_raw`` / ``plan`` (T_p, 2) float32 the planner's and the optimizer's waypoints;
    ``optimizer_ran``: whether an obstacle was near enough for the optimizer to run.
    """

    agents: Agents
    map: dict[str, np.ndarray]
    motion: dict[str, np.ndarray]
    occ: OfficialOccupancy
    plan_raw: np.ndarray
    plan: np.ndarray
    optimizer_ran: bool

    def trace(self) -> dict[str, np.ndarray]:
        """The ``seg/``, ``motion/``, ``occ/``, ``plan/`` keys of ``uniad trace`` (the official
        model's names and layout)."""
        m = self.map
        out = {
            "seg/thing_bbox": m["bbox"],
            "seg/thing_labels": m["labels"],
            "seg/thing_masks": m["segm"],
            "seg/thing_mask_area": m["segm"].sum((1, 2)),
            "seg/score_list_sum": m["score_list"].sum((1, 2)),
            "seg/stuff_score_list": m["stuff_score_list"],
            "seg/drivable": m["drivable"],
            "seg/lane": m["lane"],
            "seg/lane_score": m["lane_score"],
            "seg/panoptic": m["panoptic"],
            "motion/traj": self.motion["traj"],
            "motion/traj_scores": self.motion["traj_scores"],
            **self.occ.trace(),
            "plan/sdc_traj_raw": self.plan_raw[None].astype(F32),
            "plan/sdc_traj": self.plan[None].astype(F32),
            "plan/optimizer_ran": np.bool_(self.optimizer_ran),
        }
        return out


def official_heads(
    run: RunGraph,
    submit: SubmitGraph,
    bev: np.ndarray,
    tracked: Tracked,
    state: Any,
    map_outputs: dict[str, np.ndarray],
    command: int,
    num_agents: int,
    timing: dict[str, float] | None = None,
) -> OfficialHeads:
    """Map decode, motion, planner beside occupancy, collision optimizer (module docstring).

    Args:
        run / submit: run a graph now / start it beside the next one (``Runtime._run`` /
            ``Runtime._submit`` with the step's timing and trace bound).
        bev: (1, H*W, D); tracked: the official tracking stage's outputs (``sdc_cls_logits``
            set); state: the stream state after the tracker; map_outputs: the ``map`` graph's;
        command: the official command index; num_agents: the graphs' agent rows Na;
        timing: receives ``map_decode``, ``occ_decode`` and ``optimizer`` (ms).
    """
    timing = {} if timing is None else timing
    t0 = time.perf_counter()
    agents = official_agents(state, tracked.agent_queries, num_agents)
    n = agents.n
    decoded_map = decode_official_map(map_outputs)
    map_queries, map_query_pos = motion_map_inputs(map_outputs)
    timing["map_decode"] = _ms(t0)
    mo = run(
        "motion",
        official_motion_inputs(
            bev=bev,
            agents=agents,
            sdc_query=tracked.sdc_query,
            sdc_box=tracked.sdc_box,
            sdc_cls_logits=tracked.sdc_cls_logits,
            map_queries=map_queries,
            map_query_pos=map_query_pos,
        ),
    )
    motion = decode_official_motion(mo, n)
    plan_job = submit(
        "planner",
        {
            "bev": bev,
            "sdc_query": np.asarray(tracked.sdc_query, F32),
            "sdc_motion_queries": np.ascontiguousarray(motion["sdc_motion_queries"], F32),
            "command": np.array([command], np.int64),
        },
    )
    rows = np.arange(n, dtype=np.int64)
    labels = state.track_labels[agents.slots]
    scores = state.track_scores[agents.slots]
    oc = run(
        "occ",
        {
            "bev": bev,
            "agent_queries": agents.queries[None],
            "motion_queries": np.ascontiguousarray(mo["motion_queries"][:, :num_agents], F32),
            "agent_boxes": agents.boxes[None],
            "agent_mask": occupancy_agent_mask(rows, labels, num_agents)[None],
        },
    )
    t0 = time.perf_counter()
    occ = decode_official_occ(oc["occ_logits"], rows, labels, scores)
    timing["occ_decode"] = _ms(t0)
    plan_raw = np.asarray(plan_job()["plan"], F32).reshape(-1, 2)
    h, w = occ.seg_out.shape[-2:]
    t0 = time.perf_counter()
    plan, ran = collision_optimize(plan_raw, occ.seg_out, official_occ_grid(w, h))
    timing["optimizer"] = _ms(t0)
    return OfficialHeads(agents, decoded_map, motion, occ, plan_raw, plan, ran)


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1000.0, 3)


def forecasts_ego(heads: OfficialHeads, state: Any, lidar2ego: np.ndarray) -> list[dict[str, Any]]:
    """The result's ``forecasts``: every kept track's modes as absolute ego-frame positions,
    ordered by track id."""
    a = heads.agents
    n = a.n
    ids = state.track_ids[a.slots]
    xy = absolute_xy(heads.motion["traj"][:n], a.boxes[:n, :2])  # (n, K, T, 2) LiDAR
    ego = points_to_ego(xy, lidar2ego)
    probs = mode_probabilities(heads.motion["traj_scores"][:n])
    by_id = np.argsort(ids, kind="stable")
    return forecasts_json(ids[by_id], ego[by_id], probs[by_id])


def occupancy_ego(heads: OfficialHeads, lidar2ego: np.ndarray) -> dict[str, Any]:
    """The result's ``occupancy``: the official ``seg_out`` on the official grid, ego frame."""
    seg = heads.occ.seg_out[0, :, 0] != 0  # (T_o, H, W)
    grid = official_occ_grid(seg.shape[2], seg.shape[1])
    return occupancy_json(raster_to_ego(seg, grid, lidar2ego), grid)


def plan_ego(heads: OfficialHeads, lidar2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(raw, optimized) plan (T_p, 2) float64 in the ego frame: the official waypoints are
    positions of the LiDAR origin in the current LiDAR frame."""
    return points_to_ego(heads.plan_raw, lidar2ego), points_to_ego(heads.plan, lidar2ego)


def map_ego(heads: OfficialHeads, grid: BEVGrid, lidar2ego: np.ndarray) -> dict[str, Any]:
    """The result's ``map``: the official lanes (per class, after the panoptic merge) and the
    drivable area on the BEV grid in the ego frame; elements are the things whose merged score
    passes the official quality threshold, their boxes the axis-aligned bounds of the LiDAR
    boxes turned into the ego frame (normalised on the grid)."""
    m = heads.map
    lane = m["lane"].astype(bool)  # (MC, H, W) official class order
    drivable = m["drivable"][None]
    lane_e = raster_to_ego(lane, grid, lidar2ego)
    drivable_e = raster_to_ego(drivable, grid, lidar2ego)
    keep = (m["bbox"][:, 4] >= F32(QUALITY_THINGS)) & m["segm"].any(axis=(1, 2))
    labels = project_labels(m["labels"][keep])
    h, w = grid.shape
    x1, y1, x2, y2 = (m["bbox"][keep, i].astype(np.float64) for i in range(4))
    centre = np.stack(
        [grid.x_min + (x1 + x2) / 2 * grid.res_x, grid.y_min + (y1 + y2) / 2 * grid.res_y], -1
    )
    half = np.stack([(x2 - x1) / 2 * grid.res_x, (y2 - y1) / 2 * grid.res_y], -1)
    r = np.asarray(lidar2ego, np.float64)[:2, :2]
    centre_e = points_to_ego(centre, lidar2ego) if len(centre) else centre
    half_e = half @ np.abs(r).T if len(half) else half
    ext = np.array([grid.x_max - grid.x_min, grid.y_max - grid.y_min])
    norm = (
        np.concatenate([grid.normalize(centre_e), 2 * half_e / ext], axis=1)
        if len(centre)
        else np.zeros((0, 4))
    )
    # per thing, its class's lane mask: map_json draws the class masks from the things
    things = np.stack([lane_e[int(c)] for c in m["labels"][keep]]) if keep.any() else None
    masks = things if things is not None else np.zeros((0, h, w), bool)
    out = map_json(masks, labels, m["bbox"][keep, 4], norm, drivable_e, grid)
    return out

"""The heads of a project-conventions model after tracking, and the result of its frame.

``Runtime.step`` (``uniad.runtime.orchestrator``) runs ``project_heads`` after the ``track``
stage of a project model (an official-conventions model runs
``uniad.runtime.official_heads.official_heads`` instead). The order is the paper's: the agents
that get a motion / occupancy row (``decode.select_agents``), the map decode (thing queries
below ``motion_map_score`` are masked out of motion), MotionFormer for the agents plus the ego
row, the planner (started beside OccFormer, ``overlap``) and OccFormer, the occupancy
thresholded and merged, then the collision optimizer (paper Eq. 9, ``uniad.planning``) on the
raw plan. Everything is in the ego frame.

Torch-free (numpy only).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from uniad.conventions import COMMANDS, BEVGrid
from uniad.planning import optimize_plan
from uniad.runtime.backend import RunGraph, SubmitGraph
from uniad.runtime.decode import (
    Agents,
    MapDecoded,
    Tracked,
    decode_map,
    map_masks,
    merge_occupancy,
    select_agents,
    softmax,
)
from uniad.runtime.manifest import RuntimeSettings
from uniad.runtime.result import forecasts_json, map_json, occupancy_json, tracks_json
from uniad.runtime.stream_state import StreamState

F32 = np.float32
#: the optimizer settings of the manifest's ``runtime.optimizer`` that ``optimize_plan`` takes
OPTIMIZER_KEYS = ("lambda_coord", "lambda_obs", "sigma", "radius_m", "iterations")


@dataclass
class ProjectHeads:
    """One frame's head outputs, ego frame.

    ``agents``: the motion / occupancy rows; ``map``: the decoded map queries; ``motion``: the
    ``motion`` graph's outputs (``traj`` (Na + 1, K, T, 5), ``traj_logits`` (Na + 1, K)); the
    last row is the ego's); ``occupancy`` (T_o, H, W) bool; ``plan_raw`` / ``plan`` (T_p, 2)
    float64: the planner's and the optimizer's waypoints.
    """

    agents: Agents
    map: MapDecoded
    motion: dict[str, np.ndarray]
    occupancy: np.ndarray
    plan_raw: np.ndarray
    plan: np.ndarray


def project_heads(
    run: RunGraph,
    submit: SubmitGraph,
    bev: np.ndarray,
    tracked: Tracked,
    state: StreamState,
    map_job: Callable[[], dict[str, np.ndarray]],
    command: int,
    sym: dict[str, int],
    settings: RuntimeSettings,
    grid: BEVGrid,
    timing: dict[str, float],
) -> ProjectHeads:
    """Agents, map, motion, planner and occupancy, then the optimizer (module docstring).

    ``run`` / ``submit``: run a graph now / start it on the side thread (``Runtime._run`` and
    ``Runtime._submit``, bound to the step's timing and trace); ``map_job``: the ``map`` graph
    started beside tracking; ``state``: the stream's state after the track stage."""
    na = sym["Na"]
    agents = select_agents(state, tracked.agent_queries, na, sym["D"])
    mp = decode_map(map_job(), settings)
    mo = run(
        "motion",
        {
            "bev": bev,
            "agent_queries": agents.queries[None],
            "agent_boxes": agents.boxes[None],
            "agent_labels": agents.labels[None],
            "agent_mask": agents.mask[None],
            "sdc_query": tracked.sdc_query,
            "sdc_box": tracked.sdc_box[None].astype(F32),
            "map_queries": mp.outputs["map_queries"],
            "map_boxes": mp.outputs["map_boxes"],
            "map_mask": mp.attend[None].astype(F32),
        },
    )
    plan_job = submit(
        "planner",
        {
            "bev": bev,
            "sdc_query": tracked.sdc_query,
            "sdc_motion_queries": np.ascontiguousarray(mo["motion_queries"][:, na]),
            "command": np.array([command], np.int64),
        },
    )
    oc = run(
        "occ",
        {
            "bev": bev,
            "agent_queries": agents.queries[None],
            "motion_queries": np.ascontiguousarray(mo["motion_queries"][:, :na]),
            "agent_boxes": agents.boxes[None],
            "agent_mask": agents.mask[None],
        },
    )
    t0 = time.perf_counter()
    occupancy = merge_occupancy(oc["occ_logits"][0], agents.n, settings)  # (To, H, W)
    timing["occ_merge"] = _ms(t0)
    plan_raw = plan_job()["plan"][0].astype(np.float64)  # (Tp, 2)
    t0 = time.perf_counter()
    opt = settings.optimizer
    kwargs = {k: opt[k] for k in OPTIMIZER_KEYS if k in opt}
    plan = np.asarray(optimize_plan(plan_raw, occupancy, grid, **kwargs), np.float64)
    timing["optimizer"] = _ms(t0)
    return ProjectHeads(agents, mp, mo, occupancy, plan_raw, plan)


def project_result(
    header: dict[str, Any],
    heads: ProjectHeads,
    new: StreamState,
    grid: BEVGrid,
    settings: RuntimeSettings,
    command: int,
    include_map: bool,
    include_occupancy: bool,
) -> dict[str, Any]:
    """The result dict of docs/ARCHITECTURE.md (without ``stream_id``): ``header``
    (``Runtime._result_header``), then the tracks, forecasts (by ascending track id),
    occupancy, map and plan of ``heads``."""
    agents, mo = heads.agents, heads.motion
    n = agents.n
    traj = mo["traj"][0]  # (Na + 1, K, T, 5)
    mode_probs = softmax(mo["traj_logits"][0])  # (Na + 1, K)
    ids = new.track_ids[agents.slots]
    by_id = np.argsort(ids, kind="stable")
    out = agents.reported
    return {
        **header,
        "tracks": tracks_json(
            new.track_ids[out],
            new.track_labels[out],
            new.track_scores[out],
            new.track_boxes[out],
        ),
        "forecasts": forecasts_json(ids[by_id], traj[:n, :, :, :2][by_id], mode_probs[:n][by_id]),
        "occupancy": occupancy_json(heads.occupancy, grid) if include_occupancy else None,
        "map": _map_json(heads.map, settings, grid) if include_map else None,
        "plan": {
            "command": COMMANDS[command],
            "trajectory": heads.plan.tolist(),
            "trajectory_raw": heads.plan_raw.tolist(),
        },
    }


def _map_json(mp: MapDecoded, settings: RuntimeSettings, grid: BEVGrid) -> dict[str, Any]:
    things, stuff = map_masks(mp, settings)
    keep = mp.keep
    boxes = mp.outputs["map_boxes"][0][keep]
    return map_json(things, mp.labels[keep], mp.scores[keep], boxes, stuff, grid)


def _ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1000.0, 3)

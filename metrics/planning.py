"""Planning metrics: L2 to the ego's future and collision rate with the other agents' future boxes.

Conventions (docs/METRICS.md, "Planning"):

- A plan is ``PLAN_STEPS`` = 6 waypoints (t = 0.5 .. 3 s) in the current ego frame. Only
  keyframes whose ground-truth ego future is valid for all 6 steps are evaluated.
- **L2 at t** (the ``l2`` keys, UniAD's own convention, its ``PlanningMetric`` table read at
  1.0 / 2.0 / 3.0 s): the mean over keyframes of the Euclidean distance between the planned and
  the true waypoint *at* step t. ``l2_stp3`` is the ST-P3 / VAD convention: the mean over
  keyframes of the distance averaged over the steps 0.5 s .. t.
- **Collision at t** (``collision``, %): the share of keyframes whose ego box at the planned
  waypoint of step t overlaps (positive area) the ground-truth box of any other agent at step t.
  ``collision_stp3`` averages the per-step rates over the steps 0.5 s .. t.
- The ego box has the ego's ``(w, l)``, centred on the waypoint, heading along the planned
  path: the direction from the previous waypoint (the origin for the first), the previous
  heading where a step is shorter than ``MIN_HEADING_STEP_M`` (the ego's heading, 0, at first).
- ``avg`` is the mean of the 1 s, 2 s and 3 s values (as the paper's "Avg." column).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from uniad.conventions import PLAN_STEPS, STEP_S

#: Horizons reported (seconds) and their keys.
PLAN_HORIZONS_S: tuple[float, ...] = (1.0, 2.0, 3.0)
HORIZON_KEYS: tuple[str, ...] = ("1s", "2s", "3s")
#: A waypoint step shorter than this keeps the previous heading (a standing ego has no direction).
MIN_HEADING_STEP_M = 0.05


def horizon_steps(horizon_s: float) -> int:
    """Number of plan steps up to ``horizon_s`` (1 s -> 2, 3 s -> 6)."""
    return int(round(horizon_s / STEP_S))


def trajectory_headings(traj: np.ndarray, initial_yaw: float = 0.0) -> np.ndarray:
    """Heading (T,) of each waypoint of an ego-frame path ``traj`` (T, 2) starting at the origin."""
    traj = np.asarray(traj, dtype=np.float64).reshape(-1, 2)
    yaws = np.empty(len(traj))
    prev_xy, prev_yaw = np.zeros(2), float(initial_yaw)
    for k, xy in enumerate(traj):
        d = xy - prev_xy
        if np.hypot(d[0], d[1]) >= MIN_HEADING_STEP_M:
            prev_yaw = float(np.arctan2(d[1], d[0]))
        yaws[k] = prev_yaw
        prev_xy = xy
    return yaws


def ego_boxes_along(traj: np.ndarray, ego_size: Sequence[float] | np.ndarray) -> np.ndarray:
    """Ego boxes (T, 5) ``[x, y, w, l, yaw]`` at the waypoints ``traj`` (T, 2), ``ego_size`` (w, l, ...)."""
    traj = np.asarray(traj, dtype=np.float64).reshape(-1, 2)
    w, l = float(ego_size[0]), float(ego_size[1])
    yaws = trajectory_headings(traj)
    return np.column_stack([traj, np.full(len(traj), w), np.full(len(traj), l), yaws])


def box_polygon(box: np.ndarray) -> np.ndarray:
    """Footprint (4, 2) of a planar box ``[x, y, w, l, yaw]`` (l along the heading)."""
    x, y, w, l, yaw = (float(v) for v in box[:5])
    c, s = np.cos(yaw), np.sin(yaw)
    dx = np.array([1.0, 1.0, -1.0, -1.0]) * l / 2
    dy = np.array([1.0, -1.0, -1.0, 1.0]) * w / 2
    return np.column_stack([x + c * dx - s * dy, y + s * dx + c * dy])


def convex_polygons_overlap(a: np.ndarray, b: np.ndarray, eps: float = 1e-9) -> bool:
    """True when two convex polygons (P, 2), (Q, 2) overlap with positive area (separating axes).

    Polygons that only touch along an edge or at a corner do not overlap.
    """
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([-edges[:, 1], edges[:, 0]])
        for n in normals:
            if not np.any(n):
                continue
            pa, pb = a @ n, b @ n
            if pa.max() <= pb.min() + eps or pb.max() <= pa.min() + eps:
                return False
    return True


def collisions(ego_boxes: np.ndarray, agent_boxes: Sequence[np.ndarray]) -> np.ndarray:
    """Per-step collision flags (T,) of ego boxes (T, 5) against agents' boxes per step.

    ``agent_boxes[t]`` is an (M_t, >=5) array ``[x, y, w, l, yaw, ...]`` of the other agents at
    step t in the same frame as ``ego_boxes``.
    """
    ego_boxes = np.asarray(ego_boxes, dtype=np.float64)
    if len(agent_boxes) != len(ego_boxes):
        raise ValueError(
            f"agent_boxes has {len(agent_boxes)} steps, the plan {len(ego_boxes)}; pass one "
            "(M, 5) array per plan step (empty arrays for steps without agents)"
        )
    out = np.zeros(len(ego_boxes), dtype=bool)
    for t, (ego, agents) in enumerate(zip(ego_boxes, agent_boxes, strict=True)):
        agents = np.asarray(agents, dtype=np.float64)
        if agents.size == 0:
            continue
        agents = agents.reshape(len(agents), -1)
        ego_poly = box_polygon(ego)
        reach = 0.5 * (np.hypot(ego[2], ego[3]) + np.hypot(agents[:, 2], agents[:, 3]))
        near = np.hypot(agents[:, 0] - ego[0], agents[:, 1] - ego[1]) <= reach
        for box in agents[near]:
            if convex_polygons_overlap(ego_poly, box_polygon(box)):
                out[t] = True
                break
    return out


class PlanningAccumulator:
    """Accumulates per-keyframe plan errors; ``compute()`` gives the metrics.json planning block."""

    def __init__(self, steps: int = PLAN_STEPS) -> None:
        self.steps = steps
        self._l2: list[np.ndarray] = []  # each (T,)
        self._coll: list[np.ndarray] = []  # each (T,) bool

    def __len__(self) -> int:
        return len(self._l2)

    def update(
        self,
        plan: np.ndarray,
        gt_traj: np.ndarray,
        gt_valid: np.ndarray,
        ego_size: Sequence[float] | np.ndarray,
        agent_boxes: Sequence[np.ndarray],
    ) -> bool:
        """Add one keyframe; returns False (and adds nothing) when the GT future is incomplete.

        ``plan`` and ``gt_traj`` (T, 2) ego-frame waypoints, ``gt_valid`` (T,) bool,
        ``agent_boxes`` one (M_t, 5) ``[x, y, w, l, yaw]`` array per step (see ``collisions``).
        """
        plan = np.asarray(plan, dtype=np.float64).reshape(-1, 2)
        gt_traj = np.asarray(gt_traj, dtype=np.float64).reshape(-1, 2)
        if plan.shape != (self.steps, 2) or gt_traj.shape != (self.steps, 2):
            raise ValueError(
                f"plan {plan.shape} and gt {gt_traj.shape} must both be ({self.steps}, 2)"
            )
        if not np.all(np.asarray(gt_valid, dtype=bool)):
            return False
        self._l2.append(np.linalg.norm(plan - gt_traj, axis=1))
        self._coll.append(collisions(ego_boxes_along(plan, ego_size), agent_boxes))
        return True

    def compute(self) -> dict[str, Any]:
        """``{"l2": {1s, 2s, 3s, avg}, "collision": {... %}, "l2_stp3", "collision_stp3",
        "l2_per_step" [T], "collision_per_step" [T] (%), "num_samples"}``; NaN when empty."""
        n = len(self._l2)
        if n:
            l2 = np.stack(self._l2)  # (N, T)
            coll = np.stack(self._coll).astype(np.float64) * 100.0  # (N, T), percent
        else:
            l2 = np.full((0, self.steps), np.nan)
            coll = np.full((0, self.steps), np.nan)

        def mean(a: np.ndarray) -> float:
            return float(a.mean()) if a.size else float("nan")

        def block(values: list[float]) -> dict[str, float]:
            d = dict(zip(HORIZON_KEYS, values, strict=True))
            d["avg"] = float(np.mean(values))
            return d

        ks = [horizon_steps(h) for h in PLAN_HORIZONS_S]
        return {
            "l2": block([mean(l2[:, k - 1]) for k in ks]),
            "collision": block([mean(coll[:, k - 1]) for k in ks]),
            "l2_stp3": block([mean(l2[:, :k].mean(axis=1)) if n else float("nan") for k in ks]),
            "collision_stp3": block([mean(coll[:, :k]) for k in ks]),
            "l2_per_step": [mean(l2[:, t]) for t in range(self.steps)],
            "collision_per_step": [mean(coll[:, t]) for t in range(self.steps)],
            "num_samples": n,
        }


def constant_velocity_plan(prev_xy: np.ndarray, dt_s: float, steps: int = PLAN_STEPS) -> np.ndarray:
    """The constant-velocity ego plan (T, 2): the ego keeps the motion of its last step.

    ``prev_xy`` (2,) is the ego's previous position expressed in the current ego frame and
    ``dt_s`` the time since it; the plan continues the displacement ``-prev_xy`` per ``dt_s``.
    """
    if dt_s <= 0:
        raise ValueError(f"dt_s must be positive (got {dt_s}); pass the time between the poses")
    v = -np.asarray(prev_xy, dtype=np.float64).reshape(2) / dt_s
    t = STEP_S * np.arange(1, steps + 1)
    return t[:, None] * v[None, :]

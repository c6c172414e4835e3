"""Planner loss (paper Eq. 8; official ``PlanningLoss`` + ``CollisionLoss``).

``plan_l2``: the mean L2 distance between planned and ground-truth waypoints over the valid
steps (imitation). ``plan_col_{i}``: for each (omega, delta) of ``COLLISION_TERMS`` = (1.0, 0.0),
(0.4, 0.5), (0.1, 1.0), the ego box at every planned waypoint, inflated by delta metres in width
and length, against every ground-truth agent's box at the same future step; the overlap measure
is the official one: the intersection area of the two boxes' axis-aligned bounding rectangles
(each oriented box reduced to the axis-aligned rectangle around its corners), summed over agents
and steps and weighted by omega. It is differentiable in the waypoints wherever the rectangles
overlap (a piecewise-linear area), and zero otherwise.

The ego's heading at each step is the ground-truth heading when given, else the direction of
travel of the ground-truth trajectory (from the previous ground-truth waypoint, the first from
the origin; 0 while it stands still).
"""

from __future__ import annotations

import torch
from torch import Tensor

#: (omega, delta): weight and box inflation (metres) of the three collision terms.
COLLISION_TERMS: tuple[tuple[float, float], ...] = ((1.0, 0.0), (0.4, 0.5), (0.1, 1.0))


def _aabb_half_extents(width: Tensor, length: Tensor, yaw: Tensor) -> tuple[Tensor, Tensor]:
    """Half sizes along x and y of the axis-aligned rectangle around an oriented box whose
    ``length`` lies along ``yaw``."""
    c, s = torch.cos(yaw).abs(), torch.sin(yaw).abs()
    return 0.5 * (c * length + s * width), 0.5 * (s * length + c * width)


def heading_from_trajectory(traj: Tensor, min_step_m: float = 0.2) -> Tensor:
    """(T, 2) trajectory from the origin -> (T,) heading of each step's displacement (0 while
    the displacement is below ``min_step_m``)."""
    prev = torch.cat([traj.new_zeros(1, 2), traj[:-1]], dim=0)
    d = traj - prev
    moving = torch.linalg.norm(d, dim=-1) >= min_step_m
    return torch.where(moving, torch.atan2(d[:, 1], d[:, 0]), torch.zeros_like(d[:, 0]))


def collision_overlap(
    plan: Tensor,
    ego_yaw: Tensor,
    ego_size_wl: tuple[float, float],
    agent_boxes: Tensor,
    agent_valid: Tensor,
    delta: float,
) -> Tensor:
    """Summed AABB intersection area (m^2) of the inflated ego box and the agents' boxes.

    Args:
        plan: (Tp, 2) waypoints; ego_yaw (Tp,); ego_size_wl: ego (width, length) in metres.
        agent_boxes: (N, Tp, 9) ``BOX_FIELDS`` at each future step (x, y, w, l, yaw used).
        agent_valid: (N, Tp) bool.
        delta: inflation added to the ego's width and length.
    """
    if agent_boxes.shape[0] == 0:
        return plan.sum() * 0.0
    w = plan.new_tensor(ego_size_wl[0] + delta)
    l = plan.new_tensor(ego_size_wl[1] + delta)
    ehx, ehy = _aabb_half_extents(w, l, ego_yaw)  # (Tp,)
    ahx, ahy = _aabb_half_extents(agent_boxes[..., 3], agent_boxes[..., 4], agent_boxes[..., 6])
    ax, ay = agent_boxes[..., 0], agent_boxes[..., 1]  # (N, Tp)
    px, py = plan[None, :, 0], plan[None, :, 1]  # (1, Tp)
    ox = torch.clamp(torch.minimum(px + ehx, ax + ahx) - torch.maximum(px - ehx, ax - ahx), min=0)
    oy = torch.clamp(torch.minimum(py + ehy, ay + ahy) - torch.maximum(py - ehy, ay - ahy), min=0)
    return (ox * oy * agent_valid.to(plan.dtype)).sum()


def planning_loss(
    plan: Tensor,
    gt_ego_traj: Tensor,
    gt_valid: Tensor,
    gt_future_boxes_of_agents: Tensor,
    ego_size: Tensor | tuple[float, ...],
    agent_future_valid: Tensor | None = None,
    gt_ego_yaw: Tensor | None = None,
    l2_weight: float = 1.0,
    collision_terms: tuple[tuple[float, float], ...] = COLLISION_TERMS,
) -> dict[str, Tensor]:
    """Losses of one sample's plan.

    Args:
        plan: (Tp, 2) ``PlanningHead`` ``plan[0]``, ego frame, metres.
        gt_ego_traj: (Tp, 2) the ego's future centre (``Sample.ego_future_traj``).
        gt_valid: (Tp,) bool.
        gt_future_boxes_of_agents: (N, Tp, 9) ``BOX_FIELDS`` boxes of the other agents at each
            future step, current ego frame.
        ego_size: (3,) ego (w, l, h) (``Sample.ego_size``).
        agent_future_valid: (N, Tp) bool (default: all valid).
        gt_ego_yaw: (Tp,) the ego's ground-truth heading (default: from ``gt_ego_traj``).

    Returns:
        ``{name: scalar}``: ``plan_l2`` and ``plan_col_{i}`` per collision term, weighted.
        The training loss is the sum of the values.
    """
    if plan.ndim != 2 or plan.shape[1] != 2:
        raise ValueError(
            f"plan must be (Tp, 2) (one sample: pass plan[0]), got {tuple(plan.shape)}"
        )
    tp = plan.shape[0]
    if tuple(gt_ego_traj.shape) != (tp, 2) or tuple(gt_valid.shape) != (tp,):
        raise ValueError(
            f"gt_ego_traj must be ({tp}, 2) and gt_valid ({tp},), got {tuple(gt_ego_traj.shape)} "
            f"and {tuple(gt_valid.shape)}"
        )
    boxes = gt_future_boxes_of_agents
    if boxes.ndim != 3 or boxes.shape[1] != tp or boxes.shape[2] != 9:
        raise ValueError(
            f"gt_future_boxes_of_agents must be (N, {tp}, 9) BOX_FIELDS boxes, got {tuple(boxes.shape)}"
        )
    dev, dt = plan.device, plan.dtype
    gt = gt_ego_traj.to(dev, dt)
    valid = gt_valid.to(dev).to(dt)
    err = torch.linalg.norm(plan - gt, dim=-1)
    out = {"plan_l2": l2_weight * (err * valid).sum() / (valid.sum() + 1e-5)}
    yaw = heading_from_trajectory(gt) if gt_ego_yaw is None else gt_ego_yaw.to(dev, dt)
    size = torch.as_tensor(ego_size, dtype=torch.float64).reshape(-1)
    wl = (float(size[0]), float(size[1]))
    boxes = boxes.to(dev, dt)
    avalid = (
        torch.ones(boxes.shape[:2], dtype=torch.bool, device=dev)
        if agent_future_valid is None
        else agent_future_valid.to(dev).bool()
    )
    for i, (omega, delta) in enumerate(collision_terms):
        out[f"plan_col_{i}"] = omega * collision_overlap(plan, yaw, wl, boxes, avalid, delta)
    return out

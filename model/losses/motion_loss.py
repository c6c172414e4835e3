"""MotionFormer loss (supplementary; official ``TrajLoss``): winner-takes-all over the K modes.

For every matched agent the winner mode is the one closest to the ground truth by ADE over the
valid future steps. The loss is mode classification (negative log-softmax of the winner's score)
plus the negative log-likelihood of the ground truth under the winner's bivariate Gaussians, plus
the winner's final displacement error, with the official weights (0.5, 0.5, 0.25; minADE 0).
Every MotionFormer layer is supervised (``motion_d{i}_*`` for the earlier ones), as official.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

#: log sigma and rho are clamped to these ranges inside the NLL (numerical safety).
LOG_SIGMA_RANGE = (-4.0, 6.0)
RHO_MAX = 0.99


@dataclass
class MotionLossWeights:
    cls: float = 0.5
    nll: float = 0.5
    fde: float = 0.25
    ade: float = 0.0


def bivariate_gaussian_nll(pred: Tensor, target: Tensor) -> Tensor:
    """Negative log-likelihood of ``target`` (..., 2) under ``pred`` (..., 5) = (mu x, mu y,
    log sigma x, log sigma y, rho) -> (...)."""
    dx = target[..., 0] - pred[..., 0]
    dy = target[..., 1] - pred[..., 1]
    lsx = pred[..., 2].clamp(*LOG_SIGMA_RANGE)
    lsy = pred[..., 3].clamp(*LOG_SIGMA_RANGE)
    rho = pred[..., 4].clamp(-RHO_MAX, RHO_MAX)
    zx, zy = dx * torch.exp(-lsx), dy * torch.exp(-lsy)
    one_m = 1.0 - rho**2
    quad = (zx**2 + zy**2 - 2.0 * rho * zx * zy) / (2.0 * one_m)
    return math.log(2.0 * math.pi) + lsx + lsy + 0.5 * torch.log(one_m) + quad


def _layer_losses(
    traj: Tensor,
    logits: Tensor,
    gt: Tensor,
    valid: Tensor,
    sel: Tensor,
    num: float,
    w: MotionLossWeights,
) -> dict[str, Tensor]:
    """traj (R, K, T, 5), logits (R, K), gt (R, T, 2), valid (R, T) float, sel (R,) float."""
    dist = torch.linalg.norm(traj[..., :2] - gt[:, None], dim=-1)  # (R, K, T)
    steps = valid.sum(-1).clamp(min=1.0)  # (R,)
    ade = (dist * valid[:, None]).sum(-1) / steps[:, None]  # (R, K)
    winner = ade.detach().argmin(dim=1)  # (R,)
    idx = torch.arange(traj.shape[0], device=traj.device)
    # final displacement at the last valid step of each agent
    last = (valid * torch.arange(1, valid.shape[1] + 1, device=valid.device)).argmax(-1)  # (R,)
    cls = -F.log_softmax(logits, dim=-1)[idx, winner]  # (R,)
    nll = (bivariate_gaussian_nll(traj[idx, winner], gt) * valid).sum(-1) / steps  # (R,)
    fde = dist[idx, winner, last]
    out = {
        "cls": w.cls * (cls * sel).sum() / num,
        "nll": w.nll * (nll * sel).sum() / num,
        "fde": w.fde * (fde * sel).sum() / num,
    }
    if w.ade:
        out["ade"] = w.ade * (ade[idx, winner] * sel).sum() / num
    return out


def motion_loss(
    outputs: dict[str, Tensor],
    gt_future_traj: Tensor,
    gt_future_valid: Tensor,
    matched_mask: Tensor,
    weights: MotionLossWeights | None = None,
) -> dict[str, Tensor]:
    """Losses of one sample's ``MotionHead`` outputs.

    Args:
        outputs: ``MotionHead.forward`` of batch 1: ``traj`` (1, Na+1, K, T, 5) and
            ``traj_logits`` (1, Na+1, K); ``all_traj`` / ``all_traj_logits`` (L, 1, ...) when
            present give the per-layer losses.
        gt_future_traj: (R, T, 2) ground-truth future centres of the matched GT per agent slot,
            absolute ego-frame metres; R = Na (the ego row unsupervised) or Na + 1 (row Na the
            ego's future, e.g. its 6 plan steps padded with valid = False).
        gt_future_valid: (R, T) bool.
        matched_mask: (R,) bool, True where the slot is matched to a ground-truth agent.

    Returns:
        ``{name: scalar}``: ``motion_cls``, ``motion_nll``, ``motion_fde`` (last layer) and
        ``motion_d{i}_*`` (earlier layers), each already weighted and averaged over the
        supervised agents (matched with at least one valid step). The training loss is the sum
        of the values.
    """
    w = weights or MotionLossWeights()
    traj, logits = outputs["traj"], outputs["traj_logits"]
    if traj.shape[0] != 1:
        raise ValueError(
            f"motion_loss takes one sample (batch 1), got batch {traj.shape[0]}; slice the "
            "outputs to [i : i + 1]"
        )
    rows, steps = traj.shape[1], traj.shape[3]
    r = gt_future_traj.shape[0]
    if r not in (rows - 1, rows) or tuple(gt_future_traj.shape[1:]) != (steps, 2):
        raise ValueError(
            f"gt_future_traj must be ({rows - 1} or {rows}, {steps}, 2) for traj "
            f"{tuple(traj.shape)}, got {tuple(gt_future_traj.shape)}"
        )
    if tuple(gt_future_valid.shape) != (r, steps) or tuple(matched_mask.shape) != (r,):
        raise ValueError(
            f"gt_future_valid must be ({r}, {steps}) and matched_mask ({r},), got "
            f"{tuple(gt_future_valid.shape)} and {tuple(matched_mask.shape)}"
        )
    dev, dt = traj.device, traj.dtype
    gt = gt_future_traj.to(dev, dt)
    valid = gt_future_valid.to(dev).to(dt)
    sel = matched_mask.to(dev).to(dt) * (valid.sum(-1) > 0).to(dt)  # (R,)
    num = max(float(sel.sum()), 1.0)

    layers = [(traj, logits)]
    if "all_traj" in outputs:
        layers = list(zip(outputs["all_traj"], outputs["all_traj_logits"], strict=True))
    losses: dict[str, Tensor] = {}
    n = len(layers)
    for i, (t, lg) in enumerate(layers):
        prefix = "motion" if i == n - 1 else f"motion_d{i}"
        for k, v in _layer_losses(t[0, :r], lg[0, :r], gt, valid, sel, num, w).items():
            losses[f"{prefix}_{k}"] = v
    return losses

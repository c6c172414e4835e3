"""Loss and matching helpers shared by the task losses (focal, Dice, boxes, GIoU).

Boxes are (cx, cy, w, h) unless a name says ``xyxy``. All functions are differentiable where a
loss needs it and work on any leading shape unless stated.
"""

from __future__ import annotations

import torch
from torch import Tensor


def sigmoid_focal_loss(
    logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0, reduction: str = "sum"
) -> Tensor:
    """Focal loss (RetinaNet) on logits.

    Args:
        logits: (...) raw scores.
        targets: (...) same shape, in [0, 1] (one-hot class targets; 0 for background).
        alpha, gamma: the usual focal parameters.
        reduction: "sum", "mean" or "none".
    """
    p = logits.sigmoid()
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return _reduce(loss, reduction)


def focal_cost(logits: Tensor, labels: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Pairwise focal classification cost (mmdet ``FocalLossCost``).

    logits (N, C), labels (M,) int64 -> (N, M): cost of assigning prediction n to target m.
    """
    p = logits.sigmoid()
    eps = 1e-12
    neg = -(1 - p + eps).log() * (1 - alpha) * p**gamma
    pos = -(p + eps).log() * alpha * (1 - p) ** gamma
    return pos[:, labels] - neg[:, labels]


def dice_loss(logits: Tensor, targets: Tensor, eps: float = 1e-3, reduction: str = "sum") -> Tensor:
    """Dice loss (mmdet ``DiceLoss``, non-naive form) per instance.

    Args:
        logits: (N, ...) mask logits; targets (N, ...) in {0, 1} (or soft), same shape.

    Returns:
        per-instance 1 - 2 |p t| / (|p|^2 + |t|^2), reduced over N.
    """
    p = logits.sigmoid().flatten(1)
    t = targets.to(p.dtype).flatten(1)
    a = (p * t).sum(1)
    b = (p * p).sum(1) + eps
    c = (t * t).sum(1) + eps
    return _reduce(1 - 2 * a / (b + c), reduction)


def dice_cost(logits: Tensor, targets: Tensor, eps: float = 1e-3) -> Tensor:
    """Pairwise Dice cost: logits (N, ...) and targets (M, ...) -> (N, M)."""
    p = logits.sigmoid().flatten(1)
    t = targets.to(p.dtype).flatten(1)
    a = p @ t.T
    b = (p * p).sum(1, keepdim=True) + eps
    c = (t * t).sum(1)[None] + eps
    return 1 - 2 * a / (b + c)


def box_cxcywh_to_xyxy(b: Tensor) -> Tensor:
    """(..., 4) (cx, cy, w, h) -> (..., 4) (x1, y1, x2, y2)."""
    cx, cy, w, h = b.unbind(-1)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], -1)


def generalized_box_iou(boxes1: Tensor, boxes2: Tensor) -> Tensor:
    """Pairwise GIoU of (N, 4) and (M, 4) boxes in (cx, cy, w, h) -> (N, M) in [-1, 1]."""
    a, b = box_cxcywh_to_xyxy(boxes1), box_cxcywh_to_xyxy(boxes2)
    area_a = (a[:, 2] - a[:, 0]).clamp(min=0) * (a[:, 3] - a[:, 1]).clamp(min=0)
    area_b = (b[:, 2] - b[:, 0]).clamp(min=0) * (b[:, 3] - b[:, 1]).clamp(min=0)
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = area_a[:, None] + area_b[None] - inter
    iou = inter / union.clamp(min=1e-7)
    lt_c = torch.min(a[:, None, :2], b[None, :, :2])
    rb_c = torch.max(a[:, None, 2:], b[None, :, 2:])
    hull = (rb_c - lt_c).clamp(min=0).prod(-1)
    return iou - (hull - union) / hull.clamp(min=1e-7)


def giou_loss(pred: Tensor, target: Tensor, reduction: str = "sum") -> Tensor:
    """1 - GIoU of matched (N, 4) (cx, cy, w, h) pairs."""
    if pred.shape[0] == 0:
        return pred.sum() * 0
    giou = torch.diagonal(generalized_box_iou(pred, target))
    return _reduce(1 - giou, reduction)


def _reduce(loss: Tensor, reduction: str) -> Tensor:
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    if reduction == "none":
        return loss
    raise ValueError(f"unknown reduction {reduction!r}; use 'sum', 'mean' or 'none'")

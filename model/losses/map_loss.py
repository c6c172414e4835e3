"""MapFormer loss (Panoptic SegFormer as in UniAD's supplementary).

Thing queries are matched to ground-truth thing instances by the Hungarian algorithm
(``scipy.optimize.linear_sum_assignment``) on focal class + L1 box + GIoU + mask Dice costs.
Location decoder (every layer, each matched on its own outputs): focal classification over all
queries + L1 + GIoU on the matched boxes. Mask decoder: Dice + BCE on the matched thing masks (the
final mask and every block's mask, matched as the final layer); stuff masks: Dice + BCE against
the stuff ground truth, and the stuff presence scores with focal loss. Ground-truth boxes are the
masks' bounding boxes, normalised (cx, cy, w, h) on the BEV grid, x along columns.

Weights follow the official config (class 2, L1 5, GIoU 2, Dice 2); BCE on masks has weight 1.
The official zeroes the mask decoder's class / box auxiliaries; we keep them (weight 1 / as the
location decoder) so that ``cls_thing_branches`` and ``reg_branches2`` train.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from uniad.model.losses.common import (
    dice_cost,
    dice_loss,
    focal_cost,
    generalized_box_iou,
    giou_loss,
    sigmoid_focal_loss,
)


@dataclass
class MapLossWeights:
    cls: float = 2.0
    bbox: float = 5.0
    giou: float = 2.0
    dice: float = 2.0
    bce: float = 1.0
    stuff_cls: float = 2.0
    aux_mask_cls: float = 1.0


def masks_to_boxes(masks: Tensor) -> Tensor:
    """(N, H, W) bool masks -> (N, 4) normalised (cx, cy, w, h); x = columns, y = rows.

    The box spans whole cells: [min col, max col + 1] / W. Empty masks give a zero box.
    """
    n, h, w = masks.shape
    if n == 0:
        return masks.new_zeros((0, 4), dtype=torch.float32)
    m = masks.bool()
    cols = m.any(1)  # (N, W)
    rows = m.any(2)  # (N, H)
    ar_w = torch.arange(w, device=m.device, dtype=torch.float32)
    ar_h = torch.arange(h, device=m.device, dtype=torch.float32)
    big = float(max(h, w) + 1)
    x1 = torch.where(cols, ar_w, big).min(1).values
    x2 = torch.where(cols, ar_w, -1.0).max(1).values + 1
    y1 = torch.where(rows, ar_h, big).min(1).values
    y2 = torch.where(rows, ar_h, -1.0).max(1).values + 1
    empty = ~cols.any(1)
    box = torch.stack([(x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h], -1)
    return torch.where(empty[:, None], torch.zeros_like(box), box)


@torch.no_grad()
def hungarian_match(
    cls_logits: Tensor,
    boxes: Tensor,
    gt_labels: Tensor,
    gt_boxes: Tensor,
    mask_logits: Tensor | None = None,
    gt_masks: Tensor | None = None,
    weights: MapLossWeights | None = None,
) -> tuple[Tensor, Tensor]:
    """Optimal one-to-one assignment of predictions to targets.

    Args:
        cls_logits: (M, C); boxes: (M, 4) (cx, cy, w, h); gt_labels (N,), gt_boxes (N, 4);
        mask_logits (M, H, W) and gt_masks (N, H, W) add a Dice cost when given.

    Returns:
        (pred_idx, gt_idx) int64 tensors of equal length min(M, N).
    """
    w = weights or MapLossWeights()
    if gt_labels.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=cls_logits.device)
        return empty, empty
    cost = w.cls * focal_cost(cls_logits, gt_labels)
    cost = cost + w.bbox * torch.cdist(boxes, gt_boxes, p=1)
    cost = cost - w.giou * generalized_box_iou(boxes, gt_boxes)
    if mask_logits is not None and gt_masks is not None:
        cost = cost + w.dice * dice_cost(mask_logits, gt_masks)
    rows, cols = linear_sum_assignment(cost.float().cpu().numpy())
    dev = cls_logits.device
    return torch.as_tensor(rows, dtype=torch.long, device=dev), torch.as_tensor(
        cols, dtype=torch.long, device=dev
    )


def _location_losses(
    cls_logits: Tensor,
    boxes: Tensor,
    gt_labels: Tensor,
    gt_boxes: Tensor,
    pi: Tensor,
    gi: Tensor,
    num_gt: float,
    w: MapLossWeights,
) -> dict[str, Tensor]:
    target = torch.zeros_like(cls_logits)
    target[pi, gt_labels[gi]] = 1.0
    out = {"cls": w.cls * sigmoid_focal_loss(cls_logits, target) / num_gt}
    out["bbox"] = w.bbox * F.l1_loss(boxes[pi], gt_boxes[gi], reduction="sum") / num_gt
    out["giou"] = w.giou * giou_loss(boxes[pi], gt_boxes[gi]) / num_gt
    return out


def _mask_losses(
    logits: Tensor, gt: Tensor, num: float, w: MapLossWeights
) -> tuple[Tensor, Tensor]:
    """Dice + BCE of matched masks (K, H, W) vs (K, H, W) targets."""
    if logits.shape[0] == 0:
        zero = logits.sum() * 0
        return zero, zero
    gt = gt.to(logits.dtype)
    dice = w.dice * dice_loss(logits, gt) / num
    bce = w.bce * F.binary_cross_entropy_with_logits(logits, gt, reduction="none").mean((1, 2))
    return dice, bce.sum() / num


def map_loss(
    outputs: dict,
    gt_thing_labels: Tensor,
    gt_thing_masks: Tensor,
    gt_stuff_masks: Tensor,
    weights: MapLossWeights | None = None,
) -> dict[str, Tensor]:
    """Losses of one sample's MapFormer outputs.

    Args:
        outputs: ``MapFormer.forward`` in training mode (batch of 1): ``map_cls_logits``
            (1, M, MC), ``map_boxes`` (1, M, 4), ``map_thing_masks`` (1, M, Hm, Wm),
            ``map_stuff_masks`` (1, S, Hm, Wm), and optionally ``aux`` / ``aux_masks``.
        gt_thing_labels: (Nm,) int64 in ``MAP_THING_CLASSES``.
        gt_thing_masks: (Nm, Hm, Wm) bool; empty instances are ignored.
        gt_stuff_masks: (S, Hm, Wm) bool.

    Returns:
        ``{name: scalar}``: ``map_cls``, ``map_bbox``, ``map_giou`` (last location layer),
        ``map_d{i}_cls/bbox/giou`` (earlier layers), ``map_mask_dice``, ``map_mask_bce``,
        ``map_stuff_dice``, ``map_stuff_bce`` and per mask block ``map_m{i}_*`` /
        ``map_s{i}_*`` auxiliaries. The training loss is the sum of the values.
    """
    w = weights or MapLossWeights()
    cls_logits = outputs["map_cls_logits"]
    if cls_logits.shape[0] != 1:
        raise ValueError(
            f"map_loss takes one sample (batch 1), got batch {cls_logits.shape[0]}; "
            "call it per sample with the outputs sliced to [i : i + 1]"
        )
    thing_masks = outputs["map_thing_masks"][0]
    stuff_masks = outputs["map_stuff_masks"][0]
    if (
        gt_thing_masks.shape[-2:] != thing_masks.shape[-2:]
        or gt_stuff_masks.shape != stuff_masks.shape
    ):
        raise ValueError(
            f"ground-truth masks {tuple(gt_thing_masks.shape)} / {tuple(gt_stuff_masks.shape)} do not "
            f"match the predictions {tuple(thing_masks.shape)} / {tuple(stuff_masks.shape)}; "
            "rasterise the targets on the map mask grid (BEV grid / mask_downsample)"
        )
    dev = cls_logits.device
    keep = gt_thing_masks.flatten(1).any(1)
    gt_labels = gt_thing_labels.to(dev).long()[keep]
    gt_masks = gt_thing_masks.to(dev)[keep]
    gt_boxes = masks_to_boxes(gt_masks).to(cls_logits.dtype)
    num_gt = max(float(gt_labels.numel()), 1.0)

    losses: dict[str, Tensor] = {}
    cls0, box0 = cls_logits[0], outputs["map_boxes"][0]
    pi, gi = hungarian_match(cls0, box0, gt_labels, gt_boxes, thing_masks, gt_masks, w)
    for k, v in _location_losses(cls0, box0, gt_labels, gt_boxes, pi, gi, num_gt, w).items():
        losses[f"map_{k}"] = v
    for i, aux in enumerate(outputs.get("aux", [])):
        c, b = aux["cls_logits"][0], aux["boxes"][0]
        api, agi = hungarian_match(c, b, gt_labels, gt_boxes, weights=w)
        for k, v in _location_losses(c, b, gt_labels, gt_boxes, api, agi, num_gt, w).items():
            losses[f"map_d{i}_{k}"] = v

    gm = gt_masks[gi]
    losses["map_mask_dice"], losses["map_mask_bce"] = _mask_losses(thing_masks[pi], gm, num_gt, w)
    num_stuff = max(float(gt_stuff_masks.flatten(1).any(1).sum()), 1.0)
    losses["map_stuff_dice"], losses["map_stuff_bce"] = _mask_losses(
        stuff_masks, gt_stuff_masks.to(dev), num_stuff, w
    )
    stuff_present = gt_stuff_masks.to(dev).flatten(1).any(1).to(cls_logits.dtype)
    mi = si = 0
    for aux in outputs.get("aux_masks", []):
        if "thing_masks" in aux:
            m = aux["thing_masks"][0]
            d, b = _mask_losses(m[pi], gm, num_gt, w)
            losses[f"map_m{mi}_mask_dice"], losses[f"map_m{mi}_mask_bce"] = d, b
            loc = _location_losses(
                aux["thing_cls_logits"][0],
                aux["thing_boxes"][0],
                gt_labels,
                gt_boxes,
                pi,
                gi,
                num_gt,
                w,
            )
            losses[f"map_m{mi}_cls"] = w.aux_mask_cls / w.cls * loc["cls"]
            losses[f"map_m{mi}_bbox"], losses[f"map_m{mi}_giou"] = loc["bbox"], loc["giou"]
            mi += 1
        else:
            d, b = _mask_losses(aux["stuff_masks"][0], gt_stuff_masks.to(dev), num_stuff, w)
            losses[f"map_s{si}_stuff_dice"], losses[f"map_s{si}_stuff_bce"] = d, b
            logit = aux["stuff_cls_logits"][0, :, 0]
            losses[f"map_s{si}_stuff_cls"] = (
                w.stuff_cls * sigmoid_focal_loss(logit, stuff_present) / num_stuff
            )
            si += 1
    return losses

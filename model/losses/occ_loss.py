"""OccFormer loss (supplementary; official ``OccHead`` loss): BCE + Dice on instance occupancy.

Each agent slot matched to a ground-truth instance (track-id inheritance makes the match) is
supervised with that instance's future occupancy (its cells of the instance-id map ``gt_occ``)
at every step; unmatched slots are not supervised, as official. Weights as the official base
config: BCE (mean over pixels) x 5, Dice x 1, and the same on each block's attention-mask
prediction (the auxiliary loss) x ``aux`` (1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from torch import Tensor

from uniad.model.losses.common import dice_loss


@dataclass
class OccLossWeights:
    bce: float = 5.0
    dice: float = 1.0
    aux: float = 1.0


def _bce_dice(logits: Tensor, target: Tensor, w: OccLossWeights) -> tuple[Tensor, Tensor]:
    """logits, target (N, To, H, W) -> (bce, dice), averaged over the N x To masks."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    dice = dice_loss(logits.flatten(0, 1), target.flatten(0, 1), reduction="mean")
    return w.bce * bce, w.dice * dice


def occ_loss(
    occ_logits: Tensor,
    gt_occ: Tensor,
    agent_instance_ids: Tensor,
    mask_logits: Tensor | None = None,
    weights: OccLossWeights | None = None,
) -> dict[str, Tensor]:
    """Losses of one sample's instance occupancy.

    Args:
        occ_logits: (Na, To, H, W) ``OccHead`` ``occ_logits[0]``.
        gt_occ: (To, H, W) int instance id per cell (0 = free) at t .. t + (To-1) * 0.5 s.
        agent_instance_ids: (Na,) int64 the ground-truth instance id matched to each slot
            (0 = unmatched: not supervised).
        mask_logits: (Na, To, H, W) ``OccHead`` ``mask_logits[0]`` (attention-mask
            predictions), for the auxiliary loss; optional.

    Returns:
        ``{name: scalar}``: ``occ_bce``, ``occ_dice`` and (with ``mask_logits``)
        ``occ_aux_bce``, ``occ_aux_dice``; zero (with gradient) when no slot is matched.
        The training loss is the sum of the values.
    """
    w = weights or OccLossWeights()
    if occ_logits.ndim != 4:
        raise ValueError(
            f"occ_logits must be (Na, To, H, W) (one sample: pass occ_logits[0]), got "
            f"{tuple(occ_logits.shape)}"
        )
    na, to, h, wd = occ_logits.shape
    if tuple(gt_occ.shape) != (to, h, wd):
        raise ValueError(
            f"gt_occ must be ({to}, {h}, {wd}) to match occ_logits, got {tuple(gt_occ.shape)}; "
            "rasterise the occupancy on the model's BEV grid (Sample.occupancy with grid=cfg.grid())"
        )
    if tuple(agent_instance_ids.shape) != (na,):
        raise ValueError(
            f"agent_instance_ids must be ({na},), got {tuple(agent_instance_ids.shape)}"
        )
    dev, dt = occ_logits.device, occ_logits.dtype
    ids = agent_instance_ids.to(dev).long()
    sel = ids > 0
    gt = gt_occ.to(dev).long()
    if not bool(sel.any()):
        zero = occ_logits.sum() * 0.0
        out = {"occ_bce": zero, "occ_dice": zero}
        if mask_logits is not None:
            out.update(occ_aux_bce=mask_logits.sum() * 0.0, occ_aux_dice=mask_logits.sum() * 0.0)
        return out
    matched = ids[sel]  # (N,)
    target = (gt[None] == matched[:, None, None, None]).to(dt)  # (N, To, H, W)
    out = {}
    out["occ_bce"], out["occ_dice"] = _bce_dice(occ_logits[sel], target, w)
    if mask_logits is not None:
        if tuple(mask_logits.shape) != tuple(occ_logits.shape):
            raise ValueError(
                f"mask_logits {tuple(mask_logits.shape)} must match occ_logits {tuple(occ_logits.shape)}"
            )
        bce, dice = _bce_dice(mask_logits[sel], target, w)
        out["occ_aux_bce"], out["occ_aux_dice"] = w.aux * bce, w.aux * dice
    return out

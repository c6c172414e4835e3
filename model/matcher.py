"""Target assignment for TrackFormer: track-id inheritance + Hungarian matching of new objects.

As in MOTR / UniAD (``ClipMatcher.match_for_single_frame``): a live track slot keeps the GT
instance it was born from for as long as that instance is annotated (its target in every
later frame, no matching); GT instances that no slot follows are matched one-to-one to the
detection queries by the Hungarian algorithm (scipy) on the focal classification cost plus the
L1 box cost of the official ``HungarianAssigner3D`` (weights 2.0 and 0.25, box code channels
0-7). Everything else is background.

``next_slots`` then decides which candidates become the track slots of the next frame (training
twin of the runtime lifecycle): continuing slots stay in place, newly matched detections fill
free slots, a random ``drop_prob`` of live tracks is dropped and, with probability ``fp_ratio``
per live track, the unmatched detection nearest to it is added as a false-positive track
(MOTR's QIM ``_random_drop_tracks`` / ``_add_fp_tracks``; centre distance replaces the 2D IoU).
With ``birth_score`` > 0 (not in MOTR / UniAD, whose training turns every matched detection into
a track) a matched detection is born as a track only when its score reaches it, as the runtime
births at ``TRACK_NEW_SCORE``: the objects a weak detector scores low stay with the detection
queries in the clip's later frames, which is what those queries meet in a stream. With
``active_dist`` > 0 a track continues only while its predicted centre is within that many metres
of its instance (the centre-distance twin of MOTR's ``iou > 0.5`` for active tracks, which
``docs/MODEL.md`` lists as a difference): a track that drifted off its object ends and the
object goes back to the detection queries. With ``background_dist`` > 0 (``assign_targets``;
not in MOTR / UniAD, where a slot is its instance's positive wherever its box is) a slot whose
predicted centre is that many metres or more off its instance is background in the loss, so
its score is taught to fall before the runtime reports it; its instance is matched anew to the
detection queries, and the slot, having no target, ends. With ``false_births`` > 0 (not in MOTR /
UniAD, whose false-positive tracks are only the ``fp_ratio`` ones next to live tracks) training
births false tracks as the runtime does: every unmatched detection scoring at least that is born
as a track of no instance, and a slot without a target (such a false track, a track that drifted
``background_dist`` off its instance, a track whose instance left) carries on, taught as
background, while it scores ``TRACK_OUTPUT_SCORE`` or more, the score at which the runtime still
reports it: the track queries learn to let go of a false detection, which in a stream would
otherwise stay a reported track for as long as it lives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from uniad.conventions import TRACK_OUTPUT_SCORE
from uniad.model.losses.common import focal_cost


@torch.no_grad()
def hungarian_match(
    cls_logits: Tensor,
    box_code: Tensor,
    gt_labels: Tensor,
    gt_code: Tensor,
    cls_weight: float = 2.0,
    reg_weight: float = 0.25,
) -> tuple[Tensor, Tensor]:
    """One-to-one assignment of G ground-truth boxes to N predictions.

    Args:
        cls_logits: (N, C); box_code: (N, 10) BOX_CODE_FIELDS (metres).
        gt_labels: (G,) int64; gt_code: (G, 10) encoded GT boxes.

    Returns:
        (pred_idx, gt_idx), each (min(N, G),) int64.
    """
    n, g = cls_logits.shape[0], gt_labels.shape[0]
    if n == 0 or g == 0:
        empty = torch.zeros(0, dtype=torch.long, device=cls_logits.device)
        return empty, empty
    cost = cls_weight * focal_cost(cls_logits.float(), gt_labels)
    cost = cost + reg_weight * torch.cdist(box_code[:, :8].float(), gt_code[:, :8].float(), p=1)
    cost = torch.nan_to_num(cost, nan=1e6, posinf=1e6, neginf=-1e6)
    rows, cols = linear_sum_assignment(cost.cpu().numpy())
    dev = cls_logits.device
    return torch.as_tensor(rows, dtype=torch.long, device=dev), torch.as_tensor(
        cols, dtype=torch.long, device=dev
    )


@torch.no_grad()
def assign_targets(
    cls_logits: Tensor,
    box_code: Tensor,
    slot_gt_ids: Tensor,
    slot_mask: Tensor,
    gt_ids: Tensor,
    gt_labels: Tensor,
    gt_code: Tensor,
    num_det: int,
    background_dist: float = 0.0,
) -> Tensor:
    """GT index (or -1) for each of the Nq = Nd + Nt candidates of one frame.

    Args:
        cls_logits: (Nq, C), box_code: (Nq, 10): the last decoder layer's candidates.
        slot_gt_ids: (Nt,) int64 GT instance id followed by each slot (-1: none / false positive).
        slot_mask: (Nt,) 1.0 for a live slot.
        gt_ids: (G,) int64 instance ids of this frame's GT boxes; gt_labels (G,); gt_code (G, 10).
        num_det: Nd.
        background_dist: a slot whose centre (``box_code`` channels 0-1, metres) is this many
            metres or more off its instance (``gt_code`` channels 0-1) is background, and the
            instance is left to the Hungarian matching (0: a slot keeps its instance anywhere).

    Returns:
        (Nq,) int64: index into the frame's GT arrays, -1 for background.
    """
    nq = cls_logits.shape[0]
    target = torch.full((nq,), -1, dtype=torch.long, device=cls_logits.device)
    taken = torch.zeros(gt_ids.shape[0], dtype=torch.bool, device=gt_ids.device)
    for s in torch.nonzero((slot_mask > 0.5) & (slot_gt_ids >= 0)).flatten().tolist():
        hit = torch.nonzero(gt_ids == slot_gt_ids[s]).flatten()
        if hit.numel() and background_dist > 0:
            gap = torch.linalg.vector_norm(
                box_code[num_det + s, :2].float() - gt_code[hit[0], :2].float()
            )
            if float(gap) >= background_dist:
                continue
        if hit.numel():
            target[num_det + s] = hit[0]
            taken[hit[0]] = True
    free = torch.nonzero(~taken).flatten()
    if free.numel():
        rows, cols = hungarian_match(
            cls_logits[:num_det], box_code[:num_det], gt_labels[free], gt_code[free]
        )
        target[rows] = free[cols]
    return target


@dataclass
class SlotPlan:
    """Which candidate fills each of the next frame's Nt slots.

    ``source`` (Nt,) int64 candidate index in [0, Nq) or -1 for an empty slot; ``gt_ids`` (Nt,)
    the GT instance id each slot follows (-1 for false positives and empty slots); ``mask``
    (Nt,) float; ``continued`` (Nt,) bool: the slot carries on the same slot of this frame
    (its memory is kept), otherwise it is new (empty memory).
    """

    source: Tensor
    gt_ids: Tensor
    mask: Tensor
    continued: Tensor


@torch.no_grad()
def next_slots(
    target: Tensor,
    gt_ids: Tensor,
    scores: Tensor,
    centers: Tensor,
    num_det: int,
    capacity: int,
    drop_prob: float = 0.0,
    fp_ratio: float = 0.0,
    birth_score: float = 0.0,
    gt_centers: Tensor | None = None,
    active_dist: float = 0.0,
    false_births: float = 0.0,
    slot_mask: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> SlotPlan:
    """Plan the next frame's track slots from this frame's assignment (training).

    Args:
        target: (Nq,) from ``assign_targets``; gt_ids: (G,) this frame's instance ids.
        scores: (Nq,) max class probability per candidate; centers: (Nq, 2) metres.
        num_det: Nd; capacity: Nt.
        drop_prob: chance to drop a live track (MOTR ``random_drop``; 0 in evaluation).
        fp_ratio: chance per live track to add its nearest unmatched detection as a
            false-positive track (MOTR ``fp_ratio``).
        birth_score: a matched detection scoring below it is not born (0: every one is).
        gt_centers: (G, 2) metres, this frame's GT centres (needed with ``active_dist``).
        active_dist: a slot continues only while its centre is within this many metres of its
            instance (0: whatever the distance).
        false_births: every unmatched detection scoring at least this is born as a
            false-positive track (after the matched ones, while slots are free), and a live slot
            without a target continues as one while it scores ``TRACK_OUTPUT_SCORE`` or more,
            as the runtime births and reports (0: neither).
        slot_mask: (Nt,) this frame's live slots (needed with ``false_births``).
    """
    dev = target.device
    source = torch.full((capacity,), -1, dtype=torch.long, device=dev)
    slot_ids = torch.full((capacity,), -1, dtype=torch.long, device=dev)
    continued = torch.zeros(capacity, dtype=torch.bool, device=dev)

    def rand(n: int) -> Tensor:
        return torch.rand(n, generator=generator).to(dev)

    if active_dist > 0 and gt_centers is None:
        raise ValueError("next_slots: active_dist needs gt_centers")
    if false_births > 0 and slot_mask is None:
        raise ValueError("next_slots: false_births needs slot_mask")
    # continuing slots keep their position (while on their object, with active_dist)
    for s in range(capacity):
        c = num_det + s
        if target[c] < 0:
            # a false track the runtime would still report carries on, taught as background
            alive = false_births > 0 and bool(slot_mask[s] > 0.5)
            if alive and float(scores[c]) >= TRACK_OUTPUT_SCORE:
                if drop_prob <= 0 or float(rand(1)) >= drop_prob:
                    source[s], continued[s] = c, True
            continue
        if active_dist > 0:
            gap = torch.linalg.vector_norm(centers[c].float() - gt_centers[target[c]].float())
            if float(gap) >= active_dist:
                continue
        if drop_prob <= 0 or float(rand(1)) >= drop_prob:
            source[s], slot_ids[s], continued[s] = c, gt_ids[target[c]], True
    # newly matched detections, best score first, into free slots
    det = torch.nonzero(target[:num_det] >= 0).flatten()
    det = det[scores[det].argsort(descending=True)]
    if birth_score > 0 and det.numel():
        det = det[scores[det] >= birth_score]
    if drop_prob > 0 and det.numel():
        det = det[rand(det.numel()) >= drop_prob]
    live = [int(c) for c in source[source >= 0]] + det.tolist()
    free = torch.nonzero(source < 0).flatten().tolist()
    for c, s in zip(det.tolist(), free, strict=False):
        source[s], slot_ids[s] = c, gt_ids[target[c]]
    # false positives: the unmatched detection nearest to a randomly chosen live track
    if fp_ratio > 0 and live:
        unmatched = torch.nonzero(target[:num_det] < 0).flatten()
        chosen = [c for c in live if float(rand(1)) < fp_ratio]
        if unmatched.numel() and chosen:
            d = torch.cdist(centers[chosen].float(), centers[unmatched].float())  # (k, U)
            fps = np.unique(unmatched[d.argmin(1)].cpu().numpy()).tolist()
            free = torch.nonzero(source < 0).flatten().tolist()
            for c, s in zip(fps, free, strict=False):
                source[s] = c
    # false births: the unmatched detections the runtime would birth at ``false_births``
    if false_births > 0:
        taken = set(source[source >= 0].tolist())
        unmatched = torch.nonzero((target[:num_det] < 0) & (scores[:num_det] >= false_births))
        unmatched = unmatched.flatten()
        unmatched = unmatched[scores[unmatched].argsort(descending=True)].tolist()
        free = torch.nonzero(source < 0).flatten().tolist()
        for c, s in zip([c for c in unmatched if c not in taken], free, strict=False):
            source[s] = c
    mask = (source >= 0).float()
    return SlotPlan(source=source, gt_ids=slot_ids, mask=mask, continued=continued)

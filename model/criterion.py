"""The training criterion: every task's losses of one frame from the network's outputs and the
frame's targets, apart from the network (as DETR keeps ``SetCriterion`` apart from ``DETR``).

``UniADCriterion`` computes, per frame: the TrackFormer losses (``uniad.model.losses.track_loss``,
the official ``ClipMatcher``: focal + L1 per decoder layer, the ego query, the auxiliary
trajectories and the BEV heatmap), the MapFormer losses (``uniad.model.losses.map_loss``), and in
stage 2 the MotionFormer, OccFormer and Planner losses (``motion_loss``, ``occ_loss``,
``planning_loss``). The track criterion itself is the network's ``criterion`` attribute, the
official name: its ``code_weights`` are a tensor of every checkpoint, the official one included.

The assignment of candidates to GT boxes (``uniad.model.matcher``) is the clip loop's
(``uniad.model.clip``), since it also decides the next frame's track slots; the criterion takes it
as given: ``target`` per candidate for the track losses, the GT instance each slot follows for
the motion and occupancy targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from uniad.conventions import MAP_THING_CLASSES, class_index, encode_boxes
from uniad.model.losses.map_loss import map_loss
from uniad.model.losses.motion_loss import motion_loss
from uniad.model.losses.occ_loss import occ_loss
from uniad.model.losses.planning_loss import planning_loss
from uniad.model.losses.track_loss import TrackLoss

if TYPE_CHECKING:
    from uniad.model.uniad import UniAD


@dataclass
class BoxTargets:
    """A frame's GT boxes: ``boxes`` (G, 9) ``BOX_FIELDS`` in the ego frame, ``labels`` (G,)
    int64, ``ids`` (G,) int64 instance ids, ``code`` (G, 10) the encoded boxes."""

    boxes: Tensor
    labels: Tensor
    ids: Tensor
    code: Tensor

    @classmethod
    def of_frame(cls, fr: dict[str, Any], device: torch.device) -> BoxTargets:
        boxes = fr["gt_boxes"].float().reshape(-1, 9)
        return cls(
            boxes=boxes,
            labels=fr["gt_labels"].long().reshape(-1),
            ids=fr["gt_instance_ids"].long().reshape(-1),
            code=torch.from_numpy(encode_boxes(boxes.cpu().numpy())).to(device),
        )


class UniADCriterion:
    """The losses of one frame (batch size 1); each method returns ``{name: scalar}``.

    Args:
        track_loss: the TrackFormer criterion (the network's ``criterion``).
        past_steps, fut_steps: steps of TrackFormer's auxiliary trajectory branch.
        pc_range: (6,) the BEV range of the track head (x_min, y_min, z_min, x_max, y_max,
            z_max), for the heatmap targets; bev_hw: (H, W).
        map_mask_downsample: MapFormer's mask down-sampling (the stuff targets are max-pooled).
        motion_steps: T; planning_steps: T_p.
        sdc_label: the class of the ego query (a car, as official).
    """

    def __init__(
        self,
        *,
        track_loss: TrackLoss,
        past_steps: int,
        fut_steps: int,
        pc_range: Tensor,
        bev_hw: tuple[int, int],
        map_mask_downsample: int,
        motion_steps: int,
        planning_steps: int,
        sdc_label: int = class_index("car"),
    ) -> None:
        self.track_loss = track_loss
        self.past_steps, self.fut_steps = past_steps, fut_steps
        self.pc_range, self.bev_hw = pc_range.detach().cpu().clone(), bev_hw
        self.map_mask_downsample = map_mask_downsample
        self.motion_steps, self.planning_steps = motion_steps, planning_steps
        self.sdc_label = sdc_label

    # --- TrackFormer ---------------------------------------------------------------------------
    def track(
        self,
        out: dict[str, Any],
        fr: dict[str, Any],
        gt: BoxTargets,
        target: Tensor,
        cand_valid: Tensor,
    ) -> dict[str, Tensor]:
        """TrackFormer losses: ``out`` the track head's outputs with ``aux`` (and ``heatmap``),
        ``target`` (Nq,) GT index per candidate or -1, ``cand_valid`` (Nq,) 1.0 for the
        candidates that exist (all detection queries, the live slots)."""
        dev = target.device
        traj_t, traj_v = self.traj_targets(fr, gt.boxes)
        losses = self.track_loss(
            out["aux"],
            target,
            cand_valid,
            gt.labels,
            gt.code,
            self.sdc_code(fr).to(dev),
            self.sdc_label,
            traj_t,
            traj_v,
        )
        if "heatmap" in out:
            losses["track_heatmap"] = self.track_loss.heatmap(
                out["heatmap"][0], gt.boxes, gt.labels, self.pc_range, self.bev_hw
            )
        return losses

    def sdc_code(self, fr: dict[str, Any]) -> Tensor:
        """(10,) encoded ego box: centred on the ego origin, yaw 0, can-bus velocity."""
        return torch.from_numpy(encode_boxes(_ego_box(fr)[None]))[0]

    def traj_targets(self, fr: dict[str, Any], gt_boxes: Tensor) -> tuple[Tensor, Tensor]:
        """Targets of ``past_traj_reg_branches``: (G, past + fut, 2) offsets from the centre.

        Past steps from ``gt_past_traj`` (oldest first) when the sample has it, else masked;
        future steps are the first ``fut_steps`` of ``gt_future_traj``.
        """
        g = gt_boxes.shape[0]
        c = gt_boxes[:, None, :2]
        fut = _rows(fr["gt_future_traj"].float(), g)[:, : self.fut_steps] - c
        fut_v = _rows(fr["gt_future_valid"].float(), g)[:, : self.fut_steps]
        if "gt_past_traj" in fr and "gt_past_valid" in fr:
            past = _rows(fr["gt_past_traj"].float(), g)[:, -self.past_steps :] - c
            past_v = _rows(fr["gt_past_valid"].float(), g)[:, -self.past_steps :]
        else:
            past = gt_boxes.new_zeros(g, self.past_steps, 2)
            past_v = gt_boxes.new_zeros(g, self.past_steps)
        return torch.cat([past, fut], 1), torch.cat([past_v, fut_v], 1)

    # --- MapFormer -----------------------------------------------------------------------------
    def map(self, map_out: dict[str, Any], fr: dict[str, Any]) -> dict[str, Tensor]:
        """MapFormer losses (``uniad.model.losses.map_loss``); zero when the sample has no map."""
        if not bool(torch.as_tensor(fr.get("has_map", True))):
            return {"map_cls": map_out["map_cls_logits"].sum() * 0.0}
        ds = self.map_mask_downsample
        stuff = fr["map_masks"][len(MAP_THING_CLASSES) :].float()[None]  # (1, S, H, W)
        if ds > 1:
            stuff = F.max_pool2d(stuff, ds)
        return map_loss(
            map_out,
            fr["map_thing_labels"].long().reshape(-1),
            fr["map_thing_masks"].bool(),
            stuff[0] > 0.5,
        )

    # --- MotionFormer, OccFormer -----------------------------------------------------------------
    def slot_targets(
        self, fr: dict[str, Any], slot_gt_ids: Tensor, slot_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The GT row each live slot follows in this frame.

        slot_gt_ids (Nt,) instance id per slot (-1: none), slot_mask (Nt,) -> ``matched`` (Nt,)
        bool (the slot is live and its instance is annotated), ``gidx`` (Nt,) its GT index.
        """
        gt_ids = fr["gt_instance_ids"].long().reshape(-1)
        eq = (slot_gt_ids[:, None] == gt_ids[None, :]) & (slot_gt_ids[:, None] >= 0)  # (Nt, G)
        matched = eq.any(1) & (slot_mask > 0.5)
        if gt_ids.numel():
            gidx = eq.float().argmax(1)
        else:
            gidx = torch.zeros(slot_gt_ids.shape[0], dtype=torch.long, device=slot_gt_ids.device)
        return matched, gidx

    def motion(
        self, mo: dict[str, Tensor], fr: dict[str, Any], slot_gt_ids: Tensor, slot_mask: Tensor
    ) -> dict[str, Tensor]:
        """MotionFormer losses: the slots' rows against the future of the instance each
        follows, the ego row (last) against the ego future."""
        dev = mo["traj"].device
        nt, steps = slot_gt_ids.shape[0], self.motion_steps
        matched, gidx = self.slot_targets(fr, slot_gt_ids, slot_mask)
        g = fr["gt_instance_ids"].numel()
        fut = _rows(fr["gt_future_traj"].float(), g)  # (G, T, 2)
        fut_v = _rows(fr["gt_future_valid"].bool(), g)  # (G, T)
        if g:
            slot_traj, slot_valid = fut[gidx], fut_v[gidx] & matched[:, None]
        else:
            slot_traj = torch.zeros(nt, steps, 2, device=dev)
            slot_valid = torch.zeros(nt, steps, dtype=torch.bool, device=dev)
        ego_traj = torch.zeros(1, steps, 2, device=dev)
        ego_valid = torch.zeros(1, steps, dtype=torch.bool, device=dev)
        n_ego = min(steps, fr["ego_future_traj"].shape[0])
        ego_traj[0, :n_ego] = fr["ego_future_traj"].float()[:n_ego]
        ego_valid[0, :n_ego] = fr["ego_future_valid"].bool()[:n_ego]
        return motion_loss(
            mo,
            torch.cat([slot_traj, ego_traj]),
            torch.cat([slot_valid, ego_valid]),
            torch.cat([matched, torch.ones(1, dtype=torch.bool, device=dev)]),
        )

    def occupancy(
        self, oo: dict[str, Tensor], fr: dict[str, Any], slot_gt_ids: Tensor, slot_mask: Tensor
    ) -> dict[str, Tensor]:
        """OccFormer losses: each live slot's occupancy against its instance's cells; zero when
        the scene ends inside the occupancy horizon (no target for the missing steps)."""
        occ_valid = fr.get("occupancy_valid")
        if occ_valid is not None and not bool(torch.as_tensor(occ_valid).all()):
            return {"occ_bce": oo["occ_logits"].sum() * 0.0}
        matched, _ = self.slot_targets(fr, slot_gt_ids, slot_mask)
        ids = torch.where(matched, slot_gt_ids, torch.zeros_like(slot_gt_ids))
        return occ_loss(oo["occ_logits"][0], fr["occupancy"], ids, oo["mask_logits"][0])

    # --- Planner -------------------------------------------------------------------------------
    def planning(self, plan: Tensor, fr: dict[str, Any]) -> dict[str, Tensor]:
        """Planning losses of the plan (T_p, 2) against the frame's ego future and GT agents."""
        tp = self.planning_steps
        g = fr["gt_instance_ids"].numel()
        fut = _rows(fr["gt_future_traj"].float(), g)  # (G, T, 2)
        fut_v = _rows(fr["gt_future_valid"].bool(), g)  # (G, T)
        agents = fr["gt_boxes"].float().reshape(g, 9)[:, None, :].repeat(1, tp, 1)  # (G, Tp, 9)
        agents[..., :2] = fut[:, :tp]  # the agents' future boxes
        return planning_loss(
            plan,
            fr["ego_future_traj"].float()[:tp],
            fr["ego_future_valid"].bool()[:tp],
            agents,
            fr["ego_size"].float(),
            agent_future_valid=fut_v[:, :tp],
        )


def build_criterion(model: UniAD) -> UniADCriterion:
    """The criterion of a built network: its track criterion, sizes and BEV range."""
    cfg, th = model.config, model.track_head
    return UniADCriterion(
        track_loss=model.criterion,
        past_steps=th.past_steps,
        fut_steps=th.fut_steps,
        pc_range=th.pc_range,
        bev_hw=th.bev_hw,
        map_mask_downsample=cfg.map.mask_downsample,
        motion_steps=cfg.motion.steps,
        planning_steps=cfg.planner.steps,
    )


def _rows(x: Tensor, g: int) -> Tensor:
    """A per-GT array with its G rows checked: (G, ...) as given, also for G = 0."""
    if x.shape[0] != g:
        raise ValueError(
            f"a per-box target has {x.shape[0]} rows but the frame has {g} gt_boxes; the "
            "dataset must give every per-box array in gt_boxes order"
        )
    return x


def _ego_box(fr: dict[str, Any]) -> np.ndarray:
    """(9,) BOX_FIELDS box of the ego vehicle in its own frame (origin, yaw 0)."""
    size = fr["ego_size"].detach().cpu().numpy().astype(np.float32).reshape(3)
    can = fr["can_bus"].detach().cpu().numpy().astype(np.float32).reshape(-1)
    vx, vy = (float(can[5]), float(can[6])) if can.shape[0] > 6 else (0.0, 0.0)
    return np.array([0.0, 0.0, size[2] / 2, size[0], size[1], size[2], 0.0, vx, vy], np.float32)

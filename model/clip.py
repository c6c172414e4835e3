"""The training forward of UniAD: a temporal clip through the network, frame by frame, with the
criterion's losses (the official ``forward_train``).

``ClipLoop`` runs a clip the way the runtime runs a stream: fixed Nt track slots with masks, the
previous BEV warped by ``prev2curr``, slot reference points compensated for ego motion (and
moved by their predicted velocity). Between frames it keeps the training track slots
(``TrainTracks``) with the training twin of the runtime's track lifecycle
(``uniad.model.matcher``: slots follow GT instances, MOTR's random track drop and false-positive
tracks, the ``TrainLifecycle`` options). Each frame's network outputs go to the criterion
(``uniad.model.criterion``); the losses are averaged over the clip. In stage 2 the encoders run
without a graph (they are frozen) and the motion, occupancy and planning heads see what the
runtime gives them: the slots' decoded boxes and predicted labels, the live-slot mask, the map
queries scoring at least ``MAP_QUERY_SCORE``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from uniad.conventions import BOX_CODE_VELOCITY, MAP_QUERY_SCORE, decode_boxes
from uniad.model.criterion import BoxTargets, UniADCriterion, build_criterion
from uniad.model.matcher import SlotPlan, assign_targets, next_slots
from uniad.model.track_former import compensate_refs
from uniad.model.uniad import UniAD


@dataclass
class TrainTracks:
    """The training-time track slots of one clip (batch 1), the same shapes as the runtime's.

    query (1, Nt, 2D), ref (1, Nt, 3) in [0, 1], mask (1, Nt), gt_ids (Nt,) int64 (-1: none),
    memory (1, Nt, L, D), memory_mask (1, Nt, L), velocity (1, Nt, 2) m/s.
    """

    query: Tensor
    ref: Tensor
    mask: Tensor
    gt_ids: Tensor
    memory: Tensor
    memory_mask: Tensor
    velocity: Tensor  # (1, Nt, 2) m/s, the slots' predicted velocity (previous ego frame)

    @classmethod
    def empty(cls, nt: int, d: int, mem_len: int, device: torch.device) -> TrainTracks:
        return cls(
            query=torch.zeros(1, nt, 2 * d, device=device),
            ref=torch.zeros(1, nt, 3, device=device),
            mask=torch.zeros(1, nt, device=device),
            gt_ids=torch.full((nt,), -1, dtype=torch.long, device=device),
            memory=torch.zeros(1, nt, mem_len, d, device=device),
            memory_mask=torch.zeros(1, nt, mem_len, device=device),
            velocity=torch.zeros(1, nt, 2, device=device),
        )

    def detach(self) -> TrainTracks:
        return TrainTracks(**{k: v.detach() for k, v in vars(self).items()})


@dataclass
class StreamCarry:
    """What one clip hands to the next clip of the same scene in streaming training
    (``ClipLoop.forward_stream``): the track slots, the last BEV (1, HW, D) and its timestamp,
    all detached (truncated back-propagation: gradients stay inside a clip)."""

    tracks: TrainTracks
    prev_bev: Tensor
    prev_ts: int | None

    def state_dict(self) -> dict[str, Any]:
        """Plain tensors and ints, for a checkpoint (exact resume)."""
        return {
            "tracks": dict(vars(self.tracks)),
            "prev_bev": self.prev_bev,
            "prev_ts": self.prev_ts,
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any], device: torch.device) -> StreamCarry:
        tracks = TrainTracks(**{k: v.to(device) for k, v in d["tracks"].items()})
        return cls(tracks=tracks, prev_bev=d["prev_bev"].to(device), prev_ts=d["prev_ts"])


@dataclass
class TrainLifecycle:
    """The training-time track lifecycle (``uniad.model.matcher.next_slots``), used in train mode only.

    drop / fp_ratio: MOTR's random track drop and false-positive track rates; birth_score: the
    score a matched detection needs to be born as a training track (0: every matched detection
    is, as in MOTR); active_dist: a training track ends once its centre is that many metres off
    its instance (0: never); background_dist: a training track that far or farther off its
    instance is background in the loss and its instance is matched anew (0: never;
    ``uniad.model.matcher.assign_targets``); false_births: unmatched detections scoring at least this
    are born as false training tracks, kept as background while the runtime would report them
    (0: never).
    """

    drop: float = 0.1
    fp_ratio: float = 0.3
    birth_score: float = 0.0
    active_dist: float = 0.0
    background_dist: float = 0.0
    false_births: float = 0.0


class ClipLoop:
    """Runs clips through ``model`` and returns ``criterion``'s losses.

    Args:
        model: the network (``build_uniad``).
        criterion: its losses (None: ``build_criterion(model)``).
        lifecycle: the training track lifecycle (None: the defaults).
    """

    def __init__(
        self,
        model: UniAD,
        criterion: UniADCriterion | None = None,
        lifecycle: TrainLifecycle | None = None,
    ) -> None:
        self.model = model
        self.criterion = build_criterion(model) if criterion is None else criterion
        self.lifecycle = TrainLifecycle() if lifecycle is None else lifecycle

    def forward_train(
        self,
        clip: list[dict[str, Tensor]],
        stage: int,
        trace: list[dict[str, Any]] | None = None,
    ) -> dict[str, Tensor]:
        """Losses of one temporal clip (batch size 1), frames in time order.

        Args:
            clip: per-frame dicts of tensors (docs/DESIGN.md, "Dataset sample"; no batch dim):
                images (6, 3, Hi, Wi) normalised, ego2img (6, 4, 4), prev2curr (4, 4),
                can_bus (18,), command (), gt_boxes (N, 9), gt_labels (N,), gt_instance_ids (N,),
                gt_future_traj (N, 12, 2), gt_future_valid (N, 12), map targets, occupancy
                (5, H, W), ego_future_traj (6, 2), ego_future_valid (6,), ego_size (3,),
                scene_start (); optional gt_past_traj (N, 4, 2) / gt_past_valid (N, 4).
            stage: 1 (track + map) or 2 (all five tasks; image and BEV encoders frozen).
            trace: if a list is given, one dict per frame is appended (for tests and
                debugging): ``bev``, ``track`` (TrackFormer outputs), ``target`` (Nq,) GT index
                per candidate, ``slot_gt_ids`` (Nt,) / ``slot_mask`` (Nt,) of the slots after
                the frame, ``agent_queries``, ``map`` and in stage 2 ``motion``, ``occ``,
                ``planner`` outputs.

        Returns:
            ``{name: scalar}`` per loss term (mean over frames) and ``"loss"``, their sum.
        """
        return self._forward_clip(clip, stage, trace, None)[0]

    def forward_stream(
        self,
        clip: list[dict[str, Tensor]],
        stage: int,
        carry: StreamCarry | None,
        trace: list[dict[str, Any]] | None = None,
    ) -> tuple[dict[str, Tensor], StreamCarry]:
        """``forward_train`` for a clip that continues the previous clip of its scene.

        ``carry`` is what the previous clip returned (its first frame's ``prev2curr`` and
        timestamp must follow that clip's last frame), or None at a scene's first clip. The
        track slots and the BEV history then live as long as in a stream, not one clip: the
        runtime keeps a track for tens of frames, and a model trained only on clips of a few
        frames has never seen an older track (docs/MODEL.md, difference 11). Returns the
        losses and the carry for the next clip, detached.
        """
        return self._forward_clip(clip, stage, trace, carry)

    def _forward_clip(
        self,
        clip: list[dict[str, Tensor]],
        stage: int,
        trace: list[dict[str, Any]] | None,
        carry: StreamCarry | None,
    ) -> tuple[dict[str, Tensor], StreamCarry]:
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage!r}")
        if not clip:
            raise ValueError("forward_train needs a clip of at least one frame")
        model = self.model
        dev = next(model.parameters()).device
        cfg = model.config
        d, nt, hw = cfg.embed_dims, model.track_capacity, cfg.bev.bev_h * cfg.bev.bev_w
        totals: dict[str, Tensor] = {}
        tracks = TrainTracks.empty(nt, d, model.memory_len, dev)
        prev_bev = torch.zeros(1, hw, d, device=dev)
        prev_valid = torch.zeros(1, device=dev)
        prev_ts: int | None = None
        if carry is not None:
            tracks, prev_bev, prev_ts = carry.tracks, carry.prev_bev, carry.prev_ts
            prev_valid = torch.ones(1, device=dev)
        for t, raw in enumerate(clip):
            fr = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in raw.items()}
            if (t > 0 or carry is not None) and bool(_scalar(fr.get("scene_start", False))):
                tracks = TrainTracks.empty(nt, d, model.memory_len, dev)
                prev_valid = torch.zeros(1, device=dev)
            prev2curr = fr["prev2curr"].float()[None]
            ts = fr.get("timestamp_us")
            ts = None if ts is None else int(_scalar(ts))
            dt = 0.0 if ts is None or prev_ts is None else (ts - prev_ts) / 1e6
            prev_ts = ts
            enc_grad = stage == 1 and torch.is_grad_enabled()
            with torch.set_grad_enabled(enc_grad):
                bev = model.encode_bev(
                    fr["images"].float()[None],
                    fr["ego2img"].float()[None],
                    prev_bev,
                    prev_valid,
                    prev2curr,
                    fr["can_bus"].float()[None],
                )
            losses, tracks, frame_out = self._frame(bev, fr, tracks, prev2curr, stage, dt)
            if trace is not None:
                frame_out["bev"] = bev
                trace.append(frame_out)
            for k, v in losses.items():
                totals[k] = totals.get(k, 0.0) + v / len(clip)
            prev_bev, prev_valid = bev.detach(), torch.ones(1, device=dev)
        totals["loss"] = sum(totals.values())
        return totals, StreamCarry(tracks=tracks.detach(), prev_bev=prev_bev, prev_ts=prev_ts)

    def _frame(
        self,
        bev: Tensor,
        fr: dict[str, Any],
        tracks: TrainTracks,
        prev2curr: Tensor,
        stage: int,
        dt_s: float = 0.0,
    ) -> tuple[dict[str, Tensor], TrainTracks, dict[str, Tensor]]:
        """One frame: losses, the next slots, and the frame's outputs.

        ``dt_s``: seconds since the previous frame of the clip (the velocity update's step).
        """
        model, crit = self.model, self.criterion
        if stage == 2 and model.config.planner.plan_only:
            return self._plan_only(bev, fr), tracks, {}
        dev = bev.device
        th = model.track_head
        nd, nt = th.num_det_queries, model.track_capacity
        # outside train mode (losses of an evaluation) every lifecycle option is off
        life = self.lifecycle if model.training else TrainLifecycle(drop=0.0, fp_ratio=0.0)
        gt = BoxTargets.of_frame(fr, dev)

        # --- TrackFormer -------------------------------------------------------------------
        vel = tracks.velocity if model.config.track.velocity_update else None
        ref = compensate_refs(tracks.ref, prev2curr, th, vel, dt_s)
        out = th(bev, tracks.query, ref, tracks.mask, return_aux=True)
        last = out["aux"][-1]
        target = assign_targets(
            last["cls_logits"][0, : nd + nt],
            last["box_code"][0, : nd + nt],
            tracks.gt_ids,
            tracks.mask[0],
            gt.ids,
            gt.labels,
            gt.code,
            nd,
            background_dist=life.background_dist,
        )
        cand_valid = torch.cat([torch.ones(nd, device=dev), tracks.mask[0]])
        losses = crit.track(out, fr, gt, target, cand_valid)

        # --- next slots (training twin of the runtime lifecycle) + memory bank + QIM -------
        scores = out["cls_logits"][0].detach().sigmoid().max(-1).values  # (Nq,)
        plan = next_slots(
            target,
            gt.ids,
            scores,
            out["box_code"][0, :, :2].detach(),
            nd,
            nt,
            drop_prob=life.drop,
            fp_ratio=life.fp_ratio,
            birth_score=life.birth_score,
            gt_centers=gt.code[:, :2],
            active_dist=life.active_dist,
            false_births=life.false_births,
            slot_mask=tracks.mask[0],
        )
        src = plan.source.clamp(min=0)
        m = plan.mask[None]  # (1, Nt)
        slot_feat = out["query_feat"][:, src] * m[..., None]
        slot_pos = out["query_pos"][:, src] * m[..., None]
        slot_ref = out["ref_points"][:, src].detach() * m[..., None]
        slot_vel = out["box_code"][:, src, BOX_CODE_VELOCITY].detach() * m[..., None]
        keep = plan.continued[None, :, None].float()  # memory of continuing slots is kept
        memory = tracks.memory * keep[..., None]
        memory_mask = tracks.memory_mask * keep
        upd = model.track_update(slot_feat, slot_pos, m, memory, memory_mask)
        next_tracks = TrainTracks(
            query=upd["next_track_query"],
            ref=slot_ref,
            mask=m,
            gt_ids=plan.gt_ids,
            memory=torch.cat([memory[:, :, 1:], upd["memory_entry"][:, :, None]], dim=2),
            memory_mask=torch.cat([memory_mask[:, :, 1:], m[..., None]], dim=2),
            velocity=slot_vel,
        )
        frame_out: dict[str, Any] = {
            "track": out,
            "target": target,
            "slot_gt_ids": plan.gt_ids,
            "slot_mask": plan.mask,
            "agent_queries": upd["agent_queries"],
        }

        # --- MapFormer --------------------------------------------------------------------
        map_out = model.seg_head(bev)
        losses.update(crit.map(map_out, fr))
        frame_out["map"] = map_out

        if stage == 2:
            losses.update(
                self._stage2(bev, fr, out, plan, upd["agent_queries"], map_out, frame_out)
            )
        return losses, next_tracks, frame_out

    def _stage2(
        self,
        bev: Tensor,
        fr: dict[str, Any],
        track_out: dict[str, Any],
        plan: SlotPlan,
        agent_queries: Tensor,
        map_out: dict[str, Any],
        frame_out: dict[str, Any],
    ) -> dict[str, Tensor]:
        """Motion, occupancy and planning of one frame (stage 2) and their losses.

        The heads see what the runtime gives them: the slots' decoded boxes and predicted
        labels (no gradient), the live-slot mask, map queries with score >= ``MAP_QUERY_SCORE``.
        Targets come from the GT instance each slot follows (``plan.gt_ids``).
        """
        model, crit = self.model, self.criterion
        nt = model.track_capacity
        m = plan.mask[None]  # (1, Nt)
        src = plan.source.clamp(min=0)
        agent_boxes = decode_box_code(track_out["box_code"][:, src]) * m[..., None]  # (1, Nt, 9)
        agent_labels = track_out["cls_logits"][:, src].detach().argmax(-1)  # (1, Nt)
        sdc_query = track_out["sdc_query"]  # (1, 1, D)
        sdc_box = decode_box_code(track_out["sdc_box_code"])  # (1, 1, 9)
        map_scores = map_out["map_cls_logits"].detach().sigmoid().max(-1).values  # (1, M)
        map_mask = (map_scores >= MAP_QUERY_SCORE).float()

        mo = model.motion_head(
            bev,
            agent_queries,
            agent_boxes,
            agent_labels,
            m,
            sdc_query,
            sdc_box,
            map_out["map_queries"],
            map_out["map_boxes"],
            map_mask,
        )
        losses = crit.motion(mo, fr, plan.gt_ids, plan.mask)
        oo = model.occ_head(bev, agent_queries, mo["motion_queries"][:, :nt], agent_boxes, m)
        losses.update(crit.occupancy(oo, fr, plan.gt_ids, plan.mask))
        pl = model.planning_head(
            bev, sdc_query, mo["motion_queries"][:, nt], fr["command"].long().reshape(1)
        )
        frame_out.update(motion=mo, occ=oo, planner=pl)
        losses.update(crit.planning(pl["plan"][0], fr))
        return losses

    def _plan_only(self, bev: Tensor, fr: dict[str, Any]) -> dict[str, Tensor]:
        """Stage 2 of the planning-only ablation: the planning loss of the BEV-only planner."""
        cfg = self.model.config
        d, k = cfg.embed_dims, cfg.motion.num_modes
        unused = bev.new_zeros(1, 1, d)  # the plan-only head ignores its query inputs
        pl = self.model.planning_head(
            bev, unused, unused.expand(1, k, d), fr["command"].long().reshape(1)
        )
        return self.criterion.planning(pl["plan"][0], fr)


def decode_box_code(code: Tensor) -> Tensor:
    """(..., 10) box codes -> (..., 9) BOX_FIELDS boxes (no gradient; via the shared numpy codec)."""
    shape = code.shape[:-1]
    boxes = decode_boxes(code.detach().reshape(-1, 10).cpu().numpy())
    return torch.from_numpy(boxes).to(code.device).reshape(*shape, 9)


def _scalar(v: Any) -> Any:
    return v.item() if isinstance(v, Tensor) else v

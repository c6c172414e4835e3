"""UniAD assembled: image encoder, BEV encoder, TrackFormer, memory bank + QIM, MapFormer,
MotionFormer, OccFormer and the Planner, with the end-to-end training forward.

Attribute names follow the official model where it has one (``query_interact``,
``memory_bank``, ``seg_head``, ``motion_head``, ``occ_head``, ``planning_head``); the official
``img_backbone`` / ``img_neck`` live in ``image_encoder.backbone`` / ``.neck``, the official
``pts_bbox_head`` is split into ``bev_encoder`` (its ``transformer.encoder``, BEV queries and
embeddings) and ``track_head`` (its decoder and branches, plus the official top-level
``query_embedding`` and ``reference_points``). ``model.checkpoint.official_mapping`` lists the
correspondence tensor by tensor.

Inference does not go through this class: the runtime orchestrator runs the per-task graphs of
``model.graphs`` (the same modules). ``forward_train`` runs a clip the way the runtime runs a
stream (fixed Nt track slots with masks, the previous BEV warped by ``prev2curr``, slot
reference points compensated for ego motion), with the training twin of the track lifecycle
(``model.matcher``: slots follow GT instance ids).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from uniad.conventions import (
    BOX_CODE_VELOCITY,
    MAP_QUERY_SCORE,
    MAP_THING_CLASSES,
    class_index,
    decode_boxes,
    encode_boxes,
)
from uniad.model.bev_encoder import build_bev_encoder, build_image_encoder
from uniad.model.config import UniADConfig
from uniad.model.losses.track_loss import TrackLoss
from uniad.model.matcher import assign_targets, next_slots
from uniad.model.memory_bank import MemoryBank
from uniad.model.query_interaction import QueryInteractionModule
from uniad.model.track_former import TrackFormer, compensate_refs

#: Stage-1 modules (tracking + mapping, with the image and BEV encoders).
STAGE1_MODULES = (
    "image_encoder",
    "bev_encoder",
    "track_head",
    "memory_bank",
    "query_interact",
    "seg_head",
)
#: Modules frozen in stage 2 (the paper freezes the image and BEV encoders).
STAGE2_FROZEN = ("image_encoder", "bev_encoder")
#: Modules trained only in stage 2.
STAGE2_ONLY = ("motion_head", "occ_head", "planning_head")
#: Map queries below this score are masked out of motion (the runtime's ``motion_map_score``).
MAP_SCORE = MAP_QUERY_SCORE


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
    (``UniAD.forward_stream``): the track slots, the last BEV (1, HW, D) and its timestamp, all
    detached (truncated back-propagation: gradients stay inside a clip)."""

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


class UniAD(nn.Module):
    """The whole model. Built by ``build_uniad(cfg)``; see the module docstring for names.

    Args (modules, as built by the factories): image_encoder, bev_encoder, track_head,
    memory_bank, query_interact, seg_head, motion_head, occ_head, planning_head; the track
    criterion (``criterion``, holding the official ``code_weights``); track_capacity Nt,
    memory_len L; qim_drop / qim_fp_ratio: MOTR's training-time track drop and false-positive
    track rates; qim_birth_score: the score a matched detection needs to be born as a training
    track (0: every matched detection is, as in MOTR); qim_active_dist: a training track ends
    once its centre is that many metres off its instance (0: never; ``model.matcher.next_slots``);
    qim_background_dist: a training track that far or farther off its instance is background in
    the loss and its instance is matched anew (0: never; ``model.matcher.assign_targets``);
    qim_false_births: unmatched detections scoring at least this are born as false training
    tracks, kept as background while the runtime would report them (0: never;
    ``model.matcher.next_slots``).
    """

    def __init__(
        self,
        *,
        config: UniADConfig,
        image_encoder: nn.Module,
        bev_encoder: nn.Module,
        track_head: TrackFormer,
        memory_bank: MemoryBank,
        query_interact: QueryInteractionModule,
        seg_head: nn.Module,
        motion_head: nn.Module,
        occ_head: nn.Module,
        planning_head: nn.Module,
        criterion: TrackLoss,
        track_capacity: int,
        memory_len: int,
        qim_drop: float = 0.1,
        qim_fp_ratio: float = 0.3,
        qim_birth_score: float = 0.0,
        qim_active_dist: float = 0.0,
        qim_background_dist: float = 0.0,
        qim_false_births: float = 0.0,
    ) -> None:
        super().__init__()
        self.config = config
        self.image_encoder = image_encoder
        self.bev_encoder = bev_encoder
        self.track_head = track_head
        self.memory_bank = memory_bank
        self.query_interact = query_interact
        self.seg_head = seg_head
        self.motion_head = motion_head
        self.occ_head = occ_head
        self.planning_head = planning_head
        self.criterion = criterion  # the official name of the track criterion
        self.track_capacity, self.memory_len = track_capacity, memory_len
        self.qim_drop, self.qim_fp_ratio = qim_drop, qim_fp_ratio
        self.qim_birth_score, self.qim_active_dist = qim_birth_score, qim_active_dist
        self.qim_background_dist = qim_background_dist
        self.qim_false_births = qim_false_births
        self.sdc_label = class_index("car")
        self._stage = 1

    # --- per-graph pieces (model.graphs wraps exactly these) -------------------------------
    def encode_bev(
        self,
        images: Tensor,
        ego2img: Tensor,
        prev_bev: Tensor,
        prev_bev_valid: Tensor,
        prev2curr: Tensor,
        can_bus: Tensor,
    ) -> Tensor:
        """The ``bev_encoder`` graph: images (B, 6, 3, Hi, Wi) ... -> bev (B, H*W, D)."""
        feats = self.image_encoder(images)
        return self.bev_encoder(feats, ego2img, prev_bev, prev_bev_valid, prev2curr, can_bus)

    def track_update(
        self,
        query_feat: Tensor,
        query_pos: Tensor,
        track_mask: Tensor,
        memory: Tensor,
        memory_mask: Tensor,
    ) -> dict[str, Tensor]:
        """The ``track_update`` graph (memory bank, then QIM) over the Nt slots.

        Args: query_feat / query_pos (B, Nt, D) of the slots, track_mask (B, Nt), memory
        (B, Nt, L, D) newest last, memory_mask (B, Nt, L).

        Returns: ``agent_queries`` (B, Nt, D) Q_A, ``next_track_query`` (B, Nt, 2D),
        ``memory_entry`` (B, Nt, D).
        """
        agent_queries, entry = self.memory_bank(query_feat, track_mask, memory, memory_mask)
        nxt = self.query_interact(agent_queries, query_feat, query_pos, track_mask)
        return {"agent_queries": agent_queries, "next_track_query": nxt, "memory_entry": entry}

    # --- training --------------------------------------------------------------------------
    def freeze_for_stage(self, stage: int, freeze_track: bool = False) -> None:
        """Set ``requires_grad`` for a training stage.

        Stage 1: image encoder, BEV encoder, TrackFormer (+ memory bank, QIM) and MapFormer
        train; the motion, occupancy and planning heads are frozen (they get no loss).
        Stage 2: everything trains except the image encoder and the BEV encoder (paper Sec. 4).
        ``freeze_track`` (stage 2 only, not in the paper) also freezes TrackFormer, the memory
        bank, QIM and MapFormer: stage 2 then trains motion, occupancy and planning on stage 1's
        tracks and map as they are. With ``config.planner.plan_only`` (the planning-only
        ablation) stage 2 trains the planning head alone.
        """
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage!r}")
        self._stage = stage
        frozen = STAGE2_ONLY if stage == 1 else STAGE2_FROZEN
        if stage == 2 and freeze_track:
            frozen = STAGE1_MODULES
        if stage == 2 and self.config.planner.plan_only:
            frozen = tuple(n for n, _ in self.named_children() if n != "planning_head")
        for name, module in self.named_children():
            trainable = name not in frozen
            for p in module.parameters():
                p.requires_grad_(trainable)

    def set_motion_anchors(
        self, trajectories: np.ndarray, labels: np.ndarray, seed: int = 0
    ) -> None:
        """k-means agent-level anchors from training trajectories into the motion head.

        trajectories (N, T, 2) in each agent's own frame, labels (N,) class indices.
        """
        from uniad.model.anchors import compute_kmeans_anchors

        anchors = compute_kmeans_anchors(
            trajectories, labels, num_modes=self.config.motion.num_modes, seed=seed
        )
        self.motion_head.set_anchors(anchors)

    def forward(self, clip: list[dict[str, Tensor]], stage: int = 1) -> dict[str, Tensor]:
        """Alias of ``forward_train`` (the model has no eager inference path)."""
        return self.forward_train(clip, stage)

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
        dev = next(self.parameters()).device
        cfg = self.config
        d, nt, hw = cfg.embed_dims, self.track_capacity, cfg.bev.bev_h * cfg.bev.bev_w
        totals: dict[str, Tensor] = {}
        tracks = TrainTracks.empty(nt, d, self.memory_len, dev)
        prev_bev = torch.zeros(1, hw, d, device=dev)
        prev_valid = torch.zeros(1, device=dev)
        prev_ts: int | None = None
        if carry is not None:
            tracks, prev_bev, prev_ts = carry.tracks, carry.prev_bev, carry.prev_ts
            prev_valid = torch.ones(1, device=dev)
        for t, raw in enumerate(clip):
            fr = {k: (v.to(dev) if isinstance(v, Tensor) else v) for k, v in raw.items()}
            if (t > 0 or carry is not None) and bool(_scalar(fr.get("scene_start", False))):
                tracks = TrainTracks.empty(nt, d, self.memory_len, dev)
                prev_valid = torch.zeros(1, device=dev)
            prev2curr = fr["prev2curr"].float()[None]
            ts = fr.get("timestamp_us")
            ts = None if ts is None else int(_scalar(ts))
            dt = 0.0 if ts is None or prev_ts is None else (ts - prev_ts) / 1e6
            prev_ts = ts
            enc_grad = stage == 1 and torch.is_grad_enabled()
            with torch.set_grad_enabled(enc_grad):
                bev = self.encode_bev(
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
        """One frame of ``forward_train``: losses, the next slots, and the frame's outputs.

        ``dt_s``: seconds since the previous frame of the clip (the velocity update's step).
        """
        if stage == 2 and self.config.planner.plan_only:
            return self._plan_only(bev, fr), tracks, {}
        dev = bev.device
        th = self.track_head
        nd, nt = th.num_det_queries, self.track_capacity
        gt_boxes = fr["gt_boxes"].float().reshape(-1, 9)
        gt_labels = fr["gt_labels"].long().reshape(-1)
        gt_ids = fr["gt_instance_ids"].long().reshape(-1)
        gt_code = torch.from_numpy(encode_boxes(gt_boxes.cpu().numpy())).to(dev)

        # --- TrackFormer -------------------------------------------------------------------
        vel = tracks.velocity if self.config.track.velocity_update else None
        ref = compensate_refs(tracks.ref, prev2curr, th, vel, dt_s)
        out = th(bev, tracks.query, ref, tracks.mask, return_aux=True)
        last = out["aux"][-1]
        target = assign_targets(
            last["cls_logits"][0, : nd + nt],
            last["box_code"][0, : nd + nt],
            tracks.gt_ids,
            tracks.mask[0],
            gt_ids,
            gt_labels,
            gt_code,
            nd,
            background_dist=self.qim_background_dist if self.training else 0.0,
        )
        cand_valid = torch.cat([torch.ones(nd, device=dev), tracks.mask[0]])
        traj_t, traj_v = self._traj_targets(fr, gt_boxes)
        losses = self.criterion(
            out["aux"],
            target,
            cand_valid,
            gt_labels,
            gt_code,
            self._sdc_code(fr).to(dev),
            self.sdc_label,
            traj_t,
            traj_v,
        )
        if "heatmap" in out:
            losses["track_heatmap"] = self.criterion.heatmap(
                out["heatmap"][0], gt_boxes, gt_labels, th.pc_range, th.bev_hw
            )

        # --- next slots (training twin of the runtime lifecycle) + memory bank + QIM -------
        scores = out["cls_logits"][0].detach().sigmoid().max(-1).values  # (Nq,)
        plan = next_slots(
            target,
            gt_ids,
            scores,
            out["box_code"][0, :, :2].detach(),
            nd,
            nt,
            drop_prob=self.qim_drop if self.training else 0.0,
            fp_ratio=self.qim_fp_ratio if self.training else 0.0,
            birth_score=self.qim_birth_score if self.training else 0.0,
            gt_centers=gt_code[:, :2],
            active_dist=self.qim_active_dist if self.training else 0.0,
            false_births=self.qim_false_births if self.training else 0.0,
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
        upd = self.track_update(slot_feat, slot_pos, m, memory, memory_mask)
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
        map_out = self.seg_head(bev)
        losses.update(self._map_losses(map_out, fr))
        frame_out["map"] = map_out

        if stage == 2:
            losses.update(
                self._stage2(bev, fr, out, plan, upd["agent_queries"], map_out, frame_out)
            )
        return losses, next_tracks, frame_out

    def _plan_only(self, bev: Tensor, fr: dict[str, Any]) -> dict[str, Tensor]:
        """Stage 2 of the planning-only ablation: the planning loss of the BEV-only planner."""
        d, k = self.config.embed_dims, self.config.motion.num_modes
        unused = bev.new_zeros(1, 1, d)  # the plan-only head ignores its query inputs
        pl = self.planning_head(
            bev, unused, unused.expand(1, k, d), fr["command"].long().reshape(1)
        )
        return self._planning_loss(pl["plan"][0], fr)

    # --- targets -----------------------------------------------------------------------------
    def _sdc_code(self, fr: dict[str, Any]) -> Tensor:
        """(10,) encoded ego box: centred on the ego origin, yaw 0, can-bus velocity."""
        return torch.from_numpy(encode_boxes(_ego_box(fr)[None]))[0]

    def _traj_targets(self, fr: dict[str, Any], gt_boxes: Tensor) -> tuple[Tensor, Tensor]:
        """Targets of ``past_traj_reg_branches``: (G, past + fut, 2) offsets from the centre.

        Past steps from ``gt_past_traj`` (oldest first) when the sample has it, else masked;
        future steps are the first ``fut_steps`` of ``gt_future_traj``.
        """
        th = self.track_head
        g = gt_boxes.shape[0]
        c = gt_boxes[:, None, :2]
        fut = _rows(fr["gt_future_traj"].float(), g)[:, : th.fut_steps] - c
        fut_v = _rows(fr["gt_future_valid"].float(), g)[:, : th.fut_steps]
        if "gt_past_traj" in fr and "gt_past_valid" in fr:
            past = _rows(fr["gt_past_traj"].float(), g)[:, -th.past_steps :] - c
            past_v = _rows(fr["gt_past_valid"].float(), g)[:, -th.past_steps :]
        else:
            past = gt_boxes.new_zeros(g, th.past_steps, 2)
            past_v = gt_boxes.new_zeros(g, th.past_steps)
        return torch.cat([past, fut], 1), torch.cat([past_v, fut_v], 1)

    def _map_losses(self, map_out: dict[str, Any], fr: dict[str, Any]) -> dict[str, Tensor]:
        """MapFormer losses (``model.losses.map_loss``); zero when the sample has no map."""
        from uniad.model.losses.map_loss import map_loss

        if not bool(_scalar(fr.get("has_map", True))):
            return {"map_cls": map_out["map_cls_logits"].sum() * 0.0}
        ds = self.config.map.mask_downsample
        stuff = fr["map_masks"][len(MAP_THING_CLASSES) :].float()[None]  # (1, S, H, W)
        if ds > 1:
            stuff = F.max_pool2d(stuff, ds)
        return map_loss(
            map_out,
            fr["map_thing_labels"].long().reshape(-1),
            fr["map_thing_masks"].bool(),
            stuff[0] > 0.5,
        )

    def _stage2(
        self,
        bev: Tensor,
        fr: dict[str, Any],
        track_out: dict[str, Any],
        plan: Any,
        agent_queries: Tensor,
        map_out: dict[str, Any],
        frame_out: dict[str, Any],
    ) -> dict[str, Tensor]:
        """Motion, occupancy and planning losses of one frame (stage 2).

        The heads see what the runtime gives them: the slots' decoded boxes and predicted
        labels (no gradient), the live-slot mask, map queries with score >= ``MAP_SCORE``.
        Targets come from the GT instance each slot follows (``plan.gt_ids``).
        """
        from uniad.model.losses.motion_loss import motion_loss
        from uniad.model.losses.occ_loss import occ_loss

        dev = bev.device
        nt = self.track_capacity
        steps = self.config.motion.steps
        m = plan.mask[None]  # (1, Nt)
        src = plan.source.clamp(min=0)
        agent_boxes = decode_box_code(track_out["box_code"][:, src]) * m[..., None]  # (1, Nt, 9)
        agent_labels = track_out["cls_logits"][:, src].detach().argmax(-1)  # (1, Nt)
        sdc_query = track_out["sdc_query"]  # (1, 1, D)
        sdc_box = decode_box_code(track_out["sdc_box_code"])  # (1, 1, 9)
        map_scores = map_out["map_cls_logits"].detach().sigmoid().max(-1).values  # (1, M)
        map_mask = (map_scores >= MAP_SCORE).float()

        mo = self.motion_head(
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

        # targets of the slots: the GT instance each live slot follows in this frame
        gt_ids = fr["gt_instance_ids"].long().reshape(-1)
        slot_gt = plan.gt_ids  # (Nt,)
        eq = (slot_gt[:, None] == gt_ids[None, :]) & (slot_gt[:, None] >= 0)  # (Nt, G)
        matched = eq.any(1) & (plan.mask > 0.5)  # (Nt,)
        gidx = (
            eq.float().argmax(1)
            if gt_ids.numel()
            else torch.zeros(nt, dtype=torch.long, device=dev)
        )
        g = gt_ids.numel()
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
        losses = motion_loss(
            mo,
            torch.cat([slot_traj, ego_traj]),
            torch.cat([slot_valid, ego_valid]),
            torch.cat([matched, torch.ones(1, dtype=torch.bool, device=dev)]),
        )

        oo = self.occ_head(bev, agent_queries, mo["motion_queries"][:, :nt], agent_boxes, m)
        occ_valid = fr.get("occupancy_valid")
        if occ_valid is None or bool(torch.as_tensor(occ_valid).all()):
            ids = torch.where(matched, slot_gt, torch.zeros_like(slot_gt))
            losses.update(occ_loss(oo["occ_logits"][0], fr["occupancy"], ids, oo["mask_logits"][0]))
        else:  # the scene ends inside the occupancy horizon: no target for the missing steps
            losses.update({"occ_bce": oo["occ_logits"].sum() * 0.0})

        pl = self.planning_head(
            bev, sdc_query, mo["motion_queries"][:, nt], fr["command"].long().reshape(1)
        )
        frame_out.update(motion=mo, occ=oo, planner=pl)
        losses.update(self._planning_loss(pl["plan"][0], fr))
        return losses

    def _planning_loss(self, plan: Tensor, fr: dict[str, Any]) -> dict[str, Tensor]:
        """Planning losses of the plan (T_p, 2) against the frame's ego future and GT agents."""
        from uniad.model.losses.planning_loss import planning_loss

        tp = self.config.planner.steps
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


def _rows(x: Tensor, g: int) -> Tensor:
    """A per-GT array with its G rows checked: (G, ...) as given, also for G = 0."""
    if x.shape[0] != g:
        raise ValueError(
            f"a per-box target has {x.shape[0]} rows but the frame has {g} gt_boxes; the "
            "dataset must give every per-box array in gt_boxes order"
        )
    return x


def _scalar(v: Any) -> Any:
    return v.item() if isinstance(v, Tensor) else v


def _ego_box(fr: dict[str, Any]) -> np.ndarray:
    """(9,) BOX_FIELDS box of the ego vehicle in its own frame (origin, yaw 0)."""
    size = fr["ego_size"].detach().cpu().numpy().astype(np.float32).reshape(3)
    can = fr["can_bus"].detach().cpu().numpy().astype(np.float32).reshape(-1)
    vx, vy = (float(can[5]), float(can[6])) if can.shape[0] > 6 else (0.0, 0.0)
    return np.array([0.0, 0.0, size[2] / 2, size[0], size[1], size[2], 0.0, vx, vy], np.float32)


def decode_box_code(code: Tensor) -> Tensor:
    """(..., 10) box codes -> (..., 9) BOX_FIELDS boxes (no gradient; via the shared numpy codec)."""
    shape = code.shape[:-1]
    boxes = decode_boxes(code.detach().reshape(-1, 10).cpu().numpy())
    return torch.from_numpy(boxes).to(code.device).reshape(*shape, 9)


def build_track_head(cfg: UniADConfig) -> TrackFormer:
    """The TrackFormer of a config (``cfg.track``, the BEV grid and ``bev.z_range``)."""
    t, g = cfg.track, cfg.grid()
    z0, z1 = cfg.bev.z_range
    return TrackFormer(
        embed_dims=cfg.embed_dims,
        num_det_queries=t.num_det_queries,
        num_classes=t.num_classes,
        decoder_layers=t.decoder_layers,
        num_heads=t.num_heads,
        num_points=t.points,
        ffn_dim=t.ffn_dim,
        bev_hw=(cfg.bev.bev_h, cfg.bev.bev_w),
        pc_range=(g.x_min, g.y_min, float(z0), g.x_max, g.y_max, float(z1)),
        query_init=t.query_init,
    )


def build_uniad(cfg: UniADConfig) -> UniAD:
    """The full model of a config (the only place that reads the config)."""
    from uniad.model.map_former import build_map_former
    from uniad.model.motion_former import build_motion_head
    from uniad.model.occ_former import build_occ_head
    from uniad.model.planner import build_planning_head

    d, t = cfg.embed_dims, cfg.track
    if cfg.max_agents != t.track_capacity:
        raise ValueError(
            f"motion.max_agents ({cfg.max_agents}) must equal track.track_capacity "
            f"({t.track_capacity}): the agents of MotionFormer are the track slots; set "
            "max_agents = 0 (same as the capacity)"
        )
    # the official memory bank and QIM use 8 heads and D-wide FFNs at D = 256
    return UniAD(
        config=cfg,
        image_encoder=build_image_encoder(cfg),
        bev_encoder=build_bev_encoder(cfg),
        track_head=build_track_head(cfg),
        memory_bank=MemoryBank(embed_dims=d, num_heads=t.num_heads, hidden_dim=d),
        query_interact=QueryInteractionModule(embed_dims=d, num_heads=t.num_heads, ffn_dim=d),
        seg_head=build_map_former(cfg),
        motion_head=build_motion_head(cfg),
        occ_head=build_occ_head(cfg),
        planning_head=build_planning_head(cfg),
        criterion=TrackLoss(
            num_classes=t.num_classes, heatmap_weight=t.heatmap_weight, alpha=t.focal_alpha
        ),
        track_capacity=t.track_capacity,
        memory_len=t.memory_bank_len,
    )

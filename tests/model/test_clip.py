"""The clip loop (``ClipLoop.forward_train``) on a 3-frame clip: losses, gradients per head,
track ids across frames."""

from __future__ import annotations

import pytest
import torch

from uniad.conventions import MAP_CLASSES
from uniad.graph_spec import symbols
from uniad.model.clip import ClipLoop, TrainLifecycle
from uniad.model.config import nano
from uniad.model.graphs import rig_ego2img
from uniad.model.uniad import STAGE1_MODULES, STAGE2_FROZEN, STAGE2_ONLY, build_uniad

pytestmark = pytest.mark.usefixtures("one_torch_thread")


CAR, PEDESTRIAN = 0, 8


def synthetic_clip(cfg, n_frames: int = 3, seed: int = 0) -> list[dict]:
    """A clip with the ClipDataset keys: random images, the default rig, a few known agents.

    The ego drives 2 m per frame along +x. Instance 11 (car) is 10 m ahead and drives at
    2 m/s; instance 12 (pedestrian) stands still; instance 13 (car) appears from frame 1 on.
    """
    g = torch.Generator().manual_seed(seed)
    hi, wi = cfg.image_size_hw
    h, w = cfg.bev.bev_h, cfg.bev.bev_w
    r = cfg.bev.range_m
    res = 2 * r / w
    e2i = torch.from_numpy(rig_ego2img((hi, wi)))
    step = torch.eye(4)
    step[0, 3] = -2.0  # previous ego frame -> current: old points are 2 m further back
    clip = []
    for t in range(n_frames):
        boxes = [[10.0 + t, 3.0, 0.8, 1.9, 4.5, 1.6, 0.0, 2.0, 0.0]]
        labels, ids = [CAR], [11]
        boxes.append([-5.0 - 2.0 * t, -4.0, 0.9, 0.6, 0.6, 1.8, 0.3, 0.0, 0.0])
        labels.append(PEDESTRIAN)
        ids.append(12)
        if t >= 1:
            boxes.append([20.0, -8.0, 0.8, 1.9, 4.5, 1.6, 1.0, 0.0, 0.0])
            labels.append(CAR)
            ids.append(13)
        b = torch.tensor(boxes)
        n = b.shape[0]
        steps = torch.arange(1, 13, dtype=torch.float32)[None, :, None] * 0.5
        fut = b[:, None, :2] + steps * b[:, None, 7:9]
        past = b[:, None, :2] - torch.arange(4, 0, -1.0)[None, :, None] * 0.5 * b[:, None, 7:9]
        occ = torch.zeros(5, h, w, dtype=torch.int64)
        for i in range(n):
            for s in range(5):
                ix = int((b[i, 0] + b[i, 7] * 0.5 * s + r) / res)
                iy = int((b[i, 1] + b[i, 8] * 0.5 * s + r) / res)
                occ[s, max(iy - 1, 0) : iy + 2, max(ix - 1, 0) : ix + 2] = ids[i]
        map_masks = torch.zeros(len(MAP_CLASSES), h, w, dtype=torch.bool)
        map_masks[0, h // 2 + 3, :] = True  # a lane divider along x
        map_masks[1, h // 2 - 6, :] = True  # a road boundary
        map_masks[3, h // 2 - 6 : h // 2 + 6, :] = True  # drivable area
        clip.append(
            {
                "images": torch.randn(6, 3, hi, wi, generator=g),
                "ego2img": e2i.clone(),
                "prev2curr": torch.eye(4) if t == 0 else step.clone(),
                "can_bus": torch.zeros(18),
                "command": torch.tensor(2),
                "gt_boxes": b,
                "gt_labels": torch.tensor(labels),
                "gt_instance_ids": torch.tensor(ids),
                "gt_future_traj": fut,
                "gt_future_valid": torch.ones(n, 12, dtype=torch.bool),
                "gt_past_traj": past,
                "gt_past_valid": torch.ones(n, 4, dtype=torch.bool),
                "map_masks": map_masks,
                "map_thing_labels": torch.tensor([0, 1]),
                "map_thing_masks": map_masks[:2].clone(),
                "has_map": True,
                "occupancy": occ,
                "occupancy_valid": torch.ones(5, dtype=torch.bool),
                "ego_future_traj": torch.stack([torch.arange(1, 7) * 2.0, torch.zeros(6)], -1),
                "ego_future_valid": torch.ones(6, dtype=torch.bool),
                "ego_size": torch.tensor([1.85, 4.08, 1.5]),
                "scene_start": t == 0,
                "timestamp_us": 1_600_000_000_000_000 + t * 500_000,
            }
        )
    return clip


@pytest.fixture(scope="module")
def cfg():
    return nano()


def _grad_sum(module: torch.nn.Module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


def _run(
    cfg,
    clip,
    stage,
    deterministic_slots=False,
    birth_score=0.0,
    active_dist=0.0,
    background_dist=0.0,
    false_births=0.0,
):
    torch.manual_seed(0)
    model = build_uniad(cfg)
    life = TrainLifecycle(
        birth_score=birth_score,
        active_dist=active_dist,
        background_dist=background_dist,
        false_births=false_births,
    )
    if deterministic_slots:
        life.drop = life.fp_ratio = 0.0  # no random track drop / false positives
    model.freeze_for_stage(stage)
    model.train()
    trace: list[dict] = []
    losses = ClipLoop(model, lifecycle=life).forward_train(clip, stage=stage, trace=trace)
    losses["loss"].backward()
    return model, losses, trace


# one run per stage, shared by the tests (the CPU is shared: keep the suite small)
@pytest.fixture(scope="module")
def stage1(cfg):
    return _run(cfg, synthetic_clip(cfg), stage=1, deterministic_slots=True)


@pytest.fixture(scope="module")
def stage2(cfg):
    return _run(cfg, synthetic_clip(cfg), stage=2)


def test_stage1_trains_encoders_track_and_map_only(stage1):
    model, losses, _ = stage1
    assert torch.isfinite(losses["loss"])
    assert {"track_cls", "track_box", "track_sdc", "map_cls", "map_mask_dice"} <= set(losses)
    assert not any(k.startswith(("motion", "occ", "plan")) for k in losses)
    total = sum(v.detach() for k, v in losses.items() if k != "loss")
    assert torch.allclose(losses["loss"].detach(), total)
    for name in STAGE1_MODULES:
        assert _grad_sum(getattr(model, name)) > 0, f"{name} got no gradient in stage 1"
    for name in STAGE2_ONLY:
        mod = getattr(model, name)
        assert not any(p.requires_grad for p in mod.parameters()), f"{name} trainable in stage 1"
        assert _grad_sum(mod) == 0


def test_stage2_trains_every_head_with_frozen_encoders(stage2):
    model, losses, trace = stage2
    assert torch.isfinite(losses["loss"])
    for prefix in ("track_", "map_", "motion_", "occ_", "plan_"):
        assert any(k.startswith(prefix) for k in losses), f"no {prefix}* loss in stage 2"
    for name in ("track_head", "memory_bank", "query_interact", "seg_head", *STAGE2_ONLY):
        assert _grad_sum(getattr(model, name)) > 0, f"{name} got no gradient in stage 2"
    for name in STAGE2_FROZEN:
        mod = getattr(model, name)
        assert not any(p.requires_grad for p in mod.parameters())
        assert all(p.grad is None for p in mod.parameters()), f"{name} got gradient in stage 2"
    assert not trace[0]["bev"].requires_grad  # encoders run without a graph in stage 2


def test_outputs_have_documented_shapes(stage2, cfg):
    _, _, trace = stage2
    s = symbols(cfg.to_dict())
    d, nq, nt, k = s["D"], s["Nq"], s["Nt"], s["K"]
    assert len(trace) == 3
    for fr in trace:
        assert fr["bev"].shape == (1, s["H"] * s["W"], d)
        tr = fr["track"]
        assert tr["cls_logits"].shape == (1, nq, s["C"])
        assert tr["box_code"].shape == (1, nq, 10)
        assert tr["ref_points"].shape == (1, nq, 3)
        assert tr["sdc_box_code"].shape == (1, 1, 10) and tr["sdc_query"].shape == (1, 1, d)
        assert len(tr["aux"]) == cfg.track.decoder_layers
        assert fr["agent_queries"].shape == (1, nt, d)
        assert fr["map"]["map_queries"].shape == (1, s["M"], d)
        assert fr["motion"]["traj"].shape == (1, s["Na"] + 1, k, s["T"], 5)
        assert fr["occ"]["occ_logits"].shape == (1, s["Na"], s["To"], s["H"], s["W"])
        assert fr["planner"]["plan"].shape == (1, s["Tp"], 2)


def test_track_ids_are_carried_from_frame_to_frame(stage1, cfg):
    _, _, trace = stage1
    nd = cfg.track.num_det_queries
    gt_ids_per_frame = [[11, 12], [11, 12, 13], [11, 12, 13]]
    slots = []
    for t, fr in enumerate(trace):
        ids = fr["slot_gt_ids"][fr["slot_mask"] > 0.5].tolist()
        assert sorted(ids) == gt_ids_per_frame[t], f"frame {t}: slots follow {ids}"
        slots.append({int(i): s for s, i in enumerate(fr["slot_gt_ids"].tolist()) if i >= 0})
    # an instance keeps its slot while it exists; 13 gets a new slot when it appears
    assert slots[0][11] == slots[1][11] == slots[2][11]
    assert slots[0][12] == slots[1][12] == slots[2][12]
    assert slots[1][13] == slots[2][13] and slots[1][13] not in (slots[0][11], slots[0][12])
    # frames 1 and 2: the followed instances are targets of their slot, not of a detection query
    for t in (1, 2):
        target = trace[t]["target"]
        gt_ids = torch.tensor(gt_ids_per_frame[t])
        det_targets = target[:nd]
        for inst in (11, 12):
            assert gt_ids[target[nd + slots[t - 1][inst]]] == inst
            hit = (det_targets >= 0) & (gt_ids[det_targets.clamp(min=0)] == inst)
            assert not hit.any(), f"instance {inst} matched to a detection query in frame {t}"
    # instance 13 was new in frame 1: matched to exactly one detection query
    assert int((trace[1]["target"][:nd] == 2).sum()) == 1


@pytest.mark.parametrize("velocity_update", [True, False])
def test_slot_reference_points_take_the_velocity_step(cfg, monkeypatch, velocity_update):
    import copy

    import uniad.model.clip as clip_mod

    calls = []
    real = clip_mod.compensate_refs

    def spy(ref, prev2curr, track, velocity=None, dt_s=0.0):
        calls.append((None if velocity is None else velocity.clone(), dt_s))
        return real(ref, prev2curr, track, velocity, dt_s)

    monkeypatch.setattr(clip_mod, "compensate_refs", spy)
    c = copy.deepcopy(cfg)
    c.track.velocity_update = velocity_update
    _, _, trace = _run(c, synthetic_clip(c, n_frames=2), stage=1, deterministic_slots=True)
    assert [dt for _, dt in calls] == [0.0, 0.5]  # seconds since the clip's previous frame
    if not velocity_update:
        assert all(v is None for v, _ in calls)
        return
    # frame 1 moves each live slot by the velocity its frame-0 candidate predicted: with no
    # random drop or false positives the slots are exactly the GT-matched candidates
    vel = calls[1][0][0]  # (Nt, 2)
    live = trace[0]["slot_mask"] > 0.5
    assert live.sum() == 2 and not vel[~live].any()
    matched = torch.nonzero(trace[0]["target"] >= 0).flatten()
    expected = trace[0]["track"]["box_code"][0, matched, 8:10]
    assert torch.allclose(
        torch.sort(vel[live].flatten()).values, torch.sort(expected.flatten()).values
    )


def test_scene_start_resets_tracks(cfg):
    clip = synthetic_clip(cfg, n_frames=2)
    clip[1]["scene_start"] = True
    _, _, trace = _run(cfg, clip, stage=1, deterministic_slots=True)
    # after the reset every instance is matched to a detection query again, no slot is live
    target = trace[1]["target"]
    nd = cfg.track.num_det_queries
    assert int((target[:nd] >= 0).sum()) == 3 and int((target[nd:] >= 0).sum()) == 0


def test_birth_score_leaves_unborn_objects_to_the_detection_queries(cfg):
    nd = cfg.track.num_det_queries
    # no candidate of an untrained model scores 1: nothing is born, so in frame 1 every
    # instance is again a detection query's target (as in a stream, where only detections
    # that reach TRACK_NEW_SCORE become tracks)
    _, losses, trace = _run(
        cfg, synthetic_clip(cfg, n_frames=2), stage=1, deterministic_slots=True, birth_score=1.0
    )
    assert torch.isfinite(losses["loss"])
    assert float(trace[0]["slot_mask"].sum()) == 0
    target = trace[1]["target"]
    assert int((target[:nd] >= 0).sum()) == 3 and int((target[nd:] >= 0).sum()) == 0
    # the default (0) births every matched detection, as MOTR does
    _, _, born = _run(cfg, synthetic_clip(cfg, n_frames=2), stage=1, deterministic_slots=True)
    assert float(born[0]["slot_mask"].sum()) == 2


def test_active_dist_ends_tracks_off_their_instance(cfg):
    nd = cfg.track.num_det_queries
    # no untrained box is within 1 um of its instance: every followed instance is dropped
    # after the frame it was a slot's target in, and goes back to a detection query
    _, _, trace = _run(
        cfg, synthetic_clip(cfg), stage=1, deterministic_slots=True, active_dist=1e-6
    )
    assert sorted(trace[0]["slot_gt_ids"][trace[0]["slot_mask"] > 0.5].tolist()) == [11, 12]
    # frame 1: 11 and 12 were the slots' targets and are dropped; 13 (new) is born
    assert trace[1]["slot_gt_ids"][trace[1]["slot_mask"] > 0.5].tolist() == [13]
    assert int((trace[1]["target"][nd:] >= 0).sum()) == 2
    # frame 2: 11 and 12 are detection-query targets again
    assert int((trace[2]["target"][:nd] >= 0).sum()) == 2


def test_background_dist_makes_tracks_off_their_instance_background(cfg):
    nd = cfg.track.num_det_queries
    # no untrained box is within 1 um of its instance: from frame 1 on, every slot is
    # background and its instance goes to a detection query in the same frame
    _, losses, trace = _run(
        cfg, synthetic_clip(cfg), stage=1, deterministic_slots=True, background_dist=1e-6
    )
    assert torch.isfinite(losses["loss"])
    followed = trace[0]["slot_gt_ids"][trace[0]["slot_mask"] > 0.5]
    assert sorted(followed.tolist()) == [11, 12]
    assert int((trace[1]["target"][nd:] >= 0).sum()) == 0  # no slot keeps its instance
    frame1_ids = set(trace[1]["target"][:nd][trace[1]["target"][:nd] >= 0].tolist())
    assert len(frame1_ids) == int((trace[1]["target"][:nd] >= 0).sum()) == 3  # 11, 12, 13
    # the default keeps them (as in the test above without active_dist)
    _, _, kept = _run(cfg, synthetic_clip(cfg), stage=1, deterministic_slots=True)
    assert int((kept[1]["target"][nd:] >= 0).sum()) == 2


def test_false_births_fill_free_slots_with_tracks_of_no_instance(cfg):
    nt = cfg.track.track_capacity
    # every unmatched detection reaches a 1e-6 birth score: the slots the instances leave free
    # take false tracks, which follow no instance and are background in the next frame
    _, losses, trace = _run(
        cfg, synthetic_clip(cfg), stage=1, deterministic_slots=True, false_births=1e-6
    )
    assert torch.isfinite(losses["loss"])
    ids, mask = trace[0]["slot_gt_ids"], trace[0]["slot_mask"]
    assert float(mask.sum()) == nt  # every slot is live
    assert sorted(ids[ids >= 0].tolist()) == [11, 12]
    false = (mask > 0.5) & (ids < 0)
    assert int(false.sum()) == nt - 2
    nd = cfg.track.num_det_queries
    assert int((trace[1]["target"][nd:][false] >= 0).sum()) == 0
    # the default births only the matched detections
    _, _, plain = _run(cfg, synthetic_clip(cfg), stage=1, deterministic_slots=True)
    assert float(plain[0]["slot_mask"].sum()) == 2


def test_streamed_clips_continue_as_one_clip(cfg):
    """A clip cut in two and streamed (the carry from the first half into the second) gives the
    second half the same slots, targets and outputs as the uncut clip; without the carry the
    second half starts with empty slots."""
    torch.manual_seed(0)
    model = build_uniad(cfg)
    loop = ClipLoop(model, lifecycle=TrainLifecycle(drop=0.0, fp_ratio=0.0))
    model.freeze_for_stage(1)
    model.train()
    clip = synthetic_clip(cfg)
    nd = cfg.track.num_det_queries
    whole: list[dict] = []
    with torch.no_grad():
        loop.forward_train(clip, stage=1, trace=whole)
        first, carry = loop.forward_stream(clip[:1], 1, None)
        streamed: list[dict] = []
        _, carry = loop.forward_stream(clip[1:], 1, carry, trace=streamed)
        cold: list[dict] = []
        loop.forward_train(clip[1:], stage=1, trace=cold)
    assert torch.isfinite(first["loss"])
    for a, b in zip(whole[1:], streamed, strict=True):
        assert torch.equal(a["target"], b["target"])
        assert torch.equal(a["slot_gt_ids"], b["slot_gt_ids"])
        torch.testing.assert_close(a["track"]["box_code"], b["track"]["box_code"])
        torch.testing.assert_close(a["bev"], b["bev"])
    assert int((streamed[0]["target"][nd:] >= 0).sum()) == 2  # 11 and 12 stay in their slots
    assert int((cold[0]["target"][nd:] >= 0).sum()) == 0  # a fresh clip has no slots
    assert sorted(carry.tracks.gt_ids[carry.tracks.gt_ids >= 0].tolist()) == [11, 12, 13]
    assert not carry.tracks.query.requires_grad and not carry.prev_bev.requires_grad


def test_frames_without_objects_or_map(cfg):
    clip = synthetic_clip(cfg, n_frames=2)
    empty = clip[1]
    g = 0
    empty["gt_boxes"] = torch.zeros(g, 9)
    empty["gt_labels"] = empty["gt_instance_ids"] = torch.zeros(g, dtype=torch.int64)
    empty["gt_future_traj"] = torch.zeros(g, 12, 2)
    empty["gt_future_valid"] = torch.zeros(g, 12, dtype=torch.bool)
    empty["gt_past_traj"] = torch.zeros(g, 4, 2)
    empty["gt_past_valid"] = torch.zeros(g, 4, dtype=torch.bool)
    empty["occupancy"] = torch.zeros_like(empty["occupancy"])
    empty["map_thing_labels"] = torch.zeros(0, dtype=torch.int64)
    empty["map_thing_masks"] = torch.zeros(0, *empty["map_masks"].shape[1:], dtype=torch.bool)
    empty["has_map"] = False
    clip[0]["occupancy_valid"][-1] = False  # the scene ends inside the occupancy horizon
    _, losses, trace = _run(cfg, clip, stage=2, deterministic_slots=True)
    assert torch.isfinite(losses["loss"])
    # nothing to follow in the empty frame: every slot ends
    assert float(trace[1]["slot_mask"].sum()) == 0


def test_bad_stage_and_empty_clip_are_rejected(cfg):
    loop = ClipLoop(build_uniad(cfg))
    with pytest.raises(ValueError, match="stage must be 1 or 2"):
        loop.forward_train(synthetic_clip(cfg, n_frames=1), stage=3)
    with pytest.raises(ValueError, match="at least one frame"):
        loop.forward_train([], stage=1)


@pytest.mark.slow  # generates the small_world dataroot (shared, session-scoped)
def test_real_clip_from_small_world(small_dataset, cfg):
    """The ClipDataset's real frames go through both stages with finite losses."""
    from uniad.model.dataset import ClipDataset

    clips = ClipDataset(small_dataset, cfg, split="all", clip_len=3)
    assert len(clips) > 0
    for stage in (1, 2):
        _, losses, _ = _run(cfg, clips[0], stage=stage)
        assert torch.isfinite(losses["loss"]), f"stage {stage}: {losses}"

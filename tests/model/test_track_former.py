"""TrackFormer, memory bank, QIM and the matcher: behaviour from the outside."""

from __future__ import annotations

import pytest
import torch

from uniad.model.matcher import assign_targets, hungarian_match, next_slots
from uniad.model.memory_bank import MemoryBank
from uniad.model.query_interaction import QueryInteractionModule
from uniad.model.track_former import TrackFormer, compensate_refs

pytestmark = pytest.mark.usefixtures("one_torch_thread")


D, ND, NT, C = 32, 16, 8, 10
PC = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def _track_former(decoder_layers: int, **overrides) -> TrackFormer:
    """A small TrackFormer (D=32, 16 detection queries, 10 classes, a 20 x 20 BEV)."""
    kwargs = dict(
        embed_dims=D,
        num_det_queries=ND,
        num_classes=C,
        decoder_layers=decoder_layers,
        num_heads=4,
        num_points=4,
        ffn_dim=64,
        bev_hw=(20, 20),
        pc_range=PC,
    )
    return TrackFormer(**{**kwargs, **overrides})


@pytest.fixture(scope="module")
def track() -> TrackFormer:
    torch.manual_seed(0)
    return _track_former(decoder_layers=2).eval()


def _inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    bev = torch.randn(1, 400, D, generator=g)
    tq = torch.randn(1, NT, 2 * D, generator=g)
    tr = 0.2 + 0.6 * torch.rand(1, NT, 3, generator=g)
    tm = torch.zeros(1, NT)
    tm[0, :3] = 1.0
    return bev, tq, tr, tm


def test_track_outputs_shapes_and_box_frame(track):
    bev, tq, tr, tm = _inputs()
    out = track(bev, tq, tr, tm, return_aux=True)
    nq = ND + NT
    assert out["cls_logits"].shape == (1, nq, C)
    assert out["box_code"].shape == (1, nq, 10)
    assert out["query_feat"].shape == out["query_pos"].shape == (1, nq, D)
    assert out["sdc_box_code"].shape == (1, 1, 10) and out["sdc_query"].shape == (1, 1, D)
    assert len(out["aux"]) == 2 and out["aux"][0]["cls_logits"].shape == (1, nq + 1, C)
    ref = out["ref_points"]
    assert ref.min() >= 0 and ref.max() <= 1
    # box centre (x, y, z in metres) is the refined reference point on the BEV range
    xyz = track.denormalize(ref)
    assert torch.allclose(out["box_code"][..., 0:2], xyz[..., 0:2], atol=1e-4)
    assert torch.allclose(out["box_code"][..., 4], xyz[..., 2], atol=1e-4)
    # the slots' positional queries pass through unchanged
    assert torch.equal(out["query_pos"][:, ND:], tq[..., :D])


def test_empty_slots_do_not_change_live_candidates(track):
    bev, tq, tr, tm = _inputs()
    a = track(bev, tq, tr, tm)
    tq2, tr2 = tq.clone(), tr.clone()
    tq2[0, 3:] = torch.randn(NT - 3, 2 * D) * 5  # garbage in the empty slots
    tr2[0, 3:] = torch.rand(NT - 3, 3)
    b = track(bev, tq2, tr2, tm)
    live = slice(0, ND + 3)
    for k in ("cls_logits", "box_code", "query_feat"):
        assert torch.allclose(a[k][:, live], b[k][:, live], atol=1e-5), k
    assert torch.allclose(a["sdc_box_code"], b["sdc_box_code"], atol=1e-5)
    # while a live slot's query does change the others (self-attention is real)
    tq3 = tq.clone()
    tq3[0, 0] += 3.0
    c = track(bev, tq3, tr, tm)
    assert not torch.allclose(a["cls_logits"][:, :ND], c["cls_logits"][:, :ND], atol=1e-5)


def test_memory_bank_refines_only_slots_with_fresh_memory():
    torch.manual_seed(0)
    mb = MemoryBank(embed_dims=D, num_heads=4, hidden_dim=D)
    embed, mem = torch.randn(1, 4, D), torch.randn(1, 4, 3, D)
    tm = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    mm = torch.tensor([[[0, 1, 1], [1, 1, 0], [0, 0, 0], [1, 1, 1]]], dtype=torch.float32)
    aq, entry = mb(embed, tm, mem, mm)
    assert not torch.allclose(aq[0, 0], embed[0, 0])  # newest entry valid: refined
    for s in (1, 2, 3):  # stale memory, no memory, or dead slot: unchanged
        assert torch.allclose(aq[0, s], embed[0, s])
    assert torch.allclose(entry, mb.save_proj(aq))
    # masked memory entries are ignored
    mem2 = mem.clone()
    mem2[0, 0, 0] += 10.0
    assert torch.allclose(mb(embed, tm, mem2, mm)[0][0, 0], aq[0, 0], atol=1e-5)


def test_qim_next_queries_zero_for_empty_slots_and_update_live():
    torch.manual_seed(0)
    qim = QueryInteractionModule(embed_dims=D, num_heads=4, ffn_dim=D)
    aq, feat, pos = torch.randn(1, 4, D), torch.randn(1, 4, D), torch.randn(1, 4, D)
    tm = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    nxt = qim(aq, feat, pos, tm)
    assert nxt.shape == (1, 4, 2 * D)
    assert torch.count_nonzero(nxt[0, 2:]) == 0
    assert not torch.allclose(nxt[0, 0, :D], pos[0, 0])
    # an empty slot's content does not reach the live ones
    aq2 = aq.clone()
    aq2[0, 3] += 7.0
    assert torch.allclose(qim(aq2, feat, pos, tm)[0, :2], nxt[0, :2], atol=1e-5)


def test_compensate_refs_moves_points_with_the_ego():
    track = _track_former(decoder_layers=1)
    xyz = torch.tensor([[[10.0, 3.0, 0.5]]])
    ref = track.normalize(xyz)
    p2c = torch.eye(4)[None]
    p2c[0, 0, 3] = -2.0  # ego drove 2 m forward
    p2c[0, :2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]]) @ p2c[0, :2, :2]  # and turned 90 deg
    out = track.denormalize(compensate_refs(ref, p2c, track))
    # R(90 deg) @ (10, 3) + (-2, 0) = (-5, 10); z unchanged
    assert torch.allclose(out, torch.tensor([[[-5.0, 10.0, 0.5]]]), atol=1e-4)


def test_compensate_refs_moves_points_by_velocity_first():
    # the official velo_update: the point moves by v * dt in the previous ego frame, then
    # the ego motion applies
    track = _track_former(decoder_layers=1)
    ref = track.normalize(torch.tensor([[[10.0, 3.0, 0.5], [-4.0, 1.0, 0.0]]]))
    p2c = torch.eye(4)[None]
    p2c[0, 0, 3] = -2.0
    vel = torch.tensor([[[4.0, -2.0], [0.0, 0.0]]])
    out = track.denormalize(compensate_refs(ref, p2c, track, vel, 0.5))
    # (10 + 2, 3 - 1) - (2, 0) = (10, 2); the still point only moves with the ego
    assert torch.allclose(out[0, 0], torch.tensor([10.0, 2.0, 0.5]), atol=1e-4)
    assert torch.allclose(out[0, 1], torch.tensor([-6.0, 1.0, 0.0]), atol=1e-4)
    # without a velocity (or dt 0) it is the ego-motion-only compensation
    assert torch.allclose(
        compensate_refs(ref, p2c, track, vel, 0.0), compensate_refs(ref, p2c, track)
    )


def test_hungarian_match_picks_the_obvious_assignment():
    logits = torch.full((4, C), -5.0)
    logits[1, 0] = logits[3, 8] = 5.0
    boxes = torch.zeros(4, 10)
    boxes[1, :2] = torch.tensor([10.0, 3.0])
    boxes[3, :2] = torch.tensor([-5.0, -4.0])
    gt = torch.zeros(2, 10)
    gt[0, :2] = torch.tensor([-5.0, -4.0])
    gt[1, :2] = torch.tensor([10.0, 3.0])
    rows, cols = hungarian_match(logits, boxes, torch.tensor([8, 0]), gt)
    assert dict(zip(rows.tolist(), cols.tolist(), strict=True)) == {1: 1, 3: 0}


def test_assign_targets_inherits_ids_and_matches_only_new_objects():
    nd, nt = 4, 3
    logits = torch.full((nd + nt, C), -5.0)
    boxes = torch.zeros(nd + nt, 10)
    gt_ids = torch.tensor([7, 9])
    gt_code = torch.zeros(2, 10)
    gt_code[1, :2] = torch.tensor([5.0, 5.0])
    boxes[2, :2] = torch.tensor([5.0, 5.0])  # detection 2 sits on instance 9
    boxes[0, :2] = torch.tensor([0.0, 0.0])  # detection 0 sits on instance 7 (already tracked)
    slot_ids = torch.tensor([-1, 7, 3])  # slot 1 follows 7, slot 2 follows a vanished id
    slot_mask = torch.tensor([0.0, 1.0, 1.0])
    target = assign_targets(
        logits, boxes, slot_ids, slot_mask, gt_ids, torch.tensor([0, 0]), gt_code, nd
    )
    assert target[nd + 1] == 0  # inherited, whatever the boxes say
    assert target[nd + 2] == -1  # its instance is gone: background
    assert target[2] == 1 and int((target[:nd] >= 0).sum()) == 1  # only the new one is matched
    assert target[nd + 0] == -1


def test_assign_targets_makes_tracks_off_their_instance_background():
    nd, nt = 3, 2
    logits = torch.full((nd + nt, C), -5.0)
    boxes = torch.zeros(nd + nt, 10)
    gt_ids = torch.tensor([7, 9])
    gt_code = torch.zeros(2, 10)
    gt_code[0, :2] = torch.tensor([10.0, 0.0])
    gt_code[1, :2] = torch.tensor([-20.0, 5.0])
    boxes[nd + 0, :2] = torch.tensor([11.0, 0.5])  # slot 0 follows 7, 1.1 m off: on it
    boxes[nd + 1, :2] = torch.tensor([-20.0, 8.0])  # slot 1 follows 9, 3 m off: drifted
    boxes[1, :2] = torch.tensor([-20.0, 5.2])  # detection 1 sits on instance 9
    slot_ids, slot_mask = torch.tensor([7, 9]), torch.ones(nt)
    args = (logits, boxes, slot_ids, slot_mask, gt_ids, torch.tensor([0, 0]), gt_code, nd)
    target = assign_targets(*args, background_dist=2.0)
    assert target[nd + 0] == 0  # on its instance: still its positive
    assert target[nd + 1] == -1  # drifted: background, its score is taught to fall
    assert target[1] == 1 and int((target[:nd] >= 0).sum()) == 1  # 9 matched anew
    # without background_dist both slots keep their instances wherever their boxes are
    inherited = assign_targets(*args)
    assert inherited[nd:].tolist() == [0, 1] and int((inherited[:nd] >= 0).sum()) == 0


def test_next_slots_keeps_positions_and_fills_free_slots():
    nd, nt = 4, 3
    target = torch.tensor([-1, -1, 1, -1, -1, 0, -1])  # det 2 -> gt 1; slot 1 -> gt 0
    gt_ids = torch.tensor([7, 9])
    scores = torch.rand(nd + nt)
    centers = torch.zeros(nd + nt, 2)
    plan = next_slots(target, gt_ids, scores, centers, nd, nt)
    assert plan.source.tolist() == [2, nd + 1, -1]
    assert plan.gt_ids.tolist() == [9, 7, -1]
    assert plan.mask.tolist() == [1.0, 1.0, 0.0]
    assert plan.continued.tolist() == [False, True, False]
    # full drop removes every track; fp_ratio 1 adds the unmatched detection nearest to a track
    dropped = next_slots(target, gt_ids, scores, centers, nd, nt, drop_prob=1.0)
    assert float(dropped.mask.sum()) == 0
    centers[3] = torch.tensor([0.1, 0.0])
    centers[0] = torch.tensor([30.0, 0.0])
    centers[1] = torch.tensor([-30.0, 0.0])
    fp = next_slots(target, gt_ids, scores, centers, nd, nt, fp_ratio=1.0)
    assert fp.source.tolist() == [2, nd + 1, 3] and fp.gt_ids.tolist() == [9, 7, -1]


def test_next_slots_births_only_detections_that_reach_birth_score():
    nd, nt = 4, 3
    target = torch.tensor([0, -1, 1, -1, -1, 2, -1])  # det 0 -> gt 0, det 2 -> gt 1; slot 1 -> gt 2
    gt_ids = torch.tensor([5, 6, 7])
    scores = torch.tensor([0.6, 0.9, 0.2, 0.1, 0.0, 0.05, 0.0])
    centers = torch.zeros(nd + nt, 2)
    plan = next_slots(target, gt_ids, scores, centers, nd, nt, birth_score=0.4)
    # det 2 (0.2) stays unborn: its object is the detection queries' target next frame; the
    # continuing slot keeps its object whatever its score
    assert plan.source.tolist() == [0, nd + 1, -1]
    assert plan.gt_ids.tolist() == [5, 7, -1]
    assert plan.continued.tolist() == [False, True, False]
    every = next_slots(target, gt_ids, scores, centers, nd, nt)
    assert sorted(every.source.tolist()) == [0, 2, nd + 1]


def test_next_slots_ends_tracks_that_drifted_off_their_instance():
    nd, nt = 2, 3
    target = torch.tensor([-1, -1, 0, 1, -1])  # slot 0 -> gt 0, slot 1 -> gt 1
    gt_ids = torch.tensor([4, 5])
    gt_centers = torch.tensor([[10.0, 0.0], [-20.0, 5.0]])
    centers = torch.zeros(nd + nt, 2)
    centers[nd + 0] = torch.tensor([11.0, 0.5])  # 1.1 m off: on its object
    centers[nd + 1] = torch.tensor([-20.0, 8.0])  # 3 m off: drifted
    scores = torch.full((nd + nt,), 0.9)
    plan = next_slots(
        target, gt_ids, scores, centers, nd, nt, gt_centers=gt_centers, active_dist=2.0
    )
    assert plan.source.tolist() == [nd + 0, -1, -1] and plan.gt_ids.tolist() == [4, -1, -1]
    # without active_dist both continue, whatever the distance (MOTR without its IoU test)
    assert next_slots(target, gt_ids, scores, centers, nd, nt).source.tolist() == [2, 3, -1]
    with pytest.raises(ValueError, match="gt_centers"):
        next_slots(target, gt_ids, scores, centers, nd, nt, active_dist=2.0)


def test_next_slots_births_false_tracks_and_keeps_them_while_the_runtime_would_report_them():
    nd, nt = 4, 4
    # det 0 -> gt 0; dets 1 (0.7) and 2 (0.3) unmatched; slot 0 -> gt 1, slot 1 live without a
    # target (scoring 0.5), slot 2 live without a target (scoring 0.2), slot 3 free
    target = torch.tensor([0, -1, -1, -1, 1, -1, -1, -1])
    gt_ids = torch.tensor([5, 6])
    scores = torch.tensor([0.8, 0.7, 0.3, 0.1, 0.9, 0.5, 0.2, 0.0])
    centers = torch.zeros(nd + nt, 2)
    slot_mask = torch.tensor([1.0, 1.0, 1.0, 0.0])
    plan = next_slots(
        target, gt_ids, scores, centers, nd, nt, false_births=0.4, slot_mask=slot_mask
    )
    # slot 1 carries on as a false track (0.5 >= TRACK_OUTPUT_SCORE), slot 2 (0.2) ends; det 0
    # is born for its instance, det 1 (0.7) as a false track, det 2 (0.3) is not born
    assert plan.source.tolist() == [nd + 0, nd + 1, 0, 1]
    assert plan.gt_ids.tolist() == [6, -1, 5, -1]
    assert plan.continued.tolist() == [True, True, False, False]
    # without false_births only tracked instances and matched detections hold slots
    plain = next_slots(target, gt_ids, scores, centers, nd, nt)
    assert plain.source.tolist() == [nd + 0, 0, -1, -1]
    with pytest.raises(ValueError, match="slot_mask"):
        next_slots(target, gt_ids, scores, centers, nd, nt, false_births=0.4)


def _heatmap_former() -> TrackFormer:
    torch.manual_seed(0)
    return _track_former(1, query_init="bev_heatmap").eval()


def _heatmap_reads_channel_0(tf: TrackFormer, bias: float) -> None:
    """Every class logit of a cell becomes relu(feature channel 0) + ``bias``."""
    with torch.no_grad():
        for m in tf.heatmap_branch:
            if isinstance(m, torch.nn.Linear):
                m.weight.zero_()
                m.bias.zero_()
        tf.heatmap_branch[0].weight[0, 0] = 1.0
        tf.heatmap_branch[2].weight[:, 0] = 1.0
        tf.heatmap_branch[2].bias.fill_(bias)


def test_bev_heatmap_queries_start_at_the_heatmap_peaks():
    tf = _heatmap_former()
    # plant 3 peaks on a low background
    _heatmap_reads_channel_0(tf, bias=-5.0)
    bev = torch.zeros(1, 400, D)
    peaks = [(3, 4), (10, 15), (17, 2)]  # (row = y, col = x)
    for i, (r, c) in enumerate(peaks):
        bev[0, r * 20 + c, 0] = 10.0 - i
        bev[0, r * 20 + c + 1, 0] = 9.5 - i  # a neighbour: not a local maximum, not picked early
    sel = tf.select_queries(bev)
    picked = sel["index"][0, :3].tolist()
    assert picked == [r * 20 + c for r, c in peaks]
    xy = tf.denormalize(torch.cat([sel["ref_xy"][0, :3], torch.full((3, 1), 0.5)], -1))[:, :2]
    cell = 102.4 / 20
    for (r, c), (x, y) in zip(peaks, xy.tolist(), strict=True):
        assert x == pytest.approx(-51.2 + (c + 0.5) * cell, abs=1e-4)
        assert y == pytest.approx(-51.2 + (r + 0.5) * cell, abs=1e-4)
    assert torch.equal(sel["feat"][0, 0], bev[0, picked[0]])
    assert len(set(sel["index"][0].tolist())) == ND  # no cell twice
    # the detection queries' first reference points are those cells
    tq, tr, tm = torch.zeros(1, NT, 2 * D), torch.full((1, NT, 3), 0.5), torch.zeros(1, NT)
    out = tf(bev, tq, tr, tm, return_aux=True)
    assert out["heatmap"].shape == (1, 400, C)
    assert out["cls_logits"].shape == (1, ND + NT, C)
    # class logits = cls branch + the heatmap logits of the candidate's cell
    with torch.no_grad():
        for br in tf.cls_branches:
            br[-1].weight.zero_()
            br[-1].bias.zero_()
    tm[0, 0] = 1.0
    tr[0, 0, :2] = torch.tensor([(4 + 0.5) / 20, (3 + 0.5) / 20])  # slot 0 on cell (3, 4)
    out = tf(bev, tq, tr, tm, return_aux=True)
    hm = out["heatmap"][0]
    torch.testing.assert_close(out["cls_logits"][0, :3], hm[picked[:3]])
    torch.testing.assert_close(out["cls_logits"][0, ND], hm[3 * 20 + 4])
    assert out["aux"][0]["cls_logits"][0, -1].abs().max() == 0  # the ego query: no prior


def test_bev_heatmap_gets_gradient_and_rejects_too_many_queries():
    tf = _heatmap_former().train()
    bev = torch.randn(1, 400, D, requires_grad=True)
    tq, tr, tm = torch.zeros(1, NT, 2 * D), torch.full((1, NT, 3), 0.5), torch.zeros(1, NT)
    out = tf(bev, tq, tr, tm, return_aux=True)
    (out["heatmap"].sum() + out["cls_logits"].sum()).backward()
    assert tf.heatmap_branch[0].weight.grad.abs().sum() > 0
    assert tf.select_feat[0].weight.grad.abs().sum() > 0
    assert bev.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="exceeds the BEV cells"):
        _track_former(1, num_det_queries=500, query_init="bev_heatmap")
    with pytest.raises(ValueError, match="query_init"):
        _track_former(1, num_det_queries=4, query_init="anchors")


def test_bev_query_selection_ranks_like_the_reference_on_a_base_sized_grid():
    """Peaks first, then the logit quantised to 1/16 (clamped at +-LOGIT_CLAMP), then the lower
    cell: the int32 key must not overflow on 200 x 200 cells with logits far outside +-64."""
    import numpy as np

    from uniad.model.track_former import LOGIT_CLAMP

    torch.manual_seed(0)
    h = w = 200
    tf = _track_former(1, query_init="bev_heatmap", bev_hw=(h, w), num_det_queries=300).eval()
    _heatmap_reads_channel_0(tf, bias=-100.0)
    g = torch.Generator().manual_seed(1)
    bev = torch.zeros(1, h * w, D)
    bev[0, :, 0] = torch.rand(h * w, generator=g) * 200.0  # logits in [-100, 100]
    bev[0, :5000, 0] = torch.floor(bev[0, :5000, 0])  # many exact ties
    with torch.no_grad():
        sel = tf.select_queries(bev)
        logit = tf.heatmap_branch(bev)[0].amax(-1).numpy().astype(np.float64)
    q = np.floor(np.clip(logit, -LOGIT_CLAMP, LOGIT_CLAMP) * 16.0).reshape(h, w)
    pad = np.pad(q, 1, constant_values=-np.inf)
    pooled = np.max([pad[i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=0)
    peak = (q >= pooled).reshape(-1)
    cells = np.arange(h * w)
    order = np.lexsort((cells, -q.reshape(-1), -peak.astype(int)))  # last key sorts first
    assert sel["index"][0].tolist() == order[:300].tolist()

"""The official tracking stage's pieces against their formulas written out.

- velo_update: a track's reference point (sigmoid space over the point-cloud range) goes to
  metres, moves by velocity x dt, through lidar2global of the previous frame and global2lidar
  of the current one, back to [0, 1]; the runtime does it with the LiDAR-frame prev2curr.
- the slot reference z: the logit ``reference_points(query_pos)[2]`` of the slot's query.
- QIM: the content update is added to the slot's input content query (residual), the memory
  bank refines the decoder output embedding.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from uniad.conventions import BEVGrid
from uniad.ego_motion import prev2curr
from uniad.geometry import transform
from uniad.graph_spec import graph_specs
from uniad.model.config import OFFICIAL_TRACK_CAPACITY, official
from uniad.model.graphs import OfficialTrackGraph, OfficialTrackUpdateGraph, TrackUpdateGraph
from uniad.model.layers import inverse_sigmoid
from uniad.model.memory_bank import MemoryBank
from uniad.model.query_interaction import QueryInteractionModule
from uniad.model.track_former import TrackFormer
from uniad.official import lidar2ego_matrix
from uniad.runtime.tracker import compensate_refs

PC = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
D, ND, NT = 16, 6, 5


def _official_velo_update(ref01, vel, l2g_r1, l2g_t1, l2g_r2, l2g_t2, dt):
    """The official formula in the official row-vector convention (l2g_r = R_lidar2global^T)."""
    lo, hi = np.array(PC[:3]), np.array(PC[3:])
    p = ref01 * (hi - lo) + lo
    p = p + np.concatenate([vel, np.zeros((len(vel), 1))], 1) * dt
    p = p @ l2g_r1 + l2g_t1 - l2g_t2
    p = p @ np.linalg.inv(l2g_r2)
    return (p - lo) / (hi - lo)


def test_velo_update_matches_the_official_formula() -> None:
    rng = np.random.default_rng(1)
    l2e = lidar2ego_matrix()
    e2g1 = transform([600.0, 1600.0, 0.0], [0.9, 0.0, 0.0, 0.43589])
    e2g2 = transform([603.0, 1601.5, 0.1], [0.88, 0.01, 0.0, 0.47497])
    l2g1, l2g2 = e2g1 @ l2e, e2g2 @ l2e
    ref = rng.uniform(0.3, 0.7, (7, 3))
    vel = rng.normal(0, 3, (7, 2))
    dt = 0.5
    want = _official_velo_update(
        ref, vel, l2g1[:3, :3].T, l2g1[:3, 3], l2g2[:3, :3].T, l2g2[:3, 3], dt
    )
    # what the runtime's prepare does for an official model: prev2curr in the LiDAR frame
    p2c = np.linalg.inv(l2e) @ prev2curr(e2g1, e2g2) @ l2e
    grid = BEVGrid(PC[0], PC[3], PC[1], PC[4], 200, 200)
    got = compensate_refs(ref, p2c, grid, (PC[2], PC[5]), vel, dt)
    np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-6)  # x, y are what it keeps


def _track_former(slot_z_from_query: bool) -> TrackFormer:
    torch.manual_seed(0)
    return TrackFormer(
        embed_dims=D, num_det_queries=ND, num_classes=3, decoder_layers=2, num_heads=2,
        num_points=2, ffn_dim=32, bev_hw=(4, 4), pc_range=PC,
        slot_z_from_query=slot_z_from_query,
    ).eval()  # fmt: skip


def test_slot_reference_z_comes_from_the_query() -> None:
    torch.manual_seed(1)
    bev = torch.randn(1, 16, D)
    tq = torch.randn(1, NT, 2 * D)
    ref = torch.rand(1, NT, 3) * 0.8 + 0.1
    mask = torch.ones(1, NT)
    off, proj = _track_former(True), _track_former(False)
    with torch.no_grad():
        a = off(bev, tq, ref, mask)
        ref_other_z = ref.clone()
        ref_other_z[..., 2] = 0.05
        b = off(bev, tq, ref_other_z, mask)
        z = off.reference_points(tq[..., :D])[..., 2].sigmoid()
        ref_z = ref.clone()
        ref_z[..., 2] = z
        c = proj(bev, tq, ref_z, mask)
        d = proj(bev, tq, ref, mask)
    torch.testing.assert_close(a["box_code"], b["box_code"])  # the carried z is not read
    torch.testing.assert_close(a["box_code"], c["box_code"], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(a["box_code"], d["box_code"])
    np.testing.assert_allclose(
        a["query_content"][0, ND:].numpy(), tq[0, :, D:].numpy()
    )  # the slots' input content queries
    out = OfficialTrackGraph(SimpleNamespace(track_head=off))(bev, tq, ref, mask)
    assert out[-1].shape == (1, 1, 3)  # sdc_cls_logits


def test_official_qim_adds_the_update_to_the_input_content_query() -> None:
    torch.manual_seed(2)
    model = SimpleNamespace(
        memory_bank=MemoryBank(embed_dims=D, num_heads=2, hidden_dim=D).eval(),
        query_interact=QueryInteractionModule(embed_dims=D, num_heads=2, ffn_dim=D).eval(),
    )
    qf, qp, qc = torch.randn(1, NT, D), torch.randn(1, NT, D), torch.randn(1, NT, D)
    mask = torch.ones(1, NT)
    mem, mem_mask = torch.randn(1, NT, 4, D), torch.ones(1, NT, 4)
    off, proj = OfficialTrackUpdateGraph(model), TrackUpdateGraph(model)
    with torch.no_grad():
        agents, nxt, entry = off(qf, qp, qc, mask, mem, mem_mask)
        p_agents, p_nxt, _ = proj(qf, qp, mask, mem, mem_mask)
        same = off(qf, qp, qf, mask, mem, mem_mask)[1]
        # the formula: content = norm_feat(query_content + linear_feat2(relu(linear_feat1(tgt))))
        qim = model.query_interact
        qk = qp + agents
        tgt = qim.norm1(agents + qim.self_attn(qk, qk, agents, mask))
        tgt = qim.norm2(tgt + qim.linear2(torch.relu(qim.linear1(tgt))))
        want = qim.norm_feat(qc + qim.linear_feat2(torch.relu(qim.linear_feat1(tgt))))
    torch.testing.assert_close(agents, p_agents)  # the memory bank reads the decoder output
    torch.testing.assert_close(nxt[..., D:], want)
    torch.testing.assert_close(nxt[..., :D], p_nxt[..., :D])  # positions as before
    torch.testing.assert_close(same, p_nxt)  # base = output embedding: the project's QIM
    torch.testing.assert_close(entry, model.memory_bank.save_proj(agents))


def test_official_specs_carry_the_content_queries_and_the_capacity() -> None:
    cfg = official((448, 800)).to_dict()
    s = graph_specs(cfg)
    names = [n for n, _, _ in s["track"]["outputs"]]
    assert names[5] == "query_content" and names[-1] == "sdc_cls_logits"
    assert [n for n, _, _ in s["track_update"]["inputs"]][2] == "query_content"
    assert cfg["track"]["track_capacity"] == OFFICIAL_TRACK_CAPACITY
    assert inverse_sigmoid(torch.tensor(0.5)).abs() < 1e-6

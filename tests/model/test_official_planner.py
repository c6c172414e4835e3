"""The planner of an official-conventions model (model/planner.py): the official
``PlanningHeadSingleMode.forward`` written out with torch's own ``nn.TransformerDecoder`` (the
module the official head builds), the exported graph, and the graph's raw plan through the
official collision optimizer."""

from __future__ import annotations

import dataclasses

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import nn

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import graph_specs
from uniad.model.config import nano, official
from uniad.model.planner import PlanningHead, build_planning_head
from uniad.official_planning import collision_optimize, obstacle_points, official_occ_grid

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CFG = dataclasses.replace(nano(), conventions="official")
D, K, TP = CFG.embed_dims, CFG.motion.num_modes, CFG.planner.steps
H, W = CFG.bev.bev_h, CFG.bev.bev_w
NAMES = ["bev", "sdc_query", "sdc_motion_queries", "command"]


@pytest.fixture(scope="module")
def head() -> PlanningHead:
    torch.manual_seed(0)
    h = build_planning_head(CFG).eval()
    with torch.no_grad():  # non-trivial learned positions and adapter
        for p in h.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return h


def _inputs(seed: int, command: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "bev": torch.randn(1, H * W, D, generator=g),
        "sdc_query": torch.randn(1, 1, D, generator=g),
        "sdc_motion_queries": torch.randn(1, K, D, generator=g),
        "command": torch.tensor([command]),
    }


def _official_forward(h: PlanningHead, x: dict[str, torch.Tensor]) -> torch.Tensor:
    """``PlanningHeadSingleMode.forward`` (with_adapter, no collision optimisation): sequence-
    first tensors, ``bev_embed + bev_pos``, ``nn.TransformerDecoder`` of 3 post-norm layers."""
    n = len(h.attn_module.layers)
    layer = nn.TransformerDecoderLayer(D, CFG.planner.num_heads, CFG.planner.ffn_dim, dropout=0.1)
    dec = nn.TransformerDecoder(layer, n).eval()
    dec.load_state_dict({k: v for k, v in h.attn_module.state_dict().items()})
    sdc_traj_query = x["sdc_motion_queries"]  # (1, P, D): outs_motion['sdc_traj_query'][-1]
    p = sdc_traj_query.shape[1]
    track = x["sdc_query"][:, 0][:, None].expand(-1, p, -1)
    navi = h.navi_embed.weight[x["command"]][None].expand(-1, p, -1)
    q = h.mlp_fuser(torch.cat([sdc_traj_query, track, navi], -1)).max(1, keepdim=True)[0]
    q = q.permute(1, 0, 2)  # (1, B, D)
    pe = h.positional_encoding
    bev_pos = torch.cat(  # mmdet LearnedPositionalEncoding: (B, 2F, H, W), [col | row]
        [
            pe.col_embed.weight[None].expand(H, W, -1),
            pe.row_embed.weight[:, None].expand(H, W, -1),
        ],
        -1,
    ).permute(2, 0, 1)[None]
    feat = x["bev"].permute(1, 0, 2) + bev_pos.flatten(2).permute(2, 0, 1)  # (HW, B, D)
    fmap = feat.permute(1, 2, 0).reshape(1, D, H, W)
    fmap = fmap + h.bev_adapter(fmap)
    feat = fmap.flatten(2).permute(2, 0, 1)
    q = q + h.pos_embed.weight[None]
    out = dec(q, feat)
    traj = h.reg_branch(out).view(-1, TP, 2)
    return torch.cumsum(traj, dim=1)


def test_official_config_keeps_the_official_planner() -> None:
    cfg = official()
    p = cfg.planner
    assert (p.steps, p.layers, p.num_heads, p.ffn_dim, p.bev_adapter_dim) == (6, 3, 8, 512, 128)
    assert build_planning_head(cfg).bev_adapter is not None


@pytest.mark.parametrize("command", [0, 1, 2])
def test_planner_is_the_official_forward(head: PlanningHead, command: int) -> None:
    x = _inputs(1, command)
    with torch.no_grad():
        got = head(**x)["plan"]
        want = _official_forward(head, x)
    assert got.shape == (1, TP, 2)
    assert (got - want).abs().max() < 1e-5


def test_exported_planner_graph_runs_and_feeds_the_official_optimizer(head: PlanningHead) -> None:
    class Graph(nn.Module):
        def __init__(self, h: PlanningHead) -> None:
            super().__init__()
            self.h = h

        def forward(self, *args: torch.Tensor) -> torch.Tensor:
            return self.h(*args)["plan"]

    spec = graph_specs(CFG.to_dict())["planner"]
    assert [n for n, _, _ in spec["inputs"]] == NAMES
    graph = Graph(head).eval()
    x = _inputs(2, 2)
    _, data = export_checked(graph, tuple(x[n] for n in NAMES), NAMES, ["plan"])
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    (raw,) = sess.run(["plan"], {n: x[n].numpy() for n in NAMES})
    with torch.no_grad():
        want = graph(*(x[n] for n in NAMES)).numpy()
    assert np.abs(raw - want).max() < 1e-4
    # the raw plan (LiDAR frame) through the official optimizer on an occupancy on its grid
    grid = official_occ_grid(W, H)
    occ = np.zeros((1, 5, 1, H, W), np.int64)
    iy, ix = grid.to_index(raw[0, 2]).round().astype(int)[::-1]
    occ[0, :, 0, np.clip(iy, 0, H - 1), np.clip(ix, 0, W - 1)] = 1
    plan, ran = collision_optimize(raw, occ, grid)
    near = [len(q) > 0 for q in obstacle_points(raw, occ, grid)]
    assert ran and near[2] and plan.shape == (TP, 2)
    for t in range(TP):  # a waypoint moves only where an obstacle point is near it
        assert np.array_equal(plan[t], raw[0, t]) != near[t]

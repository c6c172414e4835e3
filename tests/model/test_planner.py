"""Planner (model/planner.py) and its loss (model/losses/planning_loss.py)."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import graph_specs
from uniad.model.checkpoint import official_name
from uniad.model.config import base, nano
from uniad.model.losses.planning_loss import (
    COLLISION_TERMS,
    collision_overlap,
    heading_from_trajectory,
    planning_loss,
)
from uniad.model.planner import PlanningHead, build_planning_head

CFG = nano()
D, K, TP = CFG.embed_dims, CFG.motion.num_modes, CFG.planner.steps
HW = CFG.bev.bev_h * CFG.bev.bev_w
EGO = (1.85, 4.084, 1.5)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(seed: int = 0, command: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "bev": torch.randn(1, HW, D, generator=g),
        "sdc_query": torch.randn(1, 1, D, generator=g),
        "sdc_motion_queries": torch.randn(1, K, D, generator=g),
        "command": torch.tensor([command]),
    }


@pytest.fixture(scope="module")
def head() -> PlanningHead:
    torch.manual_seed(0)
    return build_planning_head(CFG).eval()


def test_output_shape_and_command_matters(head: PlanningHead) -> None:
    spec = {n: s for n, s, _ in graph_specs(CFG.to_dict())["planner"]["outputs"]}
    with torch.no_grad():
        plans = [head(**_inputs(0, c))["plan"] for c in range(3)]
    assert tuple(plans[0].shape) == spec["plan"] == (1, TP, 2)
    assert not torch.allclose(plans[0], plans[1]) and not torch.allclose(plans[1], plans[2])


def test_plan_is_the_cumulative_sum_of_the_regressed_offsets(head: PlanningHead) -> None:
    captured = {}
    hook = head.reg_branch.register_forward_hook(lambda m, i, o: captured.update(o=o))
    try:
        with torch.no_grad():
            plan = head(**_inputs())["plan"]
    finally:
        hook.remove()
    offsets = captured["o"].view(1, TP, 2)
    torch.testing.assert_close(plan, torch.cumsum(offsets, 1))


def _boxes_on(plan: torch.Tensor, dx: float) -> torch.Tensor:
    b = torch.zeros(2, TP, 9)
    b[..., 3], b[..., 4], b[..., 5] = 1.9, 4.5, 1.6
    b[0, :, :2] = plan + torch.tensor([dx, 0.0])
    b[1, :, :2] = torch.tensor([40.0, 40.0])
    return b


def test_loss_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    head = build_planning_head(CFG).train()
    plan = head(**_inputs())["plan"][0]
    gt = torch.cumsum(torch.tensor([[2.0, 0.1]] * TP), 0)
    losses = planning_loss(
        plan, gt, torch.ones(TP, dtype=torch.bool), _boxes_on(plan.detach(), 1.0), EGO
    )
    assert set(losses) == {"plan_l2", "plan_col_0", "plan_col_1", "plan_col_2"}
    assert float(losses["plan_col_0"].detach()) > 0
    sum(losses.values()).backward()
    missing = [
        n for n, p in head.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert not missing


def test_loss_is_larger_when_the_plan_overlaps_an_agent() -> None:
    plan = torch.cumsum(torch.tensor([[2.0, 0.0]] * TP), 0)
    gt = plan.clone()
    valid = torch.ones(TP, dtype=torch.bool)
    on = planning_loss(plan, gt, valid, _boxes_on(plan, 0.5), EGO)
    near = planning_loss(plan, gt, valid, _boxes_on(plan, 4.6), EGO)  # 0.31 m gap: delta 1 only
    far = planning_loss(plan, gt, valid, _boxes_on(plan, 20.0), EGO)
    tot = {k: float(sum(v.values())) for k, v in (("on", on), ("near", near), ("far", far))}
    assert tot["on"] > tot["near"] > tot["far"] == 0.0
    assert float(near["plan_col_0"]) == 0.0 == float(near["plan_col_1"])
    assert float(near["plan_col_2"]) > 0.0
    # invalid agent steps are ignored
    none = planning_loss(
        plan,
        gt,
        valid,
        _boxes_on(plan, 0.5),
        EGO,
        agent_future_valid=torch.zeros(2, TP, dtype=torch.bool),
    )
    assert float(sum(none.values())) == 0.0


def test_collision_term_matches_the_box_overlap_and_pushes_away() -> None:
    # axis-aligned, ego (w 2, l 4) at the origin, agent (w 2, l 4) 1 m ahead: overlap 3 x 2
    plan = torch.zeros(1, 2, requires_grad=True)
    agent = torch.tensor([[[1.0, 0.0, 0.0, 2.0, 4.0, 1.5, 0.0, 0.0, 0.0]]])
    ov = collision_overlap(
        plan, torch.zeros(1), (2.0, 4.0), agent, torch.ones(1, 1, dtype=torch.bool), 0.0
    )
    assert abs(float(ov.detach()) - 6.0) < 1e-5
    ov.backward()
    assert float(plan.grad[0, 0]) > 0  # descending moves the ego backwards, away from the agent
    # delta 1 makes the ego 3 x 5 m: x overlap [-1, 2.5] = 3.5, y overlap [-1, 1] = 2
    ov1 = collision_overlap(
        plan.detach(), torch.zeros(1), (2.0, 4.0), agent, torch.ones(1, 1, dtype=torch.bool), 1.0
    )
    assert abs(float(ov1) - 3.5 * 2.0) < 1e-5
    assert COLLISION_TERMS == ((1.0, 0.0), (0.4, 0.5), (0.1, 1.0))


def test_heading_from_trajectory() -> None:
    traj = torch.tensor([[1.0, 0.0], [1.0, 1.0], [1.0, 1.05]])
    yaw = heading_from_trajectory(traj)
    torch.testing.assert_close(yaw, torch.tensor([0.0, np.pi / 2, 0.0]))


def test_loss_rejects_wrong_shapes() -> None:
    with pytest.raises(ValueError, match="one sample"):
        planning_loss(
            torch.zeros(1, TP, 2), torch.zeros(TP, 2), torch.ones(TP), torch.zeros(0, TP, 9), EGO
        )
    with pytest.raises(ValueError, match="BOX_FIELDS"):
        planning_loss(
            torch.zeros(TP, 2), torch.zeros(TP, 2), torch.ones(TP), torch.zeros(3, TP, 7), EGO
        )


class _Graph(torch.nn.Module):
    def __init__(self, head: torch.nn.Module) -> None:
        super().__init__()
        self.head = head

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return self.head(*args)["plan"]


def test_onnx_export_and_onnxruntime_parity(head: PlanningHead) -> None:
    spec = graph_specs(CFG.to_dict())["planner"]
    in_names = [n for n, _, _ in spec["inputs"]]
    graph = _Graph(head).eval()
    x = _inputs(3, 1)
    args = tuple(x[n] for n in in_names)
    _, data = export_checked(graph, args, in_names, ["plan"])
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    for command in range(3):  # the command is a real graph input, not a constant
        x = _inputs(3, command)
        feeds = {i.name: x[i.name].numpy() for i in sess.get_inputs()}
        (res,) = sess.run(["plan"], feeds)
        with torch.no_grad():
            ref = graph(*(x[n] for n in in_names)).numpy()
        assert np.abs(res - ref).max() < 1e-4


def test_base_parameters_have_the_official_shapes() -> None:
    from importlib import resources

    text = (
        resources.files("uniad.model")
        .joinpath("reference/uniad_base_e2e_state_dict.tsv")
        .read_text()
    )
    official = dict(line.split("\t") for line in text.splitlines() if line.strip())
    ours = {f"planning_head.{k}": v for k, v in build_planning_head(base()).state_dict().items()}
    mapping = {k: official_name(k) for k in ours if official_name(k) is not None}
    assert set(mapping) == set(ours)
    for k, off in mapping.items():
        assert off in official, k
        assert str(list(ours[k].shape)) == official[off], k
    wanted = {k for k in official if k.startswith("planning_head.")}
    assert wanted <= set(mapping.values())
    assert mapping["planning_head.positional_encoding.row_embed.weight"] == (
        "pts_bbox_head.positional_encoding.row_embed.weight"
    )


def test_plan_only_head_ignores_the_upstream_queries_and_learns_its_own() -> None:
    cfg = nano()
    cfg.planner.plan_only = True
    torch.manual_seed(0)
    head = build_planning_head(cfg).train()
    a, b = _inputs(0), _inputs(1)
    b["bev"] = a["bev"]  # same BEV and command, different ego queries
    torch.manual_seed(5)
    pa = head(**a)["plan"]
    torch.manual_seed(5)  # same dropout draw
    pb = head(**b)["plan"]
    torch.testing.assert_close(pa, pb)
    (pa**2).sum().backward()
    for name in ("plan_only_track_query", "plan_only_mode_queries"):
        grad = getattr(head, name).grad
        assert grad is not None and float(grad.abs().sum()) > 0, name
    # the shipped configs carry no ablation tensors (base stays checkpoint-compatible)
    names = {n for n, _ in build_planning_head(base()).named_parameters()}
    assert not any(n.startswith("plan_only") for n in names)

"""MotionFormer (model/motion_former.py) and its loss (model/losses/motion_loss.py)."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import graph_specs
from uniad.model.checkpoint import (
    COPIED_FROM_OFFICIAL,
    OURS_ONLY_PREDICTION,
    UNMAPPED_OFFICIAL_PREDICTION,
    official_name,
)
from uniad.model.config import base, nano
from uniad.model.deformable_attention import ms_deform_attn_naive
from uniad.model.losses.motion_loss import bivariate_gaussian_nll, motion_loss
from uniad.model.motion_former import MotionDeformableAttention, build_motion_head

CFG = nano()
NA, M, D, K, T = CFG.max_agents, CFG.map.num_thing_queries, CFG.embed_dims, 6, 12
HW = CFG.bev.bev_h * CFG.bev.bev_w
NUM_VALID = 5


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(1, NA, 9)
    boxes[..., :2] = torch.randn(1, NA, 2, generator=g) * 15
    boxes[..., 3:6] = torch.tensor([1.9, 4.5, 1.6])
    boxes[..., 6] = torch.rand(1, NA, generator=g) * 6.28 - 3.14
    mask = torch.zeros(1, NA)
    mask[:, :NUM_VALID] = 1
    map_mask = torch.zeros(1, M)
    map_mask[:, : M // 2] = 1
    return {
        "bev": torch.randn(1, HW, D, generator=g),
        "agent_queries": torch.randn(1, NA, D, generator=g),
        "agent_boxes": boxes,
        "agent_labels": torch.randint(0, 10, (1, NA), generator=g),
        "agent_mask": mask,
        "sdc_query": torch.randn(1, 1, D, generator=g),
        "sdc_box": torch.tensor([[[0.0, 0.0, 0.0, 1.85, 4.08, 1.5, 0.0, 3.0, 0.0]]]),
        "map_queries": torch.randn(1, M, D, generator=g),
        "map_boxes": torch.rand(1, M, 4, generator=g),
        "map_mask": map_mask,
    }


@pytest.fixture(scope="module")
def head() -> torch.nn.Module:
    torch.manual_seed(0)
    return build_motion_head(CFG).eval()


def test_output_shapes_match_the_graph_contract(head: torch.nn.Module) -> None:
    with torch.no_grad():
        out = head(**_inputs())
    spec = {n: s for n, s, _ in graph_specs(CFG.to_dict())["motion"]["outputs"]}
    for name in ("traj", "traj_logits", "motion_queries"):
        assert tuple(out[name].shape) == spec[name], name
        assert torch.isfinite(out[name]).all(), name
    assert tuple(out["all_traj"].shape) == (CFG.motion.layers, *spec["traj"])
    rho = out["traj"][..., 4]
    assert (rho.abs() < 1).all()


def test_invalid_agents_and_map_queries_do_not_influence_valid_rows(head: torch.nn.Module) -> None:
    a = _inputs(0)
    b = {k: v.clone() for k, v in a.items()}
    g = torch.Generator().manual_seed(9)
    b["agent_queries"][:, NUM_VALID:] = torch.randn(1, NA - NUM_VALID, D, generator=g) * 3
    b["agent_boxes"][:, NUM_VALID:, :2] += 7.0
    b["agent_labels"][:, NUM_VALID:] = (b["agent_labels"][:, NUM_VALID:] + 3) % 10
    b["map_queries"][:, M // 2 :] = torch.randn(1, M - M // 2, D, generator=g) * 3
    with torch.no_grad():
        oa, ob = head(**a), head(**b)
    rows = list(range(NUM_VALID)) + [NA]  # valid agents and the ego
    for name in ("traj", "traj_logits", "motion_queries"):
        torch.testing.assert_close(oa[name][:, rows], ob[name][:, rows], atol=1e-5, rtol=0)
    # the invalid rows themselves did change (the test can fail)
    assert not torch.allclose(oa["traj"][:, NUM_VALID:NA], ob["traj"][:, NUM_VALID:NA])
    # ...and a valid agent's query does influence the others
    c = {k: v.clone() for k, v in a.items()}
    c["agent_queries"][:, 0] += 3.0
    with torch.no_grad():
        oc = head(**c)
    assert not torch.allclose(oa["traj"][:, 1:NUM_VALID], oc["traj"][:, 1:NUM_VALID])


def test_all_keys_masked_gives_finite_outputs(head: torch.nn.Module) -> None:
    x = _inputs()
    x["agent_mask"].zero_()
    x["map_mask"].zero_()
    with torch.no_grad():
        out = head(**x)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_trajectories_are_absolute_ego_frame_around_the_agent(head: torch.nn.Module) -> None:
    """Moving every box (and the BEV-free parts) far shifts the predicted positions with it."""
    x = _inputs()
    with torch.no_grad():
        out = head(**x)
    start = out["traj"][0, :NUM_VALID, :, 0, :2]  # first step, (A, K, 2)
    centre = x["agent_boxes"][0, :NUM_VALID, None, :2]
    # untrained: the first step stays within a few metres of the agent, not of the ego origin
    d_agent = (start - centre).norm(dim=-1).mean()
    d_origin = start.norm(dim=-1).mean()
    assert d_agent < 0.5 * d_origin


def test_set_anchors_changes_the_prediction_and_checks_shape() -> None:
    torch.manual_seed(0)
    head = build_motion_head(CFG).eval()
    x = _inputs()
    with torch.no_grad():
        before = head(**x)["traj"].clone()
        anchors = np.random.default_rng(0).normal(0, 10, tuple(head.kmeans_anchors.shape))
        head.set_anchors(anchors)
        after = head(**x)["traj"]
    np.testing.assert_allclose(head.kmeans_anchors.numpy(), anchors.astype(np.float32))
    assert "kmeans_anchors" in head.state_dict()  # saved with the model
    assert not torch.allclose(before, after)
    with pytest.raises(ValueError, match="anchors must have shape"):
        head.set_anchors(np.zeros((2, 6, 12, 2)))


def _gt(x: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    t = (torch.arange(T) + 1.0) * 0.5
    vel = torch.tensor([4.0, 1.0])
    gt = x["agent_boxes"][0, :, None, :2] + t[None, :, None] * vel
    valid = torch.ones(NA, T, dtype=torch.bool)
    valid[1, 6:] = False
    matched = x["agent_mask"][0] > 0
    return gt, valid, matched


def test_loss_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    head = build_motion_head(CFG).train()
    x = _inputs()
    out = head(**x)
    gt, valid, matched = _gt(x)
    losses = motion_loss(out, gt, valid, matched)
    assert {"motion_cls", "motion_nll", "motion_fde", "motion_d0_cls"} <= set(losses)
    sum(losses.values()).backward()
    # the mode classifier's last bias adds one constant to the K logits of an agent, which the
    # softmax over modes cancels: its gradient is zero up to rounding (so is the official one's)
    shift = {f"traj_cls_branches.{i}.6.bias" for i in range(len(head.traj_cls_branches))}
    params = dict(head.named_parameters())
    assert shift <= set(params)
    for n in shift:
        g = params[n].grad
        assert g is None or g.abs().max() < 1e-5, (n, g)
    missing = [
        n
        for n, p in params.items()
        if n not in shift and (p.grad is None or not p.grad.abs().sum() > 0)
    ]
    assert not missing


def test_loss_prefers_the_mode_on_the_ground_truth() -> None:
    gt = torch.cumsum(torch.ones(2, T, 2), dim=1)
    valid = torch.ones(2, T, dtype=torch.bool)
    traj = torch.zeros(1, 3, K, T, 5)  # 2 agents + ego
    traj[0, :2, :, :, :2] = gt[:, None] + 5.0  # every mode 5 m off
    traj[0, :2, 2, :, :2] = gt  # mode 2 exact
    logits_good = torch.zeros(1, 3, K)
    logits_good[0, :, 2] = 5.0
    logits_bad = torch.zeros(1, 3, K)
    logits_bad[0, :, 0] = 5.0
    matched = torch.ones(2, dtype=torch.bool)
    good = motion_loss({"traj": traj, "traj_logits": logits_good}, gt, valid, matched)
    bad = motion_loss({"traj": traj, "traj_logits": logits_bad}, gt, valid, matched)
    assert good["motion_cls"] < bad["motion_cls"]
    torch.testing.assert_close(good["motion_fde"], torch.tensor(0.0))  # winner = exact mode
    torch.testing.assert_close(good["motion_nll"], bad["motion_nll"])
    # unmatched agents contribute nothing
    none = motion_loss({"traj": traj, "traj_logits": logits_bad}, gt, valid, ~matched)
    assert all(float(v) == 0.0 for v in none.values())


def test_gaussian_nll_matches_scipy() -> None:
    from scipy.stats import multivariate_normal

    pred = torch.tensor([1.0, -2.0, np.log(1.5), np.log(0.7), 0.3])
    x = torch.tensor([1.8, -1.1])
    sx, sy, r = 1.5, 0.7, 0.3
    cov = [[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]]
    ref = -multivariate_normal([1.0, -2.0], cov).logpdf(x.numpy())
    assert abs(float(bivariate_gaussian_nll(pred, x)) - ref) < 1e-5


def test_loss_rejects_wrong_shapes() -> None:
    traj = torch.zeros(1, 3, K, T, 5)
    out = {"traj": traj, "traj_logits": torch.zeros(1, 3, K)}
    with pytest.raises(ValueError, match="gt_future_traj must be"):
        motion_loss(out, torch.zeros(5, T, 2), torch.ones(5, T, dtype=torch.bool), torch.ones(5))
    with pytest.raises(ValueError, match="batch 1"):
        motion_loss(
            {"traj": traj.repeat(2, 1, 1, 1, 1), "traj_logits": torch.zeros(2, 3, K)},
            torch.zeros(2, T, 2),
            torch.ones(2, T),
            torch.ones(2),
        )


def test_motion_deformable_attention_matches_the_official_layout() -> None:
    """Step-major samples and the permuted ``output_proj`` columns against the official order:
    samples (query, step), concatenated per query, Linear(ns * D, D), with the python-loop
    bilinear reference ``ms_deform_attn_naive``."""
    torch.manual_seed(3)
    b, a, k, d, nh, ns, npnt, (h, w) = 1, 3, 2, 16, 2, 3, 4, (5, 6)
    att = MotionDeformableAttention(d, nh, npnt, ns, (h, w), 0.0).eval()
    for p_ in att.parameters():  # the default init zeroes the weight logits
        torch.nn.init.normal_(p_, std=0.3)
    query, pos = torch.randn(b, a, k, d), torch.randn(b, a, k, d)
    bev = torch.randn(b, h * w, d)
    goal = torch.rand(b, a, k, 2)
    with torch.no_grad():
        ours = att(query, bev.transpose(1, 2), pos, goal)
        nq = a * k
        q = (query + pos).reshape(b, nq, d)
        v = att.value_proj(bev).view(b, h * w, nh, d // nh)
        off = att.sampling_offsets(q).view(b, nq, nh, ns, npnt, 2) / torch.tensor([w, h])
        wts = att.attention_weights(q).view(b, nq, nh, ns, npnt).softmax(-1)
        loc = goal.reshape(b, nq, 1, 1, 1, 2) + off
        loc = loc.permute(0, 1, 3, 2, 4, 5).reshape(b, nq * ns, nh, 1, npnt, 2)
        wts = wts.permute(0, 1, 3, 2, 4).reshape(b, nq * ns, nh, 1, npnt)
        sampled = ms_deform_attn_naive(v, [(h, w)], loc, wts)  # (B, Q * ns, D)
        ref = query + att.output_proj(sampled.view(b, nq, ns * d)).view(b, a, k, d)
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=0)


class _Graph(torch.nn.Module):
    def __init__(self, head: torch.nn.Module, names: list[str]) -> None:
        super().__init__()
        self.head, self.names = head, names

    def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.head(*args)
        return tuple(out[n] for n in self.names)


def test_onnx_export_and_onnxruntime_parity(head: torch.nn.Module) -> None:
    spec = graph_specs(CFG.to_dict())["motion"]
    in_names = [n for n, _, _ in spec["inputs"]]
    out_names = [n for n, _, _ in spec["outputs"]]
    x = _inputs(1)
    args = tuple(x[n] for n in in_names)
    graph = _Graph(head, out_names).eval()
    model, data = export_checked(graph, args, in_names, out_names)
    ops = {n.op_type for n in model.graph.node}
    assert "GridSample" in ops  # agent-goal deformable attention
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    feeds = {i.name: x[i.name].numpy() for i in sess.get_inputs()}
    res = sess.run(out_names, feeds)
    with torch.no_grad():
        ref = graph(*args)
    for name, r, t in zip(out_names, res, ref, strict=True):
        assert np.abs(r - t.numpy()).max() < 1e-4, name


def test_base_parameters_have_the_official_shapes() -> None:
    from importlib import resources

    text = (
        resources.files("uniad.model")
        .joinpath("reference/uniad_base_e2e_state_dict.tsv")
        .read_text()
    )
    official = dict(line.split("\t") for line in text.splitlines() if line.strip())
    ours = {f"motion_head.{k}": v for k, v in build_motion_head(base()).state_dict().items()}
    mapping = {k: official_name(k) for k in ours if official_name(k) is not None}
    assert set(ours) - set(mapping) == set(OURS_ONLY_PREDICTION)
    for k, off in mapping.items():
        assert off in official, k
        assert str(list(ours[k].shape)) == official[off], k
    wanted = {k for k in official if k.startswith("motion_head.")}
    unmapped = wanted - set(mapping.values())
    assert unmapped and all(
        any(k.startswith(p) for p in UNMAPPED_OFFICIAL_PREDICTION) for k in unmapped
    ), unmapped
    assert not any(k.startswith("motion_head.") for k in COPIED_FROM_OFFICIAL)


def test_first_goal_is_the_anchor_rotated_by_heading_and_moved_to_the_agent() -> None:
    torch.manual_seed(0)
    head = build_motion_head(CFG).eval()
    steps = (torch.arange(T) + 1.0) / T
    anchors = torch.zeros(tuple(head.kmeans_anchors.shape))
    anchors[..., 0] = 10.0 * torch.linspace(0.5, 1.0, K)[:, None] * steps[None, :]  # straight
    head.set_anchors(anchors.numpy())
    x = _inputs()
    x["agent_boxes"][0, 0, :2] = torch.tensor([5.0, -3.0])
    x["agent_boxes"][0, 0, 6] = np.pi / 2  # heading +y (left)
    seen = {}
    layer = head.motionformer.bev_interaction_layers[0]
    hook = layer.register_forward_pre_hook(lambda m, args: seen.update(goal=args[3]))
    try:
        with torch.no_grad():
            head(**x)
    finally:
        hook.remove()
    grid = CFG.grid()
    expect = torch.tensor(
        [[5.0, -3.0 + 10.0 * s] for s in torch.linspace(0.5, 1.0, K).tolist()]
    )  # (K, 2) metres
    expect_uv = (expect - torch.tensor([grid.x_min, grid.y_min])) / torch.tensor(
        [grid.x_max - grid.x_min, grid.y_max - grid.y_min]
    )
    torch.testing.assert_close(seen["goal"][0, 0], expect_uv, atol=1e-5, rtol=0)

"""OccFormer (model/occ_former.py) and its loss (model/losses/occ_loss.py)."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.graph_spec import graph_specs
from uniad.model.checkpoint import UNMAPPED_OFFICIAL_PREDICTION, official_name
from uniad.model.config import OccConfig, base, nano
from uniad.model.losses.occ_loss import occ_loss
from uniad.model.occ_former import INVALID_LOGIT, OccHead, build_occ_head

CFG = nano()
NA, D, K, TO = CFG.max_agents, CFG.embed_dims, CFG.motion.num_modes, CFG.occ.steps
H, W = CFG.bev.bev_h, CFG.bev.bev_w
NUM_VALID = 4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(1, NA, 9)
    boxes[..., :2] = torch.randn(1, NA, 2, generator=g) * 15
    boxes[..., 3:6] = torch.tensor([1.9, 4.5, 1.6])
    mask = torch.zeros(1, NA)
    mask[:, :NUM_VALID] = 1
    return {
        "bev": torch.randn(1, H * W, D, generator=g),
        "agent_queries": torch.randn(1, NA, D, generator=g),
        "motion_queries": torch.randn(1, NA, K, D, generator=g),
        "agent_boxes": boxes,
        "agent_mask": mask,
    }


@pytest.fixture(scope="module")
def head() -> OccHead:
    torch.manual_seed(0)
    return build_occ_head(CFG).eval()


def test_output_shapes_and_invalid_agents_are_empty(head: OccHead) -> None:
    with torch.no_grad():
        out = head(**_inputs())
    spec = {n: s for n, s, _ in graph_specs(CFG.to_dict())["occ"]["outputs"]}
    assert tuple(out["occ_logits"].shape) == spec["occ_logits"] == (1, NA, TO, H, W)
    assert tuple(out["mask_logits"].shape) == (1, NA, TO, H, W)
    logits = out["occ_logits"][0]
    assert torch.isfinite(logits).all()
    assert (logits[NUM_VALID:] == INVALID_LOGIT).all()
    assert not (torch.sigmoid(logits[NUM_VALID:]) > 0.5).any()  # empty occupancy
    assert (logits[:NUM_VALID] != INVALID_LOGIT).any()


def test_invalid_agents_do_not_influence_valid_ones(head: OccHead) -> None:
    a = _inputs(0)
    b = {k: v.clone() for k, v in a.items()}
    g = torch.Generator().manual_seed(5)
    b["agent_queries"][:, NUM_VALID:] = torch.randn(1, NA - NUM_VALID, D, generator=g) * 3
    b["motion_queries"][:, NUM_VALID:] = torch.randn(1, NA - NUM_VALID, K, D, generator=g) * 3
    b["agent_boxes"][:, NUM_VALID:, :2] -= 9.0
    with torch.no_grad():
        oa, ob = head(**a)["occ_logits"], head(**b)["occ_logits"]
    torch.testing.assert_close(oa[:, :NUM_VALID], ob[:, :NUM_VALID], atol=1e-4, rtol=0)
    # a valid agent's query does change the others (through the shared dense feature)
    c = {k: v.clone() for k, v in a.items()}
    c["motion_queries"][:, 0] += 3.0
    with torch.no_grad():
        oc = head(**c)["occ_logits"]
    assert not torch.allclose(oa[:, 1:NUM_VALID], oc[:, 1:NUM_VALID], atol=1e-4)


def test_no_valid_agent_gives_empty_finite_occupancy(head: OccHead) -> None:
    x = _inputs()
    x["agent_mask"].zero_()
    with torch.no_grad():
        out = head(**x)
    assert (out["occ_logits"] == INVALID_LOGIT).all()
    assert torch.isfinite(out["mask_logits"]).all()


def _gt() -> tuple[torch.Tensor, torch.Tensor]:
    gt = torch.zeros(TO, H, W, dtype=torch.long)
    for t in range(TO):
        gt[t, 10:16, 10 + 2 * t : 16 + 2 * t] = 11
        gt[t, 30:34, 20:26] = 42
    ids = torch.zeros(NA, dtype=torch.long)
    ids[0], ids[2] = 11, 42
    return gt, ids


def test_loss_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    head = build_occ_head(CFG).train()
    out = head(**_inputs())
    gt, ids = _gt()
    losses = occ_loss(out["occ_logits"][0], gt, ids, out["mask_logits"][0])
    assert set(losses) == {"occ_bce", "occ_dice", "occ_aux_bce", "occ_aux_dice"}
    sum(losses.values()).backward()
    missing = [
        n for n, p in head.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0
    ]
    assert not missing


def test_loss_is_lower_for_the_right_occupancy() -> None:
    gt, ids = _gt()
    target = (gt[None] == ids[:, None, None, None]).float() * (ids > 0)[:, None, None, None]
    good = (target * 2 - 1) * 8.0  # confident and right
    bad = -good
    lg, lb = occ_loss(good, gt, ids), occ_loss(bad, gt, ids)
    assert lg["occ_bce"] < 0.01 < lb["occ_bce"]
    assert lg["occ_dice"] < 0.01 < lb["occ_dice"]
    # no matched agent: zero loss with a gradient path
    z = occ_loss(bad.requires_grad_(), gt, torch.zeros(NA, dtype=torch.long))
    total = sum(z.values())
    assert float(total.detach()) == 0.0 and total.requires_grad


def test_loss_rejects_a_wrong_grid() -> None:
    with pytest.raises(ValueError, match="gt_occ must be"):
        occ_loss(
            torch.zeros(NA, TO, H, W),
            torch.zeros(TO, H + 1, W, dtype=torch.long),
            torch.zeros(NA, dtype=torch.long),
        )


def test_config_checks_downsampling() -> None:
    cfg = nano()
    cfg.occ = OccConfig(feat_downsample=2, attn_downsample=8, hidden_dim=64, num_heads=4)
    with pytest.raises(ValueError, match="2 x feat_downsample"):
        build_occ_head(cfg)
    cfg.occ = OccConfig(feat_downsample=3, attn_downsample=6, hidden_dim=64, num_heads=4)
    with pytest.raises(ValueError, match="power of two"):
        build_occ_head(cfg)


class _Graph(torch.nn.Module):
    def __init__(self, head: torch.nn.Module) -> None:
        super().__init__()
        self.head = head

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return self.head(*args)["occ_logits"]


def test_onnx_export_and_onnxruntime_parity(head: OccHead) -> None:
    spec = graph_specs(CFG.to_dict())["occ"]
    in_names = [n for n, _, _ in spec["inputs"]]
    x = _inputs(2)
    args = tuple(x[n] for n in in_names)
    graph = _Graph(head).eval()
    _, data = export_checked(graph, args, in_names, ["occ_logits"])
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    feeds = {i.name: x[i.name].numpy() for i in sess.get_inputs()}
    (res,) = sess.run(["occ_logits"], feeds)
    with torch.no_grad():
        ref = graph(*args).numpy()
    assert np.abs(res - ref).max() < 1e-4


def test_base_parameters_have_the_official_shapes() -> None:
    from importlib import resources

    text = (
        resources.files("uniad.model")
        .joinpath("reference/uniad_base_e2e_state_dict.tsv")
        .read_text()
    )
    official = dict(line.split("\t") for line in text.splitlines() if line.strip())
    ours = {f"occ_head.{k}": v for k, v in build_occ_head(base()).state_dict().items()}
    mapping = {k: official_name(k) for k in ours if official_name(k) is not None}
    assert set(mapping) == set(ours)
    for k, off in mapping.items():
        assert off in official, k
        assert str(list(ours[k].shape)) == official[off], k
    assert mapping["occ_head.boxes_query_embedding_layer.0.weight"] == (
        "motion_head.boxes_query_embedding_layer.0.weight"
    )
    unmapped = {k for k in official if k.startswith("occ_head.")} - set(mapping.values())
    assert unmapped == {
        "occ_head.transformer_decoder.post_norm.weight",
        "occ_head.transformer_decoder.post_norm.bias",
    }
    assert "occ_head.transformer_decoder.post_norm." in UNMAPPED_OFFICIAL_PREDICTION

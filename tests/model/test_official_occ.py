"""The official occupancy head (model/occ_former.py with official conventions) and its torch-free
decode (runtime/official_occ.py): the BEV slicer against its formula, the attention-mask
threshold, vehicle-only instances, sigmoid x track score and the 0.1 threshold, the exported
graph."""

from __future__ import annotations

import dataclasses

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F

from tests.fixtures.onnx_export import export_checked
from uniad.conventions import BEVGrid
from uniad.graph_spec import graph_specs
from uniad.model.config import nano, official
from uniad.model.occ_former import INVALID_LOGIT, BEVSlicer, OccHead, build_occ_head
from uniad.official_planning import OCC_GRID, official_occ_grid
from uniad.runtime.official_occ import (
    SEG_THRESHOLD,
    VEHICLE_LABELS,
    decode_official_occ,
    occupancy_agent_mask,
    vehicle_index,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BEV = BEVGrid(-51.2, 51.2, -51.2, 51.2, 16, 16)  # 6.4 m cells
OCC = official_occ_grid(16, 16)  # +-50 m, 6.25 m cells
NA, D, K, TO = 6, 32, 3, 5


def _small_head(threshold: float = 0.3) -> OccHead:
    torch.manual_seed(0)
    return OccHead(
        embed_dims=D,
        hidden_dim=D,
        steps=TO,
        grid=BEV,
        feat_downsample=2,
        attn_downsample=4,
        num_heads=4,
        ffn_dim=64,
        mask_threshold=threshold,
        dropout=0.0,
        occ_grid=OCC,
    ).eval()


def _inputs(seed: int = 0, n_valid: int = 4) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(1, NA, 9)
    boxes[..., :2] = torch.randn(1, NA, 2, generator=g) * 15
    mask = torch.zeros(1, NA)
    mask[:, :n_valid] = 1
    return {
        "bev": torch.randn(1, BEV.ny * BEV.nx, D, generator=g),
        "agent_queries": torch.randn(1, NA, D, generator=g),
        "motion_queries": torch.randn(1, NA, K, D, generator=g),
        "agent_boxes": boxes,
        "agent_mask": mask,
    }


# --- the slicer ---------------------------------------------------------------------------------
def _bilinear_at(x: np.ndarray, grid: BEVGrid, px: float, py: float) -> np.ndarray:
    """(C, H, W) sampled at metres (px, py), zero outside: written out per neighbour."""
    cx = (px - grid.x_min) / grid.res_x - 0.5
    cy = (py - grid.y_min) / grid.res_y - 0.5
    x0, y0 = int(np.floor(cx)), int(np.floor(cy))
    out = np.zeros(x.shape[0])
    for iy, wy in ((y0, 1 - (cy - y0)), (y0 + 1, cy - y0)):
        for ix, wx in ((x0, 1 - (cx - x0)), (x0 + 1, cx - x0)):
            if 0 <= iy < grid.ny and 0 <= ix < grid.nx:
                out += wy * wx * x[:, iy, ix]
    return out


def test_slicer_samples_the_bev_bilinearly_at_the_occupancy_cell_centres() -> None:
    x = torch.randn(1, 3, BEV.ny, BEV.nx)
    out = BEVSlicer(BEV, OCC)(x)[0].numpy()
    assert out.shape == (3, OCC.ny, OCC.nx)
    xs, ys = OCC.cell_centers()
    for iy in range(OCC.ny):
        for ix in range(OCC.nx):
            want = _bilinear_at(x[0].numpy(), BEV, xs[iy, ix], ys[iy, ix])
            np.testing.assert_allclose(out[:, iy, ix], want, atol=1e-5)


def test_slicer_is_the_official_grid_sample_on_the_official_grids() -> None:
    """BevFeatureSlicer: centres -49.75 .. 49.75 m divided by the first BEV centre's distance
    (51.2 - 0.256 m), ``grid_sample(bilinear, align_corners=True)``."""
    bev = BEVGrid()  # 200 x 200 of 0.512 m
    x = torch.randn(1, 4, 200, 200, dtype=torch.float64)
    centres = torch.arange(-49.75, 50.0, 0.5, dtype=torch.float64)
    norm = centres / (51.2 - 0.256)
    gy, gx = torch.meshgrid(norm, norm, indexing="ij")
    want = F.grid_sample(x, torch.stack([gx, gy], -1)[None], mode="bilinear", align_corners=True)
    got = BEVSlicer(bev, OCC_GRID)(x.float())
    assert got.shape == (1, 4, 200, 200)
    # float64 reference: the official float32 grid itself rounds the sample positions by ~1e-5
    assert (got - want).abs().max() < 2e-6


def test_slicer_pads_with_zeros_outside_the_bev() -> None:
    wide = BEVGrid(-80.0, 80.0, -80.0, 80.0, 16, 16)
    out = BEVSlicer(BEV, wide)(torch.ones(1, 1, BEV.ny, BEV.nx))[0, 0].numpy()
    xs, ys = wide.cell_centers()
    outside = (np.abs(xs) > 51.2) | (np.abs(ys) > 51.2)
    assert (out[outside] == 0).all()
    inner = (np.abs(xs) < 51.2 - BEV.res_x / 2) & (np.abs(ys) < 51.2 - BEV.res_y / 2)
    np.testing.assert_allclose(out[inner], 1.0, atol=1e-6)


# --- the official configuration -----------------------------------------------------------------
def test_official_config_uses_the_official_grid_and_threshold() -> None:
    cfg = official()
    assert cfg.occ.mask_threshold == 0.3
    head = build_occ_head(cfg)
    assert head.occ_grid == OCC_GRID and head.occ_grid.res_x == 0.5
    assert head.slicer is not None and head.mask_threshold == 0.3
    assert nano().occ.mask_threshold == 0.5 and build_occ_head(nano()).slicer is None
    small = dataclasses.replace(nano(), conventions="official")
    assert build_occ_head(small).occ_grid == official_occ_grid(50, 50)
    spec = {n: s for n, s, _ in graph_specs(cfg.to_dict())["occ"]["outputs"]}
    assert spec["occ_logits"][-2:] == OCC_GRID.shape


def _record_attention(head: OccHead) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    for layer in head.transformer_decoder.layers:
        orig = layer.forward

        def wrapped(pixels, agents, allowed, _orig=orig):  # noqa: ANN001, ANN202
            seen.append(allowed.clone())
            return _orig(pixels, agents, allowed)

        layer.forward = wrapped
    return seen


@pytest.mark.parametrize("threshold", [0.3, 0.2])
def test_attention_mask_is_sigmoid_at_least_the_threshold(threshold: float) -> None:
    """A pixel attends to the valid agents whose mask prediction's sigmoid is >= the threshold
    (official: masked where < attn_mask_thresh); a pixel no agent claims attends to all."""
    head = _small_head(threshold)
    with torch.no_grad():  # spread the mask predictions around the thresholds
        head.temporal_mlp_for_mask.layers[-1].weight.mul_(300.0)
        head.temporal_mlp_for_mask.layers[-1].bias.zero_()
    x = _inputs(1)
    seen = _record_attention(head)
    with torch.no_grad():
        head(**x)
        # block 0's mask written out from the head's own layers
        valid = x["agent_mask"][0] > 0.5
        pos = head.boxes_query_embedding_layer(_posemb(x["agent_boxes"][..., :2], head))
        ins = head.mode_fuser(x["motion_queries"]).max(dim=2)[0]
        ins = head.multi_query_fuser(torch.cat([ins, x["agent_queries"], pos], -1))
        state = x["bev"].transpose(1, 2).reshape(1, D, BEV.ny, BEV.nx)
        state = head.base_downscale(head.bev_light_proj(head.slicer(state)))
        cur = head.downscale_convs[0](state)
        emb = head.temporal_mlp_for_mask(head.temporal_mlps[0](ins))
        prob = torch.einsum("bqc,bchw->bqhw", emb, cur).sigmoid()[0].flatten(1).T  # (P, Na)
    hit = (prob >= threshold) & valid[None]
    want = torch.where(hit.any(-1, keepdim=True), hit, valid[None].expand_as(hit))
    got = seen[0][0, 0] > 0.5
    assert got.shape == want.shape
    assert torch.equal(got, want)
    v = prob[:, valid]
    assert ((v >= threshold) & (v < 0.5)).any() and (v < threshold).any()  # the threshold matters


def _posemb(xy: torch.Tensor, head: OccHead) -> torch.Tensor:
    from uniad.model.layers import pos2posemb2d

    return pos2posemb2d((xy - head.pc_min) / head.pc_size, D // 2)


def test_masked_agents_are_as_if_absent() -> None:
    """The official head sees only the vehicle tracks; the graph sees all slots with a mask: the
    unmasked rows' logits equal those of the head fed those rows alone."""
    head = _small_head()
    x = _inputs(3, n_valid=NA)
    keep = torch.tensor([0, 2, 3, 5])
    masked = {**x, "agent_mask": torch.zeros(1, NA)}
    masked["agent_mask"][0, keep] = 1.0
    alone = {k: (v if k == "bev" else v[:, keep]) for k, v in x.items()}
    alone["agent_mask"] = torch.ones(1, len(keep))
    with torch.no_grad():
        a = head(**masked)["occ_logits"][0]
        b = head(**alone)["occ_logits"][0]
    assert a.shape == (NA, TO, OCC.ny, OCC.nx)
    assert (a[keep] - b).abs().max() < 1e-4
    others = torch.tensor([1, 4])
    assert (a[others] == INVALID_LOGIT).all()


def test_no_vehicle_gives_finite_invalid_logits_and_no_occupancy() -> None:
    """The official ``no_query`` frame: the graph still runs (all rows masked) and decodes to
    nothing."""
    head = _small_head()
    with torch.no_grad():
        lg = head(**_inputs(5, n_valid=0))["occ_logits"]
    assert torch.isfinite(lg).all() and (lg == INVALID_LOGIT).all()
    out = decode_official_occ(lg.numpy(), np.arange(3), np.array([8, 9, 5]), np.ones(3))
    assert len(out.ins_kept_index) == 0 and not out.seg_out.any()


def test_exported_official_occ_graph_runs_and_matches_torch() -> None:
    head = _small_head()
    names = ["bev", "agent_queries", "motion_queries", "agent_boxes", "agent_mask"]
    x = _inputs(4)

    class Graph(torch.nn.Module):
        def __init__(self, h: OccHead) -> None:
            super().__init__()
            self.h = h

        def forward(self, *args: torch.Tensor) -> torch.Tensor:
            return self.h(*args)["occ_logits"]

    graph = Graph(head).eval()
    args = tuple(x[n] for n in names)
    _, data = export_checked(graph, args, names, ["occ_logits"])
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    (res,) = sess.run(["occ_logits"], {n: x[n].numpy() for n in names})
    with torch.no_grad():
        ref = graph(*args).numpy()
    assert res.shape == (1, NA, TO, OCC.ny, OCC.nx)
    assert np.abs(res - ref).max() < 1e-4


# --- the decode ---------------------------------------------------------------------------------
def test_vehicle_classes_are_the_official_vehicle_id_list() -> None:
    assert VEHICLE_LABELS == (0, 1, 2, 3, 4, 6, 7)  # not 5 barrier, 8 pedestrian, 9 cone
    labels = np.array([8, 0, 5, 7, 9, 6, 1, 2, 3, 4])
    np.testing.assert_array_equal(vehicle_index(labels), [1, 3, 5, 6, 7, 8, 9])
    rows = np.array([4, 0, 7, 2, 1, 3, 9, 5, 6, 8])
    mask = occupancy_agent_mask(rows, labels, 12)
    assert mask.dtype == np.float32 and mask.shape == (12,)
    np.testing.assert_array_equal(np.flatnonzero(mask), np.sort(rows[[1, 3, 5, 6, 7, 8, 9]]))


def test_decode_is_sigmoid_times_score_max_over_vehicles_thresholded() -> None:
    rng = np.random.default_rng(0)
    na, t, h, w = 8, 5, 6, 7
    logits = rng.normal(0, 3, (1, na, t, h, w)).astype(np.float32)
    labels = np.array([0, 8, 2, 5, 7])  # kept tracks 0, 2, 4 are vehicles
    rows = np.array([3, 0, 6, 1, 5])  # their graph rows
    scores = np.array([0.9, 0.8, 0.3, 0.7, 0.5], np.float32)
    out = decode_official_occ(logits, rows, labels, scores)
    np.testing.assert_array_equal(out.ins_kept_index, [0, 2, 4])
    np.testing.assert_array_equal(out.ins_occ_logits, logits[0][[3, 6, 5]])
    want = np.zeros((t, h, w))
    for k in (0, 2, 4):
        want = np.maximum(want, scores[k] / (1.0 + np.exp(-logits[0][rows[k]].astype(np.float64))))
    np.testing.assert_allclose(out.ins_occ_sigmoid_max, want, atol=1e-6)
    assert out.seg_out.shape == (1, t, 1, h, w) and out.seg_out.dtype == np.int64
    np.testing.assert_array_equal(out.seg_out[0, :, 0], (want > SEG_THRESHOLD).astype(np.int64))
    assert 0 < out.seg_out.mean() < 1
    keys = out.trace()
    assert keys["occ/ins_occ_logits_std"] == pytest.approx(logits[0][[3, 6, 5]].std(ddof=1), 1e-5)


def test_decode_without_vehicles_is_the_official_no_query() -> None:
    logits = np.zeros((4, 5, 3, 3), np.float32) + 5.0
    out = decode_official_occ(logits, np.array([0, 1]), np.array([8, 9]), np.array([0.9, 0.9]))
    assert out.ins_occ_logits.shape == (0, 5, 3, 3) and len(out.ins_kept_index) == 0
    assert (out.seg_out == 0).all() and out.seg_out.shape == (1, 5, 1, 3, 3)
    assert (out.ins_occ_sigmoid_max == 0).all()
    assert out.trace()["occ/ins_occ_logits_std"] == 0.0


def test_decode_refuses_bad_rows() -> None:
    lg = np.zeros((4, 5, 3, 3), np.float32)
    with pytest.raises(ValueError, match="graph rows"):
        decode_official_occ(lg, np.array([4]), np.array([0]), np.array([1.0]))
    with pytest.raises(ValueError, match="repeat"):
        decode_official_occ(lg, np.array([1, 1]), np.array([0, 0]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="must match"):
        decode_official_occ(lg, np.array([1, 2]), np.array([0]), np.array([1.0]))

"""BEV encoder: shapes, temporal fusion switch, ego-motion warp, camera visibility, ONNX export."""

import io
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import ego2img, transform
from uniad.model.bev_encoder import BEVEncoder, build_bev_encoder, build_image_encoder
from uniad.model.config import base, nano

CFG = nano()
H, W, D = CFG.bev.bev_h, CFG.bev.bev_w, CFG.embed_dims
RES = 2 * CFG.bev.range_m / W  # metres per cell


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def encoders():
    torch.manual_seed(0)
    return build_image_encoder(CFG).eval(), build_bev_encoder(CFG).eval()


@pytest.fixture(scope="module")
def rig_ego2img():
    hi, wi = CFG.image_size_hw
    rig = default_rig((wi, hi))
    mats = [
        ego2img(rig[c].intrinsic, transform(rig[c].translation, rig[c].rotation)) for c in CAMERAS
    ]
    return torch.tensor(np.stack(mats), dtype=torch.float32)[None]


def _inputs(ego2img_, seed=0, valid=1.0):
    g = torch.Generator().manual_seed(seed)
    return dict(
        images=torch.randn(1, 6, 3, *CFG.image_size_hw, generator=g),
        ego2img=ego2img_,
        prev_bev=torch.randn(1, H * W, D, generator=g),
        prev_bev_valid=torch.tensor([valid]),
        prev2curr=torch.eye(4)[None],
        can_bus=torch.randn(1, 18, generator=g),
    )


def _run(encoders, x, feats=None):
    ie, be = encoders
    feats = ie(x["images"]) if feats is None else feats
    return be(feats, x["ego2img"], x["prev_bev"], x["prev_bev_valid"], x["prev2curr"], x["can_bus"])


def test_output_shape_and_gradients(encoders, rig_ego2img):
    ie, be = encoders
    x = _inputs(rig_ego2img)
    bev = _run(encoders, x)
    assert bev.shape == (1, H * W, D)
    assert torch.isfinite(bev).all()
    bev.square().mean().backward()
    missing = [
        n for m in (ie, be) for n, p in m.named_parameters() if p.requires_grad and p.grad is None
    ]
    assert missing == []
    for m in (ie, be):
        m.zero_grad(set_to_none=True)


@torch.no_grad()
def test_invalid_prev_bev_is_ignored_valid_one_is_used(encoders, rig_ego2img):
    ie, _ = encoders
    a = _inputs(rig_ego2img, seed=1, valid=0.0)
    feats = ie(a["images"])
    b = dict(a, prev_bev=a["prev_bev"] * 3 + 1)
    torch.testing.assert_close(
        _run(encoders, a, feats), _run(encoders, b, feats), atol=1e-6, rtol=0
    )
    a1, b1 = dict(a, prev_bev_valid=torch.ones(1)), dict(b, prev_bev_valid=torch.ones(1))
    assert (_run(encoders, a1, feats) - _run(encoders, b1, feats)).abs().max() > 1e-3


def _bev_image(bev):
    return bev[0].view(H, W, -1)


@torch.no_grad()
def test_warp_identity_keeps_the_bev(encoders):
    _, be = encoders
    prev = torch.randn(1, H * W, D)
    torch.testing.assert_close(be.warp_prev_bev(prev, torch.eye(4)[None]), prev, atol=1e-4, rtol=0)


@torch.no_grad()
def test_warp_forward_motion_moves_features_back(encoders):
    _, be = encoders
    prev = torch.zeros(1, H * W, D)
    iy, ix = 20, 30
    _bev_image(prev)[iy, ix] = 1.0
    # the ego drove 2 cells forward (+x): a static point is 2 cells further back now
    p2c = torch.eye(4)[None].clone()
    p2c[0, 0, 3] = -2 * RES
    out = _bev_image(be.warp_prev_bev(prev, p2c))
    assert out[iy, ix - 2].min() == pytest.approx(1.0, abs=1e-5)
    assert out.sum() == pytest.approx(D, abs=1e-3)  # nothing else lit up


@torch.no_grad()
def test_warp_rotation(encoders):
    _, be = encoders
    prev = torch.zeros(1, H * W, D)
    # a point ahead of the ego (x > 0, y ~ 0) in the previous frame ...
    iy, ix = H // 2, W // 2 + 10
    _bev_image(prev)[iy, ix] = 1.0
    # ... after the ego turned 90 deg left it lies to the right (y < 0): p_curr = Rz(-90) p_prev
    a = -math.pi / 2
    p2c = torch.eye(4)[None].clone()
    p2c[0, :2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    out = _bev_image(be.warp_prev_bev(prev, p2c))
    x_prev = (ix + 0.5) * RES - CFG.bev.range_m
    row = round((-x_prev + CFG.bev.range_m) / RES - 0.5)
    col = round((0.5 * RES + CFG.bev.range_m) / RES - 0.5)  # y_prev = +0.5 cell -> x_curr
    assert out[row, col].min() == pytest.approx(1.0, abs=1e-4)


@torch.no_grad()
def test_points_behind_a_camera_are_masked(encoders, rig_ego2img):
    ie, be = encoders
    _, mask = be.project(rig_ego2img)  # (1, 6, HW, Z)
    xs = be.ref_3d[0, :, 0]  # cell-centre x in metres, (HW,)
    front, back = CAMERAS.index("CAM_FRONT"), CAMERAS.index("CAM_BACK")
    assert mask[0, front][xs < -2].sum() == 0  # behind the front camera
    assert mask[0, back][xs > 2].sum() == 0  # ahead of the car = behind the back camera
    assert mask[0, front][xs > 5].sum() > 0 and mask[0, back][xs < -5].sum() > 0

    x = _inputs(rig_ego2img, seed=2)
    feats = ie(x["images"])
    bumped = [f.clone() for f in feats]
    bumped[0][:, back] += 5.0
    diff = (_run(encoders, x, feats) - _run(encoders, x, bumped)).abs().amax(-1)[0]  # (HW,)
    seen_by_back = mask[0, back].sum(-1) > 0
    assert diff[~seen_by_back].max() < 1e-5  # cells the back camera cannot see do not move
    assert diff[seen_by_back].min() > 1e-4


def test_sca_points_must_divide_into_pillar_anchors():
    cfg = nano()
    cfg.bev.sca_points = 6
    with pytest.raises(ValueError, match="num_points_in_pillar"):
        build_bev_encoder(cfg)


def test_base_bev_encoder_matches_official_tensors():
    be = build_bev_encoder(base())
    ours = {}
    for k, v in be.state_dict().items():
        head = k.startswith(("bev_embedding", "positional_encoding"))
        ours[("pts_bbox_head." if head else "pts_bbox_head.transformer.") + k] = tuple(v.shape)
    official = {}
    for line in (
        (
            __import__("pathlib").Path(__file__).resolve().parents[2]
            / "model/reference/uniad_base_e2e_state_dict.tsv"
        )
        .read_text()
        .splitlines()
    ):
        name, shape = line.split("\t")
        official[name] = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
    assert all(official.get(k) == s for k, s in ours.items()), [
        k for k, s in ours.items() if official.get(k) != s
    ]
    encoder_official = [k for k in official if k.startswith("pts_bbox_head.transformer.encoder.")]
    assert set(encoder_official) <= set(ours)


class _Graph(torch.nn.Module):
    def __init__(self, ie, be):
        super().__init__()
        self.ie, self.be = ie, be

    def forward(self, images, ego2img_, prev_bev, prev_bev_valid, prev2curr, can_bus):
        return self.be(self.ie(images), ego2img_, prev_bev, prev_bev_valid, prev2curr, can_bus)


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_onnx_export_matches_torch(encoders, rig_ego2img):
    graph = _Graph(*encoders).eval()
    x = _inputs(rig_ego2img, seed=3)
    p2c = torch.eye(4)[None].clone()
    p2c[0, 0, 3] = -1.3  # a real warp inside the graph
    x["prev2curr"] = p2c
    args = tuple(x.values())
    model, data = export_checked(graph, args, list(x), ["bev"])
    assert "GridSample" in {n.op_type for n in model.graph.node}
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {k: v.numpy() for k, v in x.items()})
    with torch.no_grad():
        want = graph(*args).numpy()
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


class _MultiLevel(torch.nn.Module):
    def __init__(self, be):
        super().__init__()
        self.be = be

    def forward(self, f0, f1, f2, ego2img_, prev_bev, prev_bev_valid, prev2curr, can_bus):
        return self.be([f0, f1, f2], ego2img_, prev_bev, prev_bev_valid, prev2curr, can_bus)


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
def test_onnx_export_with_three_levels_and_two_layers(rig_ego2img):
    torch.manual_seed(4)
    be = BEVEncoder(
        embed_dims=32,
        bev_h=10,
        bev_w=12,
        x_range=(-20.0, 20.0),
        y_range=(-20.0, 20.0),
        z_range=(-2.0, 3.0),
        image_size_hw=tuple(CFG.image_size_hw),
        num_levels=3,
        num_layers=2,
        num_heads=4,
        num_points_in_pillar=2,
        sca_points=4,
        tsa_points=2,
        ffn_dim=64,
    ).eval()
    hi, wi = CFG.image_size_hw
    feats = [torch.randn(1, 6, 32, hi // s, wi // s) for s in (8, 16, 32)]
    args = (
        *feats,
        rig_ego2img,
        torch.randn(1, 120, 32),
        torch.ones(1),
        torch.eye(4)[None],
        torch.randn(1, 18),
    )
    graph = _MultiLevel(be)
    buf = io.BytesIO()
    torch.onnx.export(graph, args, buf, opset_version=17, dynamo=False)
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    (got,) = sess.run(
        None, {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args, strict=True)}
    )
    with torch.no_grad():
        want = graph(*args).numpy()
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=0)


def _with_sca_max(be: BEVEncoder, k: int) -> BEVEncoder:
    for layer in be.encoder.layers:
        layer.attentions[1].max_queries = k
    return be


@torch.no_grad()
def test_rebatched_spatial_cross_attention_equals_all_queries(rig_ego2img):
    """K queries per camera (the visible ones) give the BEV of all Q, in torch and ONNX."""
    torch.manual_seed(5)
    ie, be = build_image_encoder(CFG).eval(), build_bev_encoder(CFG).eval()
    assert CFG.bev.sca_max_queries > 0  # nano rebatches
    x = _inputs(rig_ego2img, seed=6)
    feats = ie(x["images"])
    rebatched = _run((ie, be), x, feats)
    full = _run((ie, _with_sca_max(be, 0)), x, feats)
    torch.testing.assert_close(rebatched, full, atol=2e-5, rtol=1e-5)
    _with_sca_max(be, CFG.bev.sca_max_queries)
    # ONNX of the rebatched encoder
    graph = _Graph(ie, be).eval()
    args = tuple(x.values())
    model, data = export_checked(graph, args, list(x), ["bev"])
    assert {"TopK", "CumSum", "Gather"} <= {n.op_type for n in model.graph.node}
    # the rebatch's ranking and counting are integer arithmetic: OpenVINO's bf16 precision
    # turns float tensors into bfloat16 (8 significant bits), where a float ranking key tied
    # neighbouring queries and a float cumsum stopped counting at 256 (tracks moved ~6 m)
    inferred = onnx.shape_inference.infer_shapes(model)
    types = {v.name: v.type.tensor_type.elem_type for v in inferred.graph.value_info}
    for n in inferred.graph.node:
        if n.op_type in ("TopK", "CumSum"):
            assert types[n.input[0]] in (onnx.TensorProto.INT32, onnx.TensorProto.INT64), n.name
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {k: v.numpy() for k, v in x.items()})
    np.testing.assert_allclose(got, full.numpy(), atol=1e-4, rtol=0)
    # too small a K is an error in eager mode, not a silent drop
    _with_sca_max(be, 100)
    with pytest.raises(ValueError, match="sca_max_queries"):
        _run((ie, be), x, feats)
    _with_sca_max(be, CFG.bev.sca_max_queries)


def test_numpy_cells_seen_bounds_the_encoders_count(encoders, rig_ego2img):
    """The runtime's torch-free count (uniad.geometry.bev_cells_seen) >= the encoder's mask."""
    from uniad.geometry import bev_cells_seen

    _, be = encoders
    _, mask = be.project(rig_ego2img)
    model_count = (mask.sum(-1) > 0)[0].sum(1).numpy()
    count = bev_cells_seen(
        rig_ego2img[0].numpy(),
        CFG.grid(),
        CFG.bev.z_range,
        CFG.bev.num_points_in_pillar,
        tuple(CFG.image_size_hw),
    )
    assert (count >= model_count).all() and (count <= model_count + 5).all()
    assert count.max() <= CFG.bev.sca_max_queries  # the default rig fits nano's graph

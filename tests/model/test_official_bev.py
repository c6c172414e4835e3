"""The official BEV temporal alignment: nearest-neighbour rotation of the previous BEV about the
grid centre, and the TSA reference-point shift that applies to both queues."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from uniad.model.bev_encoder import build_bev_encoder
from uniad.model.config import nano


def small_official_encoder():
    cfg = nano()
    cfg.conventions = "official"
    torch.manual_seed(0)
    return build_bev_encoder(cfg).eval(), cfg


def rotate_reference(img: np.ndarray, angle_deg: float) -> np.ndarray:
    """(H, W, D) rotated by angle_deg about the centre, nearest, zeros outside, written out
    pixel by pixel: output pixel (i, j) reads the input where the inverse rotation puts it."""
    h, w, _ = img.shape
    a = math.radians(-angle_deg)
    c, s = math.cos(a), math.sin(a)
    out = np.zeros_like(img)
    for i in range(h):
        for j in range(w):
            gx, gy = j - (w - 1) / 2, i - (h - 1) / 2
            ix = round(c * gx + s * gy + (w - 1) / 2)
            iy = round(-s * gx + c * gy + (h - 1) / 2)
            if 0 <= ix < w and 0 <= iy < h:
                out[i, j] = img[iy, ix]
    return out


@pytest.mark.parametrize("angle", [0.0, 3.7, -12.2, 90.0, 161.3])
def test_prev_bev_rotation_is_nearest_about_the_centre(angle):
    enc, cfg = small_official_encoder()
    h, w = cfg.bev.bev_h, cfg.bev.bev_w
    img = np.random.default_rng(0).normal(size=(h, w, 3)).astype(np.float32)
    a = -math.radians(angle)
    got = enc.rotate_prev_bev(
        torch.from_numpy(img.reshape(1, h * w, 3)), torch.tensor([math.cos(a)]),
        torch.tensor([math.sin(a)]),
    )  # fmt: skip
    want = rotate_reference(img, angle)
    assert np.array_equal(got[0].numpy().reshape(h, w, 3), want)


def test_rotation_by_90_degrees_turns_the_grid():
    enc, cfg = small_official_encoder()
    h, w = cfg.bev.bev_h, cfg.bev.bev_w
    img = np.zeros((h, w, 1), np.float32)
    img[h // 2, w - 1] = 1.0  # a cell at the +x edge
    a = -math.pi / 2
    out = enc.rotate_prev_bev(
        torch.from_numpy(img.reshape(1, -1, 1)), torch.tensor([math.cos(a)]),
        torch.tensor([math.sin(a)]),
    )  # fmt: skip
    i, j = np.unravel_index(int(out[0, :, 0].argmax()), (h, w))
    assert j == w // 2 and i in (0, h - 1)  # it moved to a y edge: a quarter turn


def _run(enc, cfg, prev_valid: float, shift, can_bus=None, prev2curr=None):
    g = torch.Generator().manual_seed(1)
    d, hw = cfg.embed_dims, cfg.bev.bev_h * cfg.bev.bev_w
    hi, wi = cfg.image_size_hw
    feats = [torch.randn(1, 6, d, hi // 8, wi // 8, generator=g)]
    from uniad.model.graphs import rig_ego2img

    e2i = torch.from_numpy(rig_ego2img(tuple(cfg.image_size_hw)))[None]
    prev = torch.randn(1, hw, d, generator=g)
    cb = torch.zeros(1, 18) if can_bus is None else can_bus
    with torch.no_grad():
        return enc(
            feats, e2i, prev, torch.tensor([prev_valid]), prev2curr, cb,
            bev_shift=torch.tensor([[*shift, 1.0, 0.0]], dtype=torch.float32),
        )  # fmt: skip


def test_tsa_shift_applies_without_history_too():
    """The official encoder shifts its 2-D reference points in place: a frame without history
    samples its own queries at the shifted points as well."""
    enc, cfg = small_official_encoder()
    base = _run(enc, cfg, 0.0, [0.0, 0.0])
    moved = _run(enc, cfg, 0.0, [0.05, -0.03])
    assert not torch.allclose(base, moved)
    # prev2curr plays no part in the official alignment
    p2c = torch.eye(4)[None].clone()
    p2c[0, 0, 3] = 5.0
    assert torch.equal(
        _run(enc, cfg, 1.0, [0.01, 0.0]), _run(enc, cfg, 1.0, [0.01, 0.0], prev2curr=p2c)
    )


def test_official_encoder_needs_the_shift():
    enc, cfg = small_official_encoder()
    with pytest.raises(ValueError, match="bev_shift"):
        enc([torch.zeros(1, 6, 64, 16, 28)], torch.zeros(1, 6, 4, 4), torch.zeros(1, 2500, 64),
            torch.zeros(1), None, torch.zeros(1, 18))  # fmt: skip

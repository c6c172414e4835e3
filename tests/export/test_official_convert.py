"""uniad convert: what it accepts, what it refuses (with what it found), and a conversion of
random official-layout weights made from the shipped tensor list."""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from uniad.export.official import (
    SEG_LEVEL_KEY,
    ConvertError,
    convert,
    read_anchors,
    read_official_checkpoint,
    seg_attn_levels,
)
from uniad.model.checkpoint import read_official_tsv


def official_layout(
    seed: int = 0, levels: int = 4, level_embeds: int | None = None
) -> dict[str, torch.Tensor]:
    """Random tensors with every official name and shape (model/reference/...tsv)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape in read_official_tsv().items():
        if name.endswith("num_batches_tracked"):
            out[name] = torch.zeros(shape, dtype=torch.int64)
        elif name.endswith("running_var"):
            out[name] = torch.ones(shape)
        else:
            out[name] = torch.randn(shape, generator=g) * 0.02
    if levels == 1:
        for name in list(out):
            if name.startswith("seg_head.") and (
                name.endswith("attention_weights.weight") or name.endswith("attention_weights.bias")
            ):
                out[name] = out[name][: out[name].shape[0] // 4].clone()
            if name.startswith("seg_head.") and "sampling_offsets" in name:
                out[name] = out[name][: out[name].shape[0] // 4].clone()
        rows = level_embeds or 1  # the official transformer may keep 4 whatever the levels
        out["seg_head.transformer.level_embeds"] = out["seg_head.transformer.level_embeds"][:rows]
    return out


def anchors_file(path, shape=(6, 12, 2), groups=4):
    rng = np.random.default_rng(0)
    with open(path, "wb") as f:
        pickle.dump(
            {"anchors_all": [rng.normal(size=shape).astype(np.float32) for _ in range(groups)]}, f
        )
    return path


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_refuses_what_is_not_an_official_checkpoint(tmp_path):
    with pytest.raises(ConvertError, match="no such file"):
        read_official_checkpoint(tmp_path / "none.pth")
    text = tmp_path / "notes.pth"
    text.write_text("hello")
    with pytest.raises(ConvertError, match="not a PyTorch checkpoint"):
        read_official_checkpoint(text)
    ours = tmp_path / "ours.pt"
    torch.save({"format": "uniad-checkpoint", "config": {}, "model": {"w": torch.zeros(1)}}, ours)
    with pytest.raises(ConvertError, match="checkpoint of this project"):
        read_official_checkpoint(ours)
    other = tmp_path / "resnet.pth"
    torch.save({"state_dict": {"conv1.weight": torch.zeros(1)}}, other)
    with pytest.raises(ConvertError, match="lacks img_backbone.conv1.weight.*first keys are conv1"):
        read_official_checkpoint(other)
    evil = tmp_path / "evil.pth"
    with open(evil, "wb") as f:
        pickle.dump(_Evil(), f)
    with pytest.raises(ConvertError, match="without running code"):
        read_official_checkpoint(evil)


def test_seg_level_count_from_the_checkpoint():
    assert seg_attn_levels({SEG_LEVEL_KEY: torch.zeros(128, 256)}) == 4
    assert seg_attn_levels({SEG_LEVEL_KEY: torch.zeros(32, 256)}) == 1
    with pytest.raises(ConvertError, match="expected 128"):
        seg_attn_levels({SEG_LEVEL_KEY: torch.zeros(64, 256)})


def test_anchors_file_rules(tmp_path):
    a = read_anchors(anchors_file(tmp_path / "a.pkl"))
    assert a.shape == (4, 6, 12, 2) and a.dtype == np.float32
    with pytest.raises(ConvertError, match=r"shape \(3, 6, 12, 2\)"):
        read_anchors(anchors_file(tmp_path / "b.pkl", groups=3))
    evil = tmp_path / "evil.pkl"
    with open(evil, "wb") as f:
        pickle.dump({"anchors_all": _Evil()}, f)
    with pytest.raises(ConvertError, match="refers to builtins.print"):
        read_anchors(evil)
    other = tmp_path / "other.pkl"
    with open(other, "wb") as f:
        pickle.dump({"centers": []}, f)
    with pytest.raises(ConvertError, match="keys"):
        read_anchors(other)


@pytest.mark.parametrize("levels,embeds", [(4, 4), (1, 1), (1, 4)])
def test_conversion_of_random_official_weights(tmp_path, levels, embeds):
    sd = official_layout(seed=levels, levels=levels, level_embeds=embeds)
    pth = tmp_path / "official.pth"
    torch.save({"meta": {"epoch": 20}, "state_dict": sd}, pth)
    info = convert(pth, anchors_file(tmp_path / "a.pkl"), tmp_path / "m", (448, 800), export=False)
    assert info["source"]["seg_attn_levels"] == levels
    ckpt = torch.load(tmp_path / "m" / "checkpoint.pt", weights_only=False)
    cfg = ckpt["config"]
    assert cfg["conventions"] == "official" and tuple(cfg["image_size_hw"]) == (448, 800)
    assert cfg["map"]["attn_levels"] == levels
    w = ckpt["model"]
    emb = w["seg_head.transformer.level_embeds"]
    assert emb.shape[0] == levels and torch.equal(
        emb, sd["seg_head.transformer.level_embeds"][:levels]
    )
    # the DCNv2 offsets, the caffe backbone and the BEV queries arrive unchanged
    off = "img_backbone.layer3.0.conv2.conv_offset.weight"
    ours = [k for k in w if k.endswith("layer3.0.conv2.conv_offset.weight")]
    assert len(ours) == 1 and torch.equal(w[ours[0]], sd[off])
    q = [k for k in w if k.endswith("bev_embedding.weight") and "bev_encoder" in k]
    assert torch.equal(w[q[0]], sd["pts_bbox_head.bev_embedding.weight"])
    assert w["motion_head.kmeans_anchors"].shape == (4, 6, 12, 2)


def test_cli_names_the_problem(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "uniad.cli", "convert", "--official", str(tmp_path / "x.pth"),
         "--anchors", str(tmp_path / "a.pkl"), "--out", str(tmp_path / "m")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 2 and "no such file" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "uniad.cli", "convert", "--official", "x", "--anchors", "a",
         "--image-size", "448by800", "--out", str(tmp_path / "m")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 2 and "expected HxW" in r.stderr

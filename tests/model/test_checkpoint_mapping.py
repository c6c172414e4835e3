"""Checkpoints and the official ``uniad_base_e2e.pth`` name mapping (base config on the meta device)."""

from __future__ import annotations

import pytest
import torch

from uniad.model.checkpoint import (
    OFFICIAL_ALIASES,
    convert_official_state_dict,
    coverage_report,
    format_coverage,
    load_checkpoint,
    model_from_checkpoint,
    official_mapping,
    read_official_tsv,
    save_checkpoint,
)
from uniad.model.config import UniADConfig, base, nano
from uniad.model.uniad import build_uniad

pytestmark = pytest.mark.usefixtures("one_torch_thread")


#: Official tensors mapped with equal shapes (of 2459); the other 61 are documented:
#: 52 DCN offsets, 4 + 2 + 2 + 1 tensors unused by the official forward (docs/MODEL.md).
MAPPED_AT_LEAST = 2398


@pytest.fixture(scope="module")
def base_meta():
    with torch.device("meta"):
        return build_uniad(base())


@pytest.fixture(scope="module")
def report(base_meta):
    return coverage_report(base_meta)


def test_every_mapped_tensor_has_the_official_shape(report, capsys):
    with capsys.disabled():
        print("\n" + format_coverage(report))
    assert report["shape_mismatches"] == []
    assert report["unexplained_unmapped"] == 0, [
        u
        for m in report["modules"].values()
        for u in m["unmapped"]
        if u["reason"].startswith("UNEX")
    ]
    assert report["mapped"] >= MAPPED_AT_LEAST
    assert report["total"] == len(read_official_tsv()) == 2459


def test_coverage_per_module_is_complete_outside_documented_quirks(report):
    for top, m in report["modules"].items():
        if top != "img_backbone":
            # only tensors the official forward never reads stay unmapped
            assert all("unused by the official forward" in u["reason"] for u in m["unmapped"]), top
        assert m["mapped"] + len(m["unmapped"]) == m["total"]
    backbone = report["modules"]["img_backbone"]["unmapped"]
    assert backbone and all("conv_offset" in u["key"] for u in backbone)
    ours_only = [u["key"] for u in report["ours_without_official"]]
    assert ours_only == ["motion_head.kmeans_anchors"]


def test_parameter_count_matches_the_official_model(base_meta):
    official = read_official_tsv()
    mapping = official_mapping(base_meta)
    sd = base_meta.state_dict()
    per_module: dict[str, int] = {}
    for name, p in base_meta.named_parameters():
        per_module[name.split(".")[0]] = per_module.get(name.split(".")[0], 0) + p.numel()
    total = sum(per_module.values())
    print({k: round(v / 1e6, 2) for k, v in per_module.items()}, f"total {total / 1e6:.1f} M")
    # the paper's model has about 125 M parameters; ours lacks only unused / DCN-offset tensors
    assert 110e6 < total < 130e6
    # every mapped parameter has exactly the official number of elements
    for key, name in mapping.items():
        if name in official:
            assert sd[key].numel() == torch.Size(official[name]).numel(), key


def test_official_state_dict_converts_back(tmp_path):
    cfg = nano()
    torch.manual_seed(0)
    model = build_uniad(cfg)
    ours = model.state_dict()
    mapping = official_mapping(model)
    official: dict[str, torch.Tensor] = {}
    owner: dict[str, str] = {}  # official name -> the first key of ours that reads it
    for key, name in mapping.items():
        if name not in official:
            official[name], owner[name] = ours[key].clone(), key
    for alias, source in OFFICIAL_ALIASES.items():
        official[alias] = official[source].clone()
    converted = convert_official_state_dict(official, cfg)
    assert set(converted) == set(mapping)
    for key, value in converted.items():
        assert torch.equal(value, official[mapping[key]]), key
    for key in owner.values():
        assert torch.equal(converted[key], ours[key]), key
    # the copies read their official source (e.g. the planner's BEV positional encoding)
    copied = [k for k, n in mapping.items() if owner[n] != k]
    assert "planning_head.positional_encoding.row_embed.weight" in copied
    fresh = build_uniad(cfg)
    missing, unexpected = fresh.load_state_dict(converted, strict=False)
    assert unexpected == [] and missing == ["motion_head.kmeans_anchors"]
    del official["reference_points.weight"]
    with pytest.raises(ValueError, match="reference_points.weight"):
        convert_official_state_dict(official, cfg)


def test_save_and_load_round_trip(tmp_path):
    cfg = nano()
    model = build_uniad(cfg)
    path = save_checkpoint(tmp_path / "ckpt" / "a.pt", model, cfg, extra={"progress": {"step": 7}})
    ckpt = load_checkpoint(path)
    assert ckpt["progress"] == {"step": 7}
    assert UniADConfig.from_dict(ckpt["config"]) == cfg
    # a config stored before track.velocity_update existed describes a model trained without it
    old = {**ckpt["config"], "track": dict(ckpt["config"]["track"])}
    del old["track"]["velocity_update"]
    assert cfg.track.velocity_update and not UniADConfig.from_dict(old).track.velocity_update
    rebuilt = model_from_checkpoint(path)
    for (k, a), (_, b) in zip(
        model.state_dict().items(), rebuilt.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    assert [p.name for p in (tmp_path / "ckpt").iterdir()] == ["a.pt"]  # no temporary left
    with pytest.raises(ValueError, match="must not override"):
        save_checkpoint(tmp_path / "b.pt", model, cfg, extra={"model": {}})
    torch.save({"state_dict": {}}, tmp_path / "official.pth")
    with pytest.raises(ValueError, match="uniad convert"):
        load_checkpoint(tmp_path / "official.pth")
    with pytest.raises(FileNotFoundError, match="uniad train"):
        load_checkpoint(tmp_path / "missing.pt")

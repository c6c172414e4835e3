"""scripts/widen_neck.py: a C4-only neck's tensors remapped onto the C3 + C4 nano neck."""

from __future__ import annotations

import pytest
import torch


def test_c4_lateral_moves_up_and_the_new_c3_lateral_starts_at_zero(load_script) -> None:
    from uniad.model.config import nano
    from uniad.model.uniad import build_uniad

    wn = load_script("widen_neck")
    own = build_uniad(nano()).state_dict()
    pre = wn.NECK
    # the checkpoint of the one-input neck: its only lateral conv is C4's, at index 0
    old = {k: v.clone() for k, v in own.items() if not k.startswith(f"{pre}lateral_convs.")}
    c4 = {t: torch.randn_like(own[f"{pre}lateral_convs.1.conv.{t}"]) for t in ("weight", "bias")}
    for t, v in c4.items():
        old[f"{pre}lateral_convs.0.conv.{t}"] = v
    new = wn.widen(old, own)
    assert set(new) == set(own)
    for t, v in c4.items():
        assert torch.equal(new[f"{pre}lateral_convs.1.conv.{t}"], v)
        c3 = new[f"{pre}lateral_convs.0.conv.{t}"]
        assert c3.shape == own[f"{pre}lateral_convs.0.conv.{t}"].shape and not c3.any()
    k = "bev_encoder.level_embeds"
    assert torch.equal(new[k], old[k])
    # a checkpoint that does not fit after the remap is refused with what is wrong
    old.pop(k)
    with pytest.raises(SystemExit, match="level_embeds"):
        wn.widen(old, own)

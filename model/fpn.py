"""Feature pyramid network (mmdet ``FPN``, ``add_extra_convs='on_output'``).

Parameter names ``lateral_convs.N.conv`` and ``fpn_convs.N.conv`` as mmdet's ``ConvModule`` (no
norm, with bias), so the official ``img_neck.*`` tensors map 1:1.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from uniad.model.config import UniADConfig
from uniad.model.layers import ConvModule


class FPN(nn.Module):
    """Top-down FPN with ``num_outs - len(in_channels)`` extra stride-2 levels on the last output.

    Args:
        in_channels: channels of the backbone maps (finest first).
        out_channels: D of every output level.
        num_outs: output levels. Fewer than the inputs keeps the ``num_outs`` finest: every
            input still feeds them through the top-down path, the coarser outputs get no
            3x3 conv (nano: C3 + C4 -> P3 only, stride 8 with C4's context).
        relu_before_extra_convs: apply ReLU before the extra convs (the official config does).
        relu_before_first_extra: with ``relu_before_extra_convs``, also before the first extra
            conv. mmdet's FPN (the official model) feeds the first extra conv the last output
            as it is and applies the ReLU only before the later ones: False there (config
            ``conventions = "official"``); True in the project's own configs.

    Forward: list of (N, C_i, h_i, w_i) -> list of ``num_outs`` maps (N, D, h, w), finest first.
    """

    def __init__(
        self,
        *,
        in_channels: list[int],
        out_channels: int,
        num_outs: int,
        relu_before_extra_convs: bool = True,
        relu_before_first_extra: bool = True,
    ) -> None:
        super().__init__()
        if num_outs < 1:
            raise ValueError(f"num_outs must be >= 1, got {num_outs}")
        self.num_ins, self.num_outs = len(in_channels), num_outs
        self.relu_before_extra_convs = relu_before_extra_convs
        self.relu_before_first_extra = relu_before_first_extra
        self.lateral_convs = nn.ModuleList(ConvModule(c, out_channels, 1) for c in in_channels)
        convs = [
            ConvModule(out_channels, out_channels, 3, padding=1)
            for _ in range(min(num_outs, self.num_ins))
        ]
        convs += [
            ConvModule(out_channels, out_channels, 3, 2, 1) for _ in range(num_outs - self.num_ins)
        ]
        self.fpn_convs = nn.ModuleList(convs)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        if len(feats) != self.num_ins:
            raise ValueError(f"FPN expects {self.num_ins} feature maps, got {len(feats)}")
        laterals = [conv(f) for conv, f in zip(self.lateral_convs, feats, strict=True)]
        for i in range(self.num_ins - 1, 0, -1):
            laterals[i - 1] = laterals[i - 1] + F.interpolate(
                laterals[i], size=laterals[i - 1].shape[-2:], mode="nearest"
            )
        outs = [self.fpn_convs[i](laterals[i]) for i in range(min(self.num_outs, self.num_ins))]
        for i in range(self.num_ins, self.num_outs):
            relu = self.relu_before_extra_convs and (
                i > self.num_ins or self.relu_before_first_extra
            )
            x = outs[-1].relu() if relu else outs[-1]
            outs.append(self.fpn_convs[i](x))
        return outs


def build_neck(cfg: UniADConfig, in_channels: list[int]) -> FPN:
    """The FPN of a config for backbone maps with ``in_channels``."""
    return FPN(
        in_channels=list(in_channels),
        out_channels=cfg.neck.out_channels,
        num_outs=cfg.neck.num_outs,
        relu_before_first_extra=cfg.conventions != "official",
    )

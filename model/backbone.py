"""ResNet image backbone (paper and official UniAD: caffe-style ResNet-101 with DCNv2 in stages 3-4).

Parameter names follow torchvision / mmdet (``conv1``, ``bn1``, ``layer1``..``layer4``,
``layerK.N.conv1/bn1/...``, ``downsample.0/1``) so the official ``img_backbone.*`` tensors map
1:1 for depth 101 and width 64.

Two options follow mmdet's ``ResNet``:

* ``style``: ``"pytorch"`` puts a bottleneck's stride on its 3x3 ``conv2``; ``"caffe"`` (the
  official config) on its first 1x1 ``conv1``. Basic blocks always stride their first 3x3.
* ``dcn_stages``: the 1-based stages whose bottleneck ``conv2`` is a modulated deformable
  convolution (``uniad.model.deform_conv.ModulatedDeformConv2d``; official: stages 3 and 4,
  26 convolutions in ResNet-101). Its ``conv2.weight`` and ``conv2.conv_offset.{weight,bias}``
  are the official tensors of the same names. Without DCN (the project's own configs) ``conv2``
  is a plain 3x3 convolution with the same ``conv2.weight`` shape.
"""

from __future__ import annotations

from torch import Tensor, nn

from uniad.model.config import UniADConfig
from uniad.model.deform_conv import ModulatedDeformConv2d

STYLES = ("pytorch", "caffe")

_BLOCKS = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}


class BasicBlock(nn.Module):
    """Two 3x3 convolutions (ResNet-18/34)."""

    expansion = 1

    def __init__(
        self, *, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 -> 1x1 with 4x expansion.

    Args:
        style: where the stride sits: ``"pytorch"`` on the 3x3 ``conv2``, ``"caffe"`` on the
            1x1 ``conv1`` (mmdet ``style``).
        dcn: ``conv2`` is a modulated deformable convolution (DCNv2, one deformable group).
    """

    expansion = 4

    def __init__(
        self,
        *,
        inplanes: int,
        planes: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        style: str = "pytorch",
        dcn: bool = False,
    ) -> None:
        super().__init__()
        if style not in STYLES:
            raise ValueError(f"ResNet style {style!r} is not supported; use one of {STYLES}")
        s1, s2 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, s1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2: nn.Module
        if dcn:
            self.conv2 = ModulatedDeformConv2d(planes, planes, 3, stride=s2, padding=1)
        else:
            self.conv2 = nn.Conv2d(planes, planes, 3, s2, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet returning the feature maps of ``out_stages``.

    Args:
        depth: 18, 34, 50 or 101.
        base_width: channels of the stem and of stage 1's 3x3 convolutions (64 in torchvision).
        out_stages: 1-based stages to return (stage k has stride 2 ** (k + 1)); stages after
            the last one returned are not built.
        frozen_stages: stem (0 -> nothing; 1 -> stem and stage 1; k -> stem and stages 1..k)
            get ``requires_grad = False`` and their BatchNorms stay in eval mode.
        norm_eval: keep every BatchNorm in eval mode during training (statistics frozen).
        style: ``"pytorch"`` (stride on a bottleneck's 3x3) or ``"caffe"`` (on its first 1x1).
        dcn_stages: 1-based stages whose bottleneck 3x3 convolutions are DCNv2 (bottleneck
            depths 50 / 101 only).

    Forward: images (N, 3, Hi, Wi) -> list of (N, C_k, Hi / 2^(k+1), Wi / 2^(k+1)) for k in
    ``out_stages``; ``out_channels`` lists C_k.
    """

    def __init__(
        self,
        *,
        depth: int,
        base_width: int = 64,
        out_stages: tuple[int, ...] = (2, 3, 4),
        frozen_stages: int = -1,
        norm_eval: bool = False,
        style: str = "pytorch",
        dcn_stages: tuple[int, ...] = (),
    ) -> None:
        super().__init__()
        if depth not in _BLOCKS:
            raise ValueError(f"ResNet depth {depth} is not supported; use one of {sorted(_BLOCKS)}")
        if not out_stages or any(s not in (1, 2, 3, 4) for s in out_stages):
            raise ValueError(f"out_stages {out_stages} must be a non-empty subset of (1, 2, 3, 4)")
        if style not in STYLES:
            raise ValueError(f"ResNet style {style!r} is not supported; use one of {STYLES}")
        if any(s not in (1, 2, 3, 4) for s in dcn_stages):
            raise ValueError(f"dcn_stages {dcn_stages} must be a subset of (1, 2, 3, 4)")
        kind, counts = _BLOCKS[depth]
        if dcn_stages and kind != "bottleneck":
            raise ValueError(
                f"dcn_stages {dcn_stages} need a bottleneck ResNet (depth 50 or 101), got depth "
                f"{depth}; set dcn_stages=()"
            )
        self.style, self.dcn_stages = style, tuple(dcn_stages)
        block = BasicBlock if kind == "basic" else Bottleneck
        self.out_stages, self.frozen_stages, self.norm_eval = (
            tuple(out_stages),
            frozen_stages,
            norm_eval,
        )
        self.conv1 = nn.Conv2d(3, base_width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = base_width
        self.out_channels: list[int] = []
        stage_channels = []
        # stages after the last requested one are not built (they would get no gradient)
        for i, n in enumerate(counts[: max(self.out_stages)]):
            planes = base_width * 2**i
            stride = 1 if i == 0 else 2
            layers = []
            for j in range(n):
                down = None
                if j == 0 and (stride != 1 or inplanes != planes * block.expansion):
                    down = nn.Sequential(
                        nn.Conv2d(inplanes, planes * block.expansion, 1, stride, bias=False),
                        nn.BatchNorm2d(planes * block.expansion),
                    )
                extra = {}
                if block is Bottleneck:
                    extra = {"style": style, "dcn": i + 1 in self.dcn_stages}
                layers.append(
                    block(
                        inplanes=inplanes,
                        planes=planes,
                        stride=stride if j == 0 else 1,
                        downsample=down,
                        **extra,
                    )
                )
                inplanes = planes * block.expansion
            self.add_module(f"layer{i + 1}", nn.Sequential(*layers))
            stage_channels.append(inplanes)
        self.out_channels = [stage_channels[s - 1] for s in self.out_stages]
        self.out_strides = [2 ** (s + 1) for s in self.out_stages]
        self._freeze()

    def _frozen_modules(self) -> list[nn.Module]:
        if self.frozen_stages < 0:
            return []
        mods: list[nn.Module] = [self.conv1, self.bn1]
        mods += [
            getattr(self, f"layer{i}")
            for i in range(1, min(self.frozen_stages, max(self.out_stages)) + 1)
        ]
        return mods

    def _freeze(self) -> None:
        for m in self._frozen_modules():
            m.eval()
            for p in m.parameters():
                p.requires_grad = False

    def train(self, mode: bool = True) -> ResNet:
        super().train(mode)
        self._freeze()
        if mode and self.norm_eval:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        last = max(self.out_stages)
        for i in range(1, last + 1):
            x = getattr(self, f"layer{i}")(x)
            if i in self.out_stages:
                outs.append(x)
        return outs


def build_backbone(cfg: UniADConfig) -> ResNet:
    """The image backbone of a config (``cfg.backbone``)."""
    b = cfg.backbone
    return ResNet(
        depth=b.depth,
        base_width=b.base_width,
        out_stages=tuple(b.out_stages),
        frozen_stages=b.frozen_stages,
        norm_eval=b.norm_eval,
        style=b.style,
        dcn_stages=tuple(b.dcn_stages),
    )

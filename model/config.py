"""Typed model configurations: ``base`` (the paper), ``tiny`` (UniAD-tiny deployment), ``nano``.

Only factories (``build_*`` functions) read a config; module constructors take explicit keyword
arguments. A config is saved inside every checkpoint and every export manifest
(``UniADConfig.to_dict`` / ``UniADConfig.from_dict``), so a model can always be rebuilt from
the file it came in. This module imports no torch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from uniad import graph_spec
from uniad.conventions import CLASSES, MAP_STUFF_CLASSES, MAP_THING_CLASSES, BEVGrid
from uniad.official import NUSCENES_IMAGE_HW, padded_hw


@dataclass
class BackboneConfig:
    depth: int = 101  # ResNet depth: 18, 34, 50, 101
    base_width: int = 64  # channels of the stem / first stage (64 in torchvision ResNets)
    out_stages: tuple[int, ...] = (2, 3, 4)  # ResNet stages fed to the FPN (C3, C4, C5)
    frozen_stages: int = 1  # stem + stage 1 frozen, as the official config
    norm_eval: bool = True  # BatchNorm in eval mode during training (official)
    # "pytorch": a bottleneck's stride on its 3x3 conv2; "caffe" (official UniAD / mmdet
    # style='caffe'): the stride on the first 1x1 conv1
    style: str = "pytorch"
    # 1-based stages whose 3x3 convolutions are modulated deformable convolutions (DCNv2,
    # official UniAD: stages 3 and 4); () = plain convolutions
    dcn_stages: tuple[int, ...] = ()


@dataclass
class NeckConfig:
    out_channels: int = 256  # D
    num_outs: int = 4  # FPN levels (one extra conv level on top of the last input in base)


@dataclass
class BEVConfig:
    bev_h: int = 200  # grid rows (y)
    bev_w: int = 200  # grid cols (x)
    range_m: float = 51.2  # half extent of x and y
    z_range: tuple[float, float] = (-5.0, 3.0)  # pillar height range in the ego frame, metres
    num_points_in_pillar: int = 4  # Z anchors of spatial cross-attention
    encoder_layers: int = 6
    num_heads: int = 8
    sca_points: int = 8  # sampling points per head per level (spatial cross-attention)
    tsa_points: int = 4  # sampling points per head (temporal self-attention)
    ffn_dim: int = 512
    can_bus_dim: int = 18  # ego-motion / can-bus vector length (see docs/DESIGN.md)
    # spatial cross-attention computes at most this many BEV queries per camera, the ones the
    # camera sees (BEVFormer's max_len rebatch with a static size; 0 = all H * W). The default
    # nuScenes rig sees at most 623 of 50 x 50 and 9885 of 200 x 200 cells per camera.
    sca_max_queries: int = 0

    def grid(self) -> BEVGrid:
        r = self.range_m
        return BEVGrid(-r, r, -r, r, self.bev_w, self.bev_h)


@dataclass
class TrackConfig:
    num_det_queries: int = 900  # detection queries
    track_capacity: int = 128  # fixed number of track-query slots in the runtime
    decoder_layers: int = 6
    num_heads: int = 8
    points: int = 4
    ffn_dim: int = 512
    num_classes: int = len(CLASSES)
    memory_bank_len: int = 4  # frames kept by the memory bank
    # "learned" (official) or "bev_heatmap" (queries selected from BEV heatmap peaks, see
    # model/track_former.py); nano uses the latter
    query_init: str = "learned"
    heatmap_weight: float = 1.0  # weight of the BEV centre-heatmap loss (bev_heatmap only)
    # sigmoid focal loss alpha of the classification (official 0.25); 0.25 weights a positive
    # a third of a negative, which holds an undertrained detector's scores under the runtime's
    # absolute 0.4 birth score, so nano uses 0.5 (see docs/TRAINING.md)
    focal_alpha: float = 0.25
    # move each track's reference point by its predicted velocity x dt before the ego-motion
    # compensation (the official ``velo_update``, in training and inference); models exported
    # before this option existed were trained without it and run without it
    velocity_update: bool = True


@dataclass
class MapConfig:
    num_thing_queries: int = 300
    num_stuff_queries: int = len(MAP_STUFF_CLASSES)
    num_thing_classes: int = len(MAP_THING_CLASSES)
    location_layers: int = 6
    mask_layers: int = 4
    num_heads: int = 8
    points: int = 4
    ffn_dim: int = 512
    mask_downsample: int = 1  # map masks at BEV resolution / this
    encoder_layers: int = 6  # Panoptic SegFormer's own deformable encoder over the BEV
    stuff_mask_layers: int = 6  # stuff mask decoder blocks (the thing decoder has mask_layers)
    attn_levels: int = 4  # official deformable attention level count (all on the one BEV level)


@dataclass
class MotionConfig:
    num_modes: int = 6  # K
    steps: int = 12  # T
    layers: int = 3
    num_heads: int = 8
    points: int = 4  # agent-goal deformable attention points
    ffn_dim: int = 512
    max_agents: int = 0  # 0: same as TrackConfig.track_capacity


@dataclass
class OccConfig:
    steps: int = 5  # T_o
    feat_downsample: int = 4  # dense occupancy features at BEV resolution / this
    attn_downsample: int = 8  # pixel-agent attention at BEV resolution / this
    num_heads: int = 8
    ffn_dim: int = 2048
    hidden_dim: int = 256
    mask_threshold: float = 0.5


@dataclass
class PlannerConfig:
    steps: int = 6  # T_p
    layers: int = 3
    num_heads: int = 8
    ffn_dim: int = 512
    num_commands: int = 3
    bev_adapter_dim: int = 128
    # The paper's planning-only ablation (Table 2): the planner sees only the BEV and the
    # command; learned queries stand in for the ego track query and the ego motion queries.
    # Off in every shipped config (no extra tensors then).
    plan_only: bool = False


@dataclass
class OptimizerConfig:
    """The inference-only collision optimizer (paper Eq. 9; numpy, uniad.planning)."""

    lambda_coord: float = 1.0
    lambda_obs: float = 5.0
    sigma: float = 1.0
    radius_m: float = 5.0  # d: occupied cells farther than this from a waypoint are ignored
    iterations: int = 20


@dataclass
class UniADConfig:
    name: str = "base"
    # "project": this project's own conventions (ego frame, RGB ImageNet normalisation, ...);
    # "official": the official UniAD's (LiDAR frame, BGR caffe normalisation, padding, can_bus,
    # lifecycle, head quirks); a converted official checkpoint uses it (docs/OFFICIAL.md)
    conventions: str = "project"
    embed_dims: int = 256  # D
    image_size_hw: tuple[int, int] = (928, 1600)  # model input (H, W)
    # official conventions only: images are resized to this (H, W), then zero-padded at the
    # bottom and right to image_size_hw (PadMultiViewImage); None: resized to image_size_hw
    image_resize_hw: tuple[int, int] | None = None
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    neck: NeckConfig = field(default_factory=NeckConfig)
    bev: BEVConfig = field(default_factory=BEVConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    map: MapConfig = field(default_factory=MapConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    occ: OccConfig = field(default_factory=OccConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)

    def grid(self) -> BEVGrid:
        return self.bev.grid()

    @property
    def max_agents(self) -> int:
        return self.motion.max_agents or self.track.track_capacity

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> UniADConfig:
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v = d[f.name]
            sub = _SECTION_TYPES.get(f.name)
            if sub is not None:
                names = {sf.name for sf in dataclasses.fields(sub)}
                if f.name == "track":
                    v = {**v, "velocity_update": graph_spec.velocity_update(v)}
                v = sub(**{k: _tuple(x) for k, x in v.items() if k in names})
            kwargs[f.name] = _tuple(v)
        return cls(**kwargs)


_SECTION_TYPES = {
    "backbone": BackboneConfig,
    "neck": NeckConfig,
    "bev": BEVConfig,
    "track": TrackConfig,
    "map": MapConfig,
    "motion": MotionConfig,
    "occ": OccConfig,
    "planner": PlannerConfig,
    "optimizer": OptimizerConfig,
}


def _tuple(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def base() -> UniADConfig:
    """The paper's model (supplementary notation table); shapes match ``uniad_base_e2e.pth``."""
    # 12000 of the 40000 BEV queries per camera: the default rig's cameras see at most 9885
    return UniADConfig(name="base", bev=BEVConfig(sca_max_queries=12000))


#: track slots of ``official()``: the official tracker keeps every track until 5 misses and
#: births without limit (random official-layout weights on a 6-keyframe scene: 289 live tracks at
#: the sixth keyframe; trained weights on nuScenes far fewer); motion / occupancy get as many rows
OFFICIAL_TRACK_CAPACITY = 512
#: Motion / occupancy agent rows of the official config: the official track coder reports at
#: most 300 tracks (``uniad.runtime.tracker.OFFICIAL_MAX_OUTPUT``), and only those are forecast.
OFFICIAL_MAX_AGENTS = 300


def official(resize_hw: tuple[int, int] = NUSCENES_IMAGE_HW) -> UniADConfig:
    """The official ``uniad_base_e2e`` model with the official conventions (``uniad convert``).

    ``resize_hw``: the size images are resized to (default the nuScenes 900 x 1600: no
    resize); the network input ``image_size_hw`` is that size padded to a multiple of 32
    (928 x 1600 by default, 448 x 800 stays).
    """
    cfg = base()
    cfg.name = "official"
    cfg.conventions = "official"
    cfg.image_resize_hw = (int(resize_hw[0]), int(resize_hw[1]))
    cfg.image_size_hw = padded_hw(resize_hw)
    cfg.backbone = BackboneConfig(style="caffe", dcn_stages=(3, 4))
    # the official tracker keeps every track until 5 misses and births without limit: the
    # slots hold OFFICIAL_TRACK_CAPACITY live tracks; beyond that the runtime drops the
    # lowest-scoring births (docs/OFFICIAL.md, "Tracking")
    cfg.track.track_capacity = OFFICIAL_TRACK_CAPACITY
    cfg.motion.max_agents = OFFICIAL_MAX_AGENTS
    # occupancy: the official OccHead's attention-mask threshold (attn_mask_thresh 0.3)
    cfg.occ.mask_threshold = 0.3
    return cfg


def tiny() -> UniADConfig:
    """Comparable to the public UniAD-tiny deployment config (ResNet-50, one level, BEV 50 x 50)."""
    return UniADConfig(
        name="tiny",
        embed_dims=256,
        image_size_hw=(256, 416),
        backbone=BackboneConfig(depth=50, out_stages=(4,)),
        neck=NeckConfig(out_channels=256, num_outs=1),
        bev=BEVConfig(bev_h=50, bev_w=50, encoder_layers=3, sca_max_queries=800),
        track=TrackConfig(num_det_queries=900, track_capacity=128),
        map=MapConfig(),
        motion=MotionConfig(),
        occ=OccConfig(feat_downsample=1, attn_downsample=2),
        planner=PlannerConfig(),
    )


def nano() -> UniADConfig:
    """The small model that trains on two CPU cores on the synthetic world and is shipped."""
    return UniADConfig(
        name="nano",
        embed_dims=64,
        image_size_hw=(128, 224),
        # C3 + C4 into one stride-8 FPN level (28 x 16 per camera): a car 40 m away is a few
        # pixels of a 224 x 128 image, under one stride-16 cell (docs/TRAINING.md, run 11)
        backbone=BackboneConfig(depth=18, base_width=16, out_stages=(2, 3), frozen_stages=0),
        neck=NeckConfig(out_channels=64, num_outs=1),
        bev=BEVConfig(
            bev_h=50,
            bev_w=50,
            encoder_layers=1,
            num_heads=4,
            num_points_in_pillar=4,
            sca_points=4,
            tsa_points=4,
            ffn_dim=128,
            sca_max_queries=800,
        ),
        track=TrackConfig(
            num_det_queries=300,
            track_capacity=48,
            decoder_layers=2,
            num_heads=4,
            ffn_dim=128,
            query_init="bev_heatmap",
            focal_alpha=0.5,
        ),
        map=MapConfig(
            num_thing_queries=64,
            location_layers=2,
            mask_layers=1,
            num_heads=4,
            ffn_dim=128,
            encoder_layers=1,
            stuff_mask_layers=1,
            attn_levels=1,
        ),
        motion=MotionConfig(layers=2, num_heads=4, ffn_dim=128),
        occ=OccConfig(
            feat_downsample=2, attn_downsample=4, num_heads=4, ffn_dim=128, hidden_dim=64
        ),
        planner=PlannerConfig(layers=2, num_heads=4, ffn_dim=128, bev_adapter_dim=32),
    )


CONFIGS = {"base": base, "tiny": tiny, "nano": nano, "official": official}


def get_config(name: str) -> UniADConfig:
    """The named config; raises with the known names otherwise."""
    try:
        return CONFIGS[name]()
    except KeyError:
        raise ValueError(f"unknown config {name!r}; expected one of {', '.join(CONFIGS)}") from None

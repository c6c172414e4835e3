"""The nuScenes-format dataset reader: one keyframe -> images, calibration and every task's targets.

Torch-free (numpy + OpenCV). ``NuScenesDataset`` reads the JSON tables of any nuScenes v1.0
dataroot (the synthetic world of ``world/`` or real nuScenes) itself, without the devkit, and
``load`` returns a ``Sample`` (docs/DESIGN.md, "Dataset sample") whose targets are all in the
**current ego frame** (x forward, y left, z up, metres):

- boxes: centre, size (w, l, h), yaw and velocity (the devkit's ``box_velocity`` rule: centre
  difference of the previous and next annotation over their time difference, NaN -> 0, expressed
  in the ego frame's axes), labels via ``class_from_category`` (annotations of other categories
  are skipped), instance ids ``>= 1``, stable within a dataroot (1 + position in ``instance.json``);
- trajectories: the same instance's annotations in the next 12 / previous 4 keyframes of the
  scene (validity masks where the instance is not annotated or the scene ends);
- occupancy (5, H, W) int32: the footprints of every vehicle and pedestrian annotated at
  t, t+0.5 .. t+2 s (including agents that appear later), each transformed into the current ego
  frame, holding the instance id (0 = free); steps past the scene's end are all 0 and flagged by
  ``occupancy_valid``;
- ego future (6 steps) and the command (rule below);
- map masks and thing instances from ``maps/vector/<location>.json`` (``uniad.map_raster``), or
  for real nuScenes from the map expansion ``maps/expansion/<location>.json``. When a dataroot
  has neither for a scene's location, the map targets are empty and ``Sample.has_map`` is False.

Command rule: the ego's position 3 s (6 keyframes) ahead in the current ego frame gives
``command_from_future(y)``. When the scene ends earlier, that position is extrapolated at
constant velocity (in the current ego frame) from the last two keyframes available up to the
scene's end; a scene of one keyframe gets "straight".

The reference ego pose of a keyframe is that of its ``LIDAR_TOP`` keyframe record when the
dataroot has one, else that of ``CAM_FRONT``. Each camera's ``sensor2ego`` maps into this
reference ego frame (it includes the ego motion between the camera's and the reference
timestamp, zero in the synthetic world), so ``ego2img`` is exact for real nuScenes as well.

Splits come from ``<dataroot>/splits.json`` (``{"train": [scene names], "val": [...]}``, any
split names). Without that file, the official nuScenes split lists are used when the devkit
is installed and their scene names are in the dataroot; ``split="all"`` always works.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uniad.conventions import (
    CAMERAS,
    CLASSES,
    COMMAND_HORIZON_S,
    MAP_CLASSES,
    MOTION_STEPS,
    OCC_STEPS,
    PLAN_STEPS,
    STATIC_CLASSES,
    STEP_S,
    BEVGrid,
    class_from_category,
    command_from_future,
    command_index,
)
from uniad.ego_motion import can_bus_vector, prev2curr
from uniad.geometry import apply, ego2img, invert, quat_to_matrix, transform
from uniad.map_raster import (
    VectorMap,
    draw_polygon,
    load_nuscenes_expansion,
    load_vector_map,
    rasterize,
)

#: Tables this reader needs (``<dataroot>/<version>/<name>.json``).
REQUIRED_TABLES: tuple[str, ...] = (
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "sensor",
    "log",
    "instance",
    "sample_annotation",
    "category",
)
#: Past trajectory length (t-2 s .. t-0.5 s).
PAST_STEPS = 4
#: Ego vehicle size (w, l, h) in metres when the dataroot does not give one: the values the
#: UniAD planning metrics use for the nuScenes car (w 1.85 m, l 4.084 m) and its height.
DEFAULT_EGO_SIZE_WLH: tuple[float, float, float] = (1.85, 4.084, 1.56)
#: Classes whose footprints form the occupancy targets (vehicles and pedestrians).
OCC_CLASSES: tuple[str, ...] = tuple(c for c in CLASSES if c not in STATIC_CLASSES)
#: devkit ``box_velocity`` default: annotations further apart than this give no velocity.
VELOCITY_MAX_TIME_DIFF_S = 1.5
_COMMAND_STEPS = int(round(COMMAND_HORIZON_S / STEP_S))


_OCC_LABELS = np.asarray([CLASSES.index(c) for c in OCC_CLASSES], dtype=np.int64)
#: Samples whose global box arrays are kept (a load reads its own and 4 future samples).
_BOX_CACHE_SAMPLES = 256


def footprints(boxes: np.ndarray) -> np.ndarray:
    """Ground footprints (N, 4, 2) of boxes (N, >= 7) in BOX_FIELDS order.

    Vectorised ``uniad.geometry.box_footprint`` (same corner order: front-left, front-right,
    back-right, back-left).
    """
    b = np.asarray(boxes, dtype=np.float64)
    dx = np.array([1.0, 1.0, -1.0, -1.0])[None] * b[:, 4:5] / 2  # along the heading (l)
    dy = np.array([1.0, -1.0, -1.0, 1.0])[None] * b[:, 3:4] / 2  # across it (w)
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    return np.stack([b[:, 0:1] + c * dx - s * dy, b[:, 1:2] + s * dx + c * dy], axis=-1)


@dataclass
class _GlobalBoxes:
    """The labelled annotations of one sample in the global frame (N rows)."""

    instance_tokens: list[str]
    labels: np.ndarray  # (N,) int64
    ids: np.ndarray  # (N,) int64
    centres: np.ndarray  # (N, 3)
    sizes: np.ndarray  # (N, 3) w, l, h
    rotations: np.ndarray  # (N, 3, 3) box -> global
    velocities: np.ndarray  # (N, 3) global, NaN -> 0


class DatasetError(ValueError):
    """A dataroot is missing, incomplete or inconsistent; the message says what and how to fix."""


@dataclass
class Sample:
    """One keyframe with inputs and targets (docs/DESIGN.md, "Dataset sample"); N boxes.

    Everything spatial is in the current ego frame; BEV arrays are ``[iy, ix]`` on ``grid``.
    """

    scene_name: str
    sample_token: str
    index_in_scene: int
    timestamp_us: int
    images: np.ndarray  # (6, H, W, 3) uint8 RGB, CAMERAS order ((6, 0, 0, 3) if not loaded)
    intrinsics: np.ndarray  # (6, 3, 3) float64, for the returned image size
    sensor2ego: np.ndarray  # (6, 4, 4) float64
    ego2img: np.ndarray  # (6, 4, 4) float64
    ego2global: np.ndarray  # (4, 4) float64
    prev2curr: np.ndarray  # (4, 4) float64, identity on a scene's first keyframe
    can_bus: np.ndarray  # (18,) float32
    command: int  # official index: 0 right, 1 left, 2 straight
    gt_boxes: np.ndarray  # (N, 9) float32, BOX_FIELDS
    gt_labels: np.ndarray  # (N,) int64, index into CLASSES
    gt_instance_ids: np.ndarray  # (N,) int64, >= 1
    gt_future_traj: np.ndarray  # (N, 12, 2) float32
    gt_future_valid: np.ndarray  # (N, 12) bool
    gt_past_traj: np.ndarray  # (N, 4, 2) float32, t-2 s .. t-0.5 s
    gt_past_valid: np.ndarray  # (N, 4) bool
    map_masks: np.ndarray  # (4, H, W) bool, MAP_CLASSES channels
    map_things: list[tuple[int, np.ndarray]]  # (label into MAP_THING_CLASSES, (H, W) bool)
    occupancy: np.ndarray  # (5, H, W) int32 instance ids, 0 = free
    ego_future_traj: np.ndarray  # (6, 2) float32
    ego_future_valid: np.ndarray  # (6,) bool
    ego_size: np.ndarray  # (3,) float32, w, l, h
    # beyond the DESIGN table (additive):
    has_map: bool = False  # False: map_masks / map_things are empty because no map was found
    occupancy_valid: np.ndarray = field(default_factory=lambda: np.ones(OCC_STEPS, dtype=bool))
    gt_instance_tokens: list[str] = field(default_factory=list)  # (N,) nuScenes instance tokens
    image_paths: list[str] = field(default_factory=list)  # (6,) absolute JPEG paths
    location: str = ""
    grid: BEVGrid = field(default_factory=BEVGrid)
    #: (4,) float64 w x y z rotation of ``ego2global`` as ``ego_pose.json`` stores it (its sign
    #: included); None where the sample was not read from a dataroot
    ego_rotation: np.ndarray | None = None

    @property
    def num_boxes(self) -> int:
        return int(self.gt_boxes.shape[0])


def _read_table(path: Path, name: str) -> list[dict[str, Any]]:
    if not path.is_file():
        raise DatasetError(
            f"table {name!r} is missing: expected {path}. A nuScenes-format dataroot needs "
            f"{', '.join(t + '.json' for t in REQUIRED_TABLES)} in its version folder; "
            "regenerate it with `uniad world generate` or point --data at a complete dataroot"
        )
    try:
        with path.open() as f:
            records = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"table {name!r} at {path} is not valid JSON: {e}") from None
    if not isinstance(records, list):
        raise DatasetError(f"table {name!r} at {path} must be a JSON list of records")
    return records


class NuScenesDataset:
    """Reader of a nuScenes-format dataroot (see the module docstring).

    ``split`` selects ``scene_names()``; ``load`` works for any sample token of the dataroot.
    """

    def __init__(
        self, dataroot: str | Path, version: str | None = None, split: str = "all"
    ) -> None:
        self.dataroot = Path(dataroot).expanduser().resolve()
        if not self.dataroot.is_dir():
            raise DatasetError(
                f"dataroot {self.dataroot} does not exist or is not a directory; create one with "
                "`uniad world generate --out DIR` or pass the folder that holds v1.0-*/"
            )
        self.version = version or self._find_version()
        self.table_root = self.dataroot / self.version
        if not self.table_root.is_dir():
            raise DatasetError(
                f"version folder {self.table_root} does not exist; "
                f"available: {self._versions() or 'none'}"
            )
        t = {n: _read_table(self.table_root / f"{n}.json", n) for n in REQUIRED_TABLES}
        self._by_token = {n: {r["token"]: r for r in recs} for n, recs in t.items()}
        self._build_index(t)
        self._splits = self._load_splits()
        if split not in self._splits:
            raise DatasetError(
                f"unknown split {split!r} for {self.dataroot}; available: "
                f"{', '.join(sorted(self._splits))}"
                + (
                    ""
                    if (self.dataroot / "splits.json").is_file()
                    else f" (no {self.dataroot / 'splits.json'}; write "
                    '{"train": [scene names], "val": [...]} there or use split="all")'
                )
            )
        self.split = split
        self._maps: dict[str, VectorMap | None] = {}
        self._pose_cache: dict[str, np.ndarray] = {}
        self._gb_cache: OrderedDict[str, _GlobalBoxes] = OrderedDict()

    # --- construction ------------------------------------------------------------------------
    def _versions(self) -> list[str]:
        return sorted(p.name for p in self.dataroot.glob("v1.0-*") if p.is_dir())

    def _find_version(self) -> str:
        versions = self._versions()
        if not versions:
            raise DatasetError(
                f"no v1.0-* table folder in {self.dataroot}; is this a nuScenes-format dataroot? "
                "(generate one with `uniad world generate --out DIR`)"
            )
        if len(versions) > 1:
            raise DatasetError(
                f"{self.dataroot} holds several versions ({', '.join(versions)}); pass version="
            )
        return versions[0]

    def _get(self, table: str, token: str) -> dict[str, Any]:
        try:
            return self._by_token[table][token]
        except KeyError:
            raise DatasetError(
                f"{self.table_root / (table + '.json')} has no record with token {token!r} "
                "(the dataroot's tables are inconsistent)"
            ) from None

    def _build_index(self, t: dict[str, list[dict[str, Any]]]) -> None:
        channel_of_cs = {
            cs["token"]: self._get("sensor", cs["sensor_token"])["channel"]
            for cs in t["calibrated_sensor"]
        }
        # keyframe sample_data per sample and channel (the devkit's sample["data"])
        self._sd: dict[str, dict[str, dict[str, Any]]] = {}
        for sd in t["sample_data"]:
            if not sd.get("is_key_frame", False):
                continue
            ch = channel_of_cs.get(sd["calibrated_sensor_token"])
            if ch is None:
                raise DatasetError(
                    f"sample_data {sd['token']} names calibrated_sensor "
                    f"{sd['calibrated_sensor_token']} that is not in calibrated_sensor.json"
                )
            self._sd.setdefault(sd["sample_token"], {})[ch] = sd
        self._anns: dict[str, list[dict[str, Any]]] = {}
        self._ann_at: dict[tuple[str, str], dict[str, Any]] = {}
        for a in t["sample_annotation"]:
            self._anns.setdefault(a["sample_token"], []).append(a)
            self._ann_at[(a["instance_token"], a["sample_token"])] = a
        self._instance_id = {r["token"]: i + 1 for i, r in enumerate(t["instance"])}
        self._instance_label: dict[str, int | None] = {}
        for r in t["instance"]:
            cls = class_from_category(self._get("category", r["category_token"])["name"])
            self._instance_label[r["token"]] = None if cls is None else CLASSES.index(cls)
        # scenes: keyframes in time order by walking sample.next
        self._scene_samples: dict[str, list[str]] = {}
        self._scene_of: dict[str, tuple[str, int]] = {}
        self._scene_record: dict[str, dict[str, Any]] = {}
        for sc in t["scene"]:
            tokens: list[str] = []
            tok = sc["first_sample_token"]
            while tok:
                if len(tokens) > len(t["sample"]):
                    raise DatasetError(f"scene {sc['name']}: the sample.next chain has a cycle")
                tokens.append(tok)
                tok = self._get("sample", tok)["next"]
            self._scene_samples[sc["name"]] = tokens
            self._scene_record[sc["name"]] = sc
            for i, s in enumerate(tokens):
                self._scene_of[s] = (sc["name"], i)
        self._all_scenes = [sc["name"] for sc in t["scene"]]

    def _load_splits(self) -> dict[str, list[str]]:
        splits: dict[str, list[str]] = {"all": list(self._all_scenes)}
        path = self.dataroot / "splits.json"
        if path.is_file():
            try:
                d = json.loads(path.read_text())
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path} is not valid JSON: {e}") from None
            if not isinstance(d, dict):
                raise DatasetError(f"{path} must map split names to lists of scene names")
            for name, scenes in d.items():
                if not isinstance(scenes, list):
                    continue  # allow metadata keys beside the split lists
                unknown = [s for s in scenes if s not in self._scene_samples]
                if unknown:
                    raise DatasetError(
                        f"{path}: split {name!r} names scenes that are not in scene.json: "
                        f"{', '.join(map(str, unknown[:5]))}"
                    )
                splits[name] = [str(s) for s in scenes]
            return splits
        try:  # real nuScenes: the official split lists, where the devkit is installed
            from nuscenes.utils.splits import create_splits_scenes
        except ImportError:
            return splits
        present = set(self._all_scenes)
        for name, scenes in create_splits_scenes().items():
            if scenes and all(s in present for s in scenes):
                splits[name] = list(scenes)
        return splits

    # --- queries -----------------------------------------------------------------------------
    def split_names(self) -> list[str]:
        """The split names this dataroot knows (always includes "all")."""
        return sorted(self._splits)

    def scene_names(self, split: str | None = None) -> list[str]:
        """Scene names of ``split`` (default: the dataset's own split), in scene.json order."""
        name = self.split if split is None else split
        if name not in self._splits:
            raise DatasetError(
                f"unknown split {name!r}; available: {', '.join(self.split_names())}"
            )
        return list(self._splits[name])

    def scene_samples(self, name: str) -> list[str]:
        """Sample tokens of scene ``name`` in time order."""
        try:
            return list(self._scene_samples[name])
        except KeyError:
            raise DatasetError(
                f"unknown scene {name!r}; the dataroot has {len(self._all_scenes)} scenes, "
                f"e.g. {', '.join(self._all_scenes[:5])}"
            ) from None

    def scene_of(self, sample_token: str) -> tuple[str, int]:
        """(scene name, index in scene) of a sample token."""
        try:
            return self._scene_of[sample_token]
        except KeyError:
            raise DatasetError(
                f"unknown sample token {sample_token!r} in {self.table_root}"
            ) from None

    def location(self, scene_name: str) -> str:
        """The map location (log.location) of a scene."""
        sc = self._scene_record.get(scene_name)
        if sc is None:
            raise DatasetError(f"unknown scene {scene_name!r} in {self.table_root}")
        return str(self._get("log", sc["log_token"]).get("location", ""))

    def vector_map(self, location: str) -> VectorMap | None:
        """The vector map of a location (cached), or None when the dataroot has none.

        ``maps/vector/<location>.json`` first, else the nuScenes map expansion
        ``maps/expansion/<location>.json`` (converted by ``uniad.map_raster``).
        """
        if location not in self._maps:
            path = self.dataroot / "maps" / "vector" / f"{location}.json"
            expansion = self.dataroot / "maps" / "expansion" / f"{location}.json"
            if path.is_file():
                self._maps[location] = load_vector_map(path)
            elif expansion.is_file():
                self._maps[location] = load_nuscenes_expansion(expansion, location)
            else:
                self._maps[location] = None
        return self._maps[location]

    @cached_property
    def ego_size(self) -> np.ndarray:
        """(3,) ego w, l, h: ``ego_size_wlh`` of ``<dataroot>/world_info.json`` when present
        (the synthetic world), else ``DEFAULT_EGO_SIZE_WLH`` (nuScenes has no such record)."""
        path = self.dataroot / "world_info.json"
        if path.is_file():
            try:
                size = json.loads(path.read_text()).get("ego_size_wlh")
            except json.JSONDecodeError as e:
                raise DatasetError(f"{path} is not valid JSON: {e}") from None
            if size is not None:
                if len(size) != 3 or min(size) <= 0:
                    raise DatasetError(
                        f"{path}: ego_size_wlh must be 3 positive numbers, got {size}"
                    )
                return np.asarray(size, dtype=np.float32)
        return np.asarray(DEFAULT_EGO_SIZE_WLH, dtype=np.float32)

    def keyframe_data(self, sample_token: str, channel: str) -> dict[str, Any]:
        """The keyframe sample_data record of a camera (or other sensor) channel of a sample."""
        self.scene_of(sample_token)
        data = self._sd.get(sample_token, {})
        if channel not in data:
            known = ", ".join(sorted(data)) or "none"
            hint = f"; cameras are {', '.join(CAMERAS)}" if channel not in CAMERAS else ""
            raise DatasetError(
                f"unknown camera channel {channel!r} for sample {sample_token}: its keyframe "
                f"channels are {known}{hint}"
            )
        return data[channel]

    def ego_pose(self, sample_token: str) -> np.ndarray:
        """(4, 4) reference ego-to-global pose of a keyframe (LIDAR_TOP, else CAM_FRONT)."""
        if sample_token not in self._pose_cache:
            self._pose_cache[sample_token] = self._pose_of(self._reference_data(sample_token))
        return self._pose_cache[sample_token].copy()

    def ego_rotation(self, sample_token: str) -> np.ndarray:
        """(4,) w x y z quaternion of the reference ego pose of a keyframe, as ``ego_pose.json``
        stores it (q and -q are the same rotation, but the official ``can_bus`` carries the
        stored values, so a frame built from a sample sends these)."""
        ep = self._get("ego_pose", self._reference_data(sample_token)["ego_pose_token"])
        return np.asarray(ep["rotation"], dtype=np.float64)

    def _reference_data(self, sample_token: str) -> dict[str, Any]:
        """The keyframe sample_data a keyframe's reference pose comes from: LIDAR_TOP, else
        CAM_FRONT, else the first camera that has one."""
        data = self._sd.get(sample_token, {})
        for ch in ("LIDAR_TOP", "CAM_FRONT", *CAMERAS):
            if ch in data:
                return data[ch]
        self.scene_of(sample_token)
        raise DatasetError(f"sample {sample_token} has no keyframe sample_data to take a pose from")

    def _pose_of(self, sd: dict[str, Any]) -> np.ndarray:
        ep = self._get("ego_pose", sd["ego_pose_token"])
        return transform(ep["translation"], ep["rotation"])

    def timestamp_us(self, sample_token: str) -> int:
        return int(self._get("sample", sample_token)["timestamp"])

    # --- targets -----------------------------------------------------------------------------
    def box_velocity(self, a: dict[str, Any]) -> np.ndarray:
        """Global (3,) velocity of an annotation by the devkit's rule (NaN when undefined)."""
        prev, nxt = a.get("prev", ""), a.get("next", "")
        if not prev and not nxt:
            return np.full(3, np.nan)
        first = self._get("sample_annotation", prev) if prev else a
        last = self._get("sample_annotation", nxt) if nxt else a
        dt = 1e-6 * (
            self.timestamp_us(last["sample_token"]) - self.timestamp_us(first["sample_token"])
        )
        max_dt = VELOCITY_MAX_TIME_DIFF_S * (2 if prev and nxt else 1)
        if dt <= 0 or dt > max_dt:
            return np.full(3, np.nan)
        return (np.asarray(last["translation"]) - np.asarray(first["translation"])) / dt

    def _global_boxes(self, sample_token: str) -> _GlobalBoxes:
        """The labelled annotations of a sample as global-frame arrays (LRU-cached)."""
        gb = self._gb_cache.get(sample_token)
        if gb is not None:
            self._gb_cache.move_to_end(sample_token)
            return gb
        anns, labels = [], []
        for a in self._anns.get(sample_token, []):
            lab = self._instance_label.get(a["instance_token"])
            if lab is not None:
                anns.append(a)
                labels.append(lab)
        n = len(anns)
        gb = _GlobalBoxes(
            instance_tokens=[a["instance_token"] for a in anns],
            labels=np.asarray(labels, dtype=np.int64),
            ids=np.asarray([self._instance_id[a["instance_token"]] for a in anns], dtype=np.int64),
            centres=np.asarray([a["translation"] for a in anns], dtype=np.float64).reshape(n, 3),
            sizes=np.asarray([a["size"] for a in anns], dtype=np.float64).reshape(n, 3),
            rotations=np.asarray([quat_to_matrix(a["rotation"]) for a in anns]).reshape(n, 3, 3),
            velocities=np.nan_to_num(
                np.asarray([self.box_velocity(a) for a in anns]).reshape(n, 3), nan=0.0
            ),
        )
        self._gb_cache[sample_token] = gb
        if len(self._gb_cache) > _BOX_CACHE_SAMPLES:
            self._gb_cache.popitem(last=False)
        return gb

    @staticmethod
    def _boxes_in(gb: _GlobalBoxes, g2e: np.ndarray) -> np.ndarray:
        """(N, 9) float64 boxes (BOX_FIELDS) of ``gb`` in the ego frame of ``g2e`` (global -> ego)."""
        r = g2e[:3, :3]
        out = np.zeros((len(gb.labels), 9))
        out[:, :3] = gb.centres @ r.T + g2e[:3, 3]
        out[:, 3:6] = gb.sizes
        m = np.einsum("ij,njk->nik", r, gb.rotations)  # box -> ego rotation, (N, 3, 3)
        out[:, 6] = np.arctan2(m[:, 1, 0], m[:, 0, 0])
        out[:, 7:9] = (gb.velocities @ r.T)[:, :2]
        return out

    def _occupancy(
        self, tokens: list[str], i: int, g2e: np.ndarray, grid: BEVGrid
    ) -> tuple[np.ndarray, np.ndarray]:
        occ = np.zeros((OCC_STEPS, *grid.shape), dtype=np.int32)
        valid = np.zeros(OCC_STEPS, dtype=bool)
        for k in range(OCC_STEPS):
            if i + k >= len(tokens):
                break
            valid[k] = True
            gb = self._global_boxes(tokens[i + k])
            keep = np.isin(gb.labels, _OCC_LABELS)
            boxes = self._boxes_in(gb, g2e)[keep]
            for poly, iid in zip(footprints(boxes), gb.ids[keep], strict=True):
                draw_polygon(occ[k], poly, grid, int(iid))
        return occ, valid

    def _ego_future(
        self, tokens: list[str], i: int, g2e: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, int]:
        n = len(tokens)
        traj = np.zeros((PLAN_STEPS, 2), dtype=np.float32)
        valid = np.zeros(PLAN_STEPS, dtype=bool)
        for k in range(1, PLAN_STEPS + 1):
            if i + k < n:
                traj[k - 1] = apply(g2e, self.ego_pose(tokens[i + k])[:3, 3][None])[0, :2]
                valid[k - 1] = True
        target = i + _COMMAND_STEPS
        last = min(target, n - 1)

        def xy(j: int) -> np.ndarray:
            return apply(g2e, self.ego_pose(tokens[j])[:3, 3][None])[0, :2]

        if last == target:
            lateral = float(xy(target)[1])
        elif last >= 1:  # the scene ends early: constant velocity from the last two keyframes
            p1, p0 = xy(last), xy(last - 1)
            lateral = float((p1 + (p1 - p0) * (target - last))[1])
        else:
            lateral = 0.0
        return traj, valid, command_index(command_from_future(lateral))

    # --- the sample --------------------------------------------------------------------------
    def load(
        self,
        sample_token: str,
        image_size_wh: tuple[int, int] | None = None,
        grid: BEVGrid | None = None,
        with_images: bool = True,
        with_rasters: bool = True,
    ) -> Sample:
        """The ``Sample`` of a keyframe (see the module docstring for every target's rule).

        ``image_size_wh`` resizes the images (intrinsics scaled to match); ``grid`` is the BEV
        raster grid of map masks and occupancy (default: the ``base`` 200 x 200 grid);
        ``with_images=False`` skips reading the images (``images`` is then (6, 0, 0, 3);
        calibration is still for ``image_size_wh`` or the recorded image size);
        ``with_rasters=False`` skips map and occupancy rasterisation (``map_masks`` (4, 0, 0),
        ``occupancy`` (5, 0, 0), ``map_things`` empty).
        """
        grid = grid or BEVGrid()
        scene, i = self.scene_of(sample_token)
        tokens = self._scene_samples[scene]
        e2g = self.ego_pose(sample_token)
        g2e = invert(e2g)
        ts = self.timestamp_us(sample_token)
        if i > 0:
            prev_tok = tokens[i - 1]
            prev_e2g = self.ego_pose(prev_tok)
            p2c = prev2curr(prev_e2g, e2g)
            can = can_bus_vector(prev_e2g, e2g, 1e-6 * (ts - self.timestamp_us(prev_tok)))
        else:
            p2c = np.eye(4)
            can = can_bus_vector(None, e2g, 0.0)

        images, ks, s2es, paths = [], [], [], []
        for ch in CAMERAS:
            sd = self.keyframe_data(sample_token, ch)
            cs = self._get("calibrated_sensor", sd["calibrated_sensor_token"])
            path = self.dataroot / sd["filename"]
            if with_images and not path.is_file():
                raise DatasetError(
                    f"image file {path} of {ch} (sample {sample_token}, scene {scene}) is missing; "
                    "the dataroot is incomplete: regenerate it or restore samples/"
                )
            paths.append(str(path))
            native = (int(sd.get("width", 0)), int(sd.get("height", 0)))
            if with_images:
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is None:
                    raise DatasetError(f"image file {path} of {ch} could not be decoded")
                native = (img.shape[1], img.shape[0])
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                if image_size_wh is not None and tuple(image_size_wh) != native:
                    img = cv2.resize(img, tuple(image_size_wh), interpolation=cv2.INTER_AREA)
                images.append(img)
            if cs.get("camera_intrinsic") is None or len(cs["camera_intrinsic"]) != 3:
                raise DatasetError(
                    f"calibrated_sensor {cs['token']} of {ch} has no camera_intrinsic"
                )
            kmat = np.asarray(cs["camera_intrinsic"], dtype=np.float64).copy()
            if image_size_wh is not None:
                if min(native) <= 0:
                    raise DatasetError(
                        f"sample_data {sd['token']} of {ch} has no width/height to scale from"
                    )
                kmat[0] *= image_size_wh[0] / native[0]
                kmat[1] *= image_size_wh[1] / native[1]
            # camera -> its own ego pose -> global -> the reference ego frame
            s2e = g2e @ self._pose_of(sd) @ transform(cs["translation"], cs["rotation"])
            ks.append(kmat)
            s2es.append(s2e)
        imgs = np.stack(images) if with_images else np.zeros((6, 0, 0, 3), dtype=np.uint8)

        gb = self._global_boxes(sample_token)
        n = len(gb.labels)
        boxes = self._boxes_in(gb, g2e).astype(np.float32)
        fut = np.zeros((n, MOTION_STEPS, 2), dtype=np.float32)
        fut_valid = np.zeros((n, MOTION_STEPS), dtype=bool)
        past = np.zeros((n, PAST_STEPS, 2), dtype=np.float32)
        past_valid = np.zeros((n, PAST_STEPS), dtype=bool)
        for r, inst in enumerate(gb.instance_tokens):
            for k in range(1, MOTION_STEPS + 1):
                later = self._ann_at.get((inst, tokens[i + k])) if i + k < len(tokens) else None
                if later is not None:
                    fut[r, k - 1] = apply(g2e, np.asarray(later["translation"])[None])[0, :2]
                    fut_valid[r, k - 1] = True
            for k in range(PAST_STEPS):
                j = i - PAST_STEPS + k
                earlier = self._ann_at.get((inst, tokens[j])) if j >= 0 else None
                if earlier is not None:
                    past[r, k] = apply(g2e, np.asarray(earlier["translation"])[None])[0, :2]
                    past_valid[r, k] = True

        location = self.location(scene)
        vmap = self.vector_map(location)
        if vmap is not None and with_rasters:
            map_masks, things = rasterize(vmap, e2g, grid)
        else:
            shape = grid.shape if with_rasters else (0, 0)
            map_masks, things = np.zeros((len(MAP_CLASSES), *shape), dtype=bool), []
        if with_rasters:
            occ, occ_valid = self._occupancy(tokens, i, g2e, grid)
        else:
            occ = np.zeros((OCC_STEPS, 0, 0), dtype=np.int32)
            occ_valid = np.asarray([i + k < len(tokens) for k in range(OCC_STEPS)])
        ego_traj, ego_valid, command = self._ego_future(tokens, i, g2e)
        ks_arr, s2e_arr = np.stack(ks), np.stack(s2es)
        return Sample(
            scene_name=scene,
            sample_token=sample_token,
            index_in_scene=i,
            timestamp_us=ts,
            images=imgs,
            intrinsics=ks_arr,
            sensor2ego=s2e_arr,
            ego2img=np.stack([ego2img(k, s) for k, s in zip(ks_arr, s2e_arr, strict=True)]),
            ego2global=e2g,
            ego_rotation=self.ego_rotation(sample_token),
            prev2curr=p2c,
            can_bus=can,
            command=command,
            gt_boxes=boxes.reshape(n, 9),
            gt_labels=gb.labels.copy(),
            gt_instance_ids=gb.ids.copy(),
            gt_future_traj=fut,
            gt_future_valid=fut_valid,
            gt_past_traj=past,
            gt_past_valid=past_valid,
            map_masks=map_masks,
            map_things=things,
            occupancy=occ,
            ego_future_traj=ego_traj,
            ego_future_valid=ego_valid,
            ego_size=self.ego_size.copy(),
            has_map=vmap is not None,
            occupancy_valid=occ_valid,
            gt_instance_tokens=list(gb.instance_tokens),
            image_paths=paths,
            location=location,
            grid=grid,
        )

    def load_annotations(self, sample_token: str) -> Sample:
        """A ``Sample`` without images and rasters (boxes, trajectories, ego motion): fast."""
        return self.load(sample_token, with_images=False, with_rasters=False)

    def map_for(self, sample_token: str, grid: BEVGrid) -> tuple[np.ndarray, list, bool]:
        """(masks (4, H, W) bool, things, has_map) of a keyframe on another grid."""
        scene, _ = self.scene_of(sample_token)
        vmap = self.vector_map(self.location(scene))
        if vmap is None:
            return np.zeros((len(MAP_CLASSES), *grid.shape), dtype=bool), [], False
        masks, things = rasterize(vmap, self.ego_pose(sample_token), grid)
        return masks, things, True

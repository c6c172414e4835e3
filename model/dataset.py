"""The PyTorch clip dataset for training: short runs of consecutive keyframes of one scene.

``ClipDataset`` sits on the torch-free ``uniad.dataset.NuScenesDataset``: item ``i`` is a list of
``clip_len`` consecutive keyframes of one scene (clips start every ``stride`` keyframes; scenes
shorter than ``clip_len`` give no clip), each frame a dict of tensors at the config's sizes:

============================  ==========================  =====================================
key                           shape / dtype               meaning
============================  ==========================  =====================================
``images``                    (6, 3, Hi, Wi) float32      RGB, ``(x - IMAGE_MEAN_RGB) / STD``
``ego2img``                   (6, 4, 4) float32           ego -> pixels of the Hi x Wi input
``prev2curr``                 (4, 4) float32              previous keyframe's ego -> this one
``can_bus``                   (18,) float32               ``uniad.ego_motion.can_bus_vector``
``command``                   () int64                    0 right, 1 left, 2 straight
``gt_boxes``                  (N, 9) float32              ``BOX_FIELDS``, current ego frame
``gt_labels``                 (N,) int64                  index into ``CLASSES``
``gt_instance_ids``           (N,) int64                  >= 1, stable within the dataroot
``gt_future_traj``            (N, 12, 2) float32          agent centres t+0.5 .. t+6 s
``gt_future_valid``           (N, 12) bool
``gt_past_traj``              (N, 4, 2) float32           t-2 s .. t-0.5 s
``gt_past_valid``             (N, 4) bool
``map_masks``                 (4, H, W) bool              ``MAP_CLASSES`` on ``cfg.grid()``
``map_thing_labels``          (Nm,) int64                 index into ``MAP_THING_CLASSES``
``map_thing_masks``           (Nm, Hm, Wm) bool           on ``cfg.grid()`` / ``mask_downsample``
``has_map``                   bool                        False: the map targets are empty
``occupancy``                 (5, H, W) int64             instance ids at t .. t+2 s, 0 free
``occupancy_valid``           (5,) bool                   False past the scene's end
``ego_future_traj``           (6, 2) float32
``ego_future_valid``          (6,) bool
``ego_size``                  (3,) float32                w, l, h
``ego2global``                (4, 4) float64
``timestamp_us``              int
``scene_name``                str
``sample_token``              str
``index_in_scene``            int
``first_in_clip``             bool                        the clip's first frame
``scene_start``               bool                        the scene's first keyframe
============================  ==========================  =====================================

On-disk cache (``cache_dir``): the first time a frame is loaded, its decoded, resized images
(uint8) and all rasterised targets are written to ``cache_dir/<key>/<sample_token>.npz``
(uncompressed, written atomically), where ``<key>`` hashes the dataroot, the image size, both
grids and ``CACHE_VERSION``; later epochs read that file instead of decoding six JPEGs and
rasterising map and occupancy. A changed dataroot path or config size gets a new key, so a
stale cache is never read; delete the folder to reclaim space. ``precache()`` fills it up front
with a progress bar.

Use with ``torch.utils.data.DataLoader(ds, batch_size=None, sampler=clip_indices(...))`` (one clip
per step), or ``batch_size=B, collate_fn=collate_clips`` for a list of B clips.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from uniad.conventions import BEVGrid, normalize_image
from uniad.dataset import DatasetError, NuScenesDataset
from uniad.model.config import UniADConfig

#: Bump when the cached arrays change meaning; old cache folders are then ignored.
CACHE_VERSION = 1

Frame = dict[str, Any]


def normalize_images(images: np.ndarray) -> torch.Tensor:
    """(6, H, W, 3) uint8 RGB -> (6, 3, H, W) float32 normalised with IMAGE_MEAN_RGB / STD, by
    the runtime's own ``uniad.runtime.preprocess.normalize_image`` (one normalisation for training
    and serving)."""
    n, h, w, _ = images.shape
    out = np.empty((n, 3, h, w), np.float32)
    for i in range(n):
        normalize_image(images[i], out=out[i])
    return torch.from_numpy(out)


def clip_indices(num_clips: int, epoch: int, seed: int) -> list[int]:
    """A permutation of ``range(num_clips)`` that depends only on ``(seed, epoch)``.

    Resumable training replays the same order: an interrupted epoch resumes at position k of
    ``clip_indices(n, epoch, seed)``.
    """
    if num_clips < 0 or epoch < 0 or seed < 0:
        raise ValueError(
            f"num_clips, epoch and seed must be >= 0, got {num_clips}, {epoch}, {seed}"
        )
    rng = np.random.default_rng(np.random.SeedSequence([seed, epoch]))
    return rng.permutation(num_clips).tolist()


def stream_indices(
    clip_starts: list[tuple[str, int]], clip_len: int, epoch: int, seed: int
) -> tuple[list[int], list[bool]]:
    """Clip order for streaming training: scenes in an order that depends only on ``(seed,
    epoch)``, each scene as back-to-back clips (from a random first keyframe in ``[0,
    clip_len)``, then every ``clip_len``-th), so that each clip continues the previous one.

    ``clip_starts`` is ``ClipDataset.clip_starts``. Returns the clip indices and, per index,
    whether that clip continues the previous one (False at every scene's first clip).
    """
    if clip_len < 1 or epoch < 0 or seed < 0:
        raise ValueError(
            f"clip_len >= 1, epoch and seed >= 0 needed, got {clip_len}, {epoch}, {seed}"
        )
    rng = np.random.default_rng(np.random.SeedSequence([seed, epoch, 1]))
    by_scene: dict[str, dict[int, int]] = {}
    for i, (scene, start) in enumerate(clip_starts):
        by_scene.setdefault(scene, {})[start] = i
    order: list[int] = []
    continues: list[bool] = []
    for k in rng.permutation(len(by_scene)).tolist():
        starts = list(by_scene.values())[k]
        start = int(rng.integers(0, clip_len))
        if start not in starts:  # a scene of fewer than clip_len + start keyframes
            start = 0
        first = True
        while start in starts:
            order.append(starts[start])
            continues.append(not first)
            first = False
            start += clip_len
    return order, continues


def _file_stem(token: str) -> str:
    """A file-name-safe stem for a sample token (the token itself when it is already safe)."""
    if token and all(c.isalnum() or c in "-_." for c in token) and not token.startswith("."):
        return token
    return hashlib.sha1(token.encode()).hexdigest()


def collate_clips(batch: list[list[Frame]]) -> list[list[Frame]]:
    """``collate_fn`` for a DataLoader with ``batch_size=B``: the B clips as a list (N varies)."""
    return list(batch)


class ClipDataset(Dataset):
    """Clips of ``clip_len`` consecutive keyframes of the scenes of ``split`` (module docstring).

    ``dataset`` is a ``NuScenesDataset``; ``cfg`` gives the input image size
    (``cfg.image_size_hw``), the BEV grid (``cfg.grid()``) and the map mask size
    (``cfg.map.mask_downsample``).
    """

    def __init__(
        self,
        dataset: NuScenesDataset,
        cfg: UniADConfig,
        split: str,
        clip_len: int = 3,
        stride: int = 1,
        cache_dir: str | Path | None = None,
    ) -> None:
        if clip_len < 1 or stride < 1:
            raise ValueError(f"clip_len and stride must be >= 1, got {clip_len}, {stride}")
        self.dataset = dataset
        self.cfg = cfg
        self.split = split
        self.clip_len = clip_len
        self.stride = stride
        h, w = cfg.image_size_hw
        self.image_size_wh = (int(w), int(h))
        self.grid: BEVGrid = cfg.grid()
        self.map_grid: BEVGrid = self.grid.downsample(int(cfg.map.mask_downsample))
        self.clips: list[list[str]] = []
        self.clip_starts: list[tuple[str, int]] = []  # (scene, first keyframe index) per clip
        for scene in dataset.scene_names(split):
            tokens = dataset.scene_samples(scene)
            for start in range(0, len(tokens) - clip_len + 1, stride):
                self.clips.append(tokens[start : start + clip_len])
                self.clip_starts.append((scene, start))
        if not self.clips:
            raise DatasetError(
                f"split {split!r} of {dataset.dataroot} has no scene with >= {clip_len} keyframes; "
                "use a shorter clip_len or another split"
            )
        self.cache_dir: Path | None = None
        if cache_dir is not None:
            key = json.dumps(
                {
                    "v": CACHE_VERSION,
                    "root": str(dataset.dataroot),
                    "version": dataset.version,
                    "image_wh": self.image_size_wh,
                    "grid": self.grid.to_dict(),
                    "map_grid": self.map_grid.to_dict(),
                },
                sort_keys=True,
            )
            self.cache_dir = Path(cache_dir) / hashlib.sha1(key.encode()).hexdigest()[:16]
            self.cache_dir.mkdir(parents=True, exist_ok=True)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, index: int) -> list[Frame]:
        if not 0 <= index < len(self.clips):
            raise IndexError(f"clip index {index} out of range for {len(self.clips)} clips")
        frames = []
        for j, token in enumerate(self.clips[index]):
            f = self._to_tensors(self._arrays(token))
            f["first_in_clip"] = j == 0
            frames.append(f)
        return frames

    # --- numpy arrays of one frame (cached) -------------------------------------------------
    def _compute(self, token: str) -> dict[str, Any]:
        s = self.dataset.load(token, image_size_wh=self.image_size_wh, grid=self.grid)
        if self.map_grid == self.grid:
            things = s.map_things
        else:
            _, things, _ = self.dataset.map_for(token, self.map_grid)
        hm, wm = self.map_grid.shape
        return {
            "images_u8": s.images,
            "ego2img": s.ego2img,
            "prev2curr": s.prev2curr,
            "can_bus": s.can_bus,
            "command": np.int64(s.command),
            "gt_boxes": s.gt_boxes,
            "gt_labels": s.gt_labels,
            "gt_instance_ids": s.gt_instance_ids,
            "gt_future_traj": s.gt_future_traj,
            "gt_future_valid": s.gt_future_valid,
            "gt_past_traj": s.gt_past_traj,
            "gt_past_valid": s.gt_past_valid,
            "map_masks": s.map_masks,
            "map_thing_labels": np.asarray([lab for lab, _ in things], dtype=np.int64),
            "map_thing_masks": (
                np.stack([m for _, m in things]) if things else np.zeros((0, hm, wm), dtype=bool)
            ),
            "has_map": np.bool_(s.has_map),
            "occupancy": s.occupancy,
            "occupancy_valid": s.occupancy_valid,
            "ego_future_traj": s.ego_future_traj,
            "ego_future_valid": s.ego_future_valid,
            "ego_size": s.ego_size,
            "ego2global": s.ego2global,
            "timestamp_us": np.int64(s.timestamp_us),
            "index_in_scene": np.int64(s.index_in_scene),
            "scene_name": np.str_(s.scene_name),
            "sample_token": np.str_(s.sample_token),
        }

    def _arrays(self, token: str) -> dict[str, Any]:
        if self.cache_dir is None:
            return self._compute(token)
        path = self.cache_dir / f"{_file_stem(token)}.npz"
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    return {k: z[k] for k in z.files}
            except (OSError, ValueError, EOFError):
                path.unlink(missing_ok=True)  # a torn or foreign file: recompute it
        arrays = self._compute(token)
        fd, tmp = tempfile.mkstemp(dir=self.cache_dir, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return arrays

    def precache(self, show_progress: bool = True) -> int:
        """Compute and store every frame of every clip in the cache; returns the frame count."""
        if self.cache_dir is None:
            raise ValueError("precache() needs ClipDataset(..., cache_dir=DIR)")
        from tqdm import tqdm

        tokens = sorted({t for clip in self.clips for t in clip})
        for t in tqdm(tokens, desc="caching frames", unit="frame", disable=not show_progress):
            self._arrays(t)
        return len(tokens)

    def _to_tensors(self, a: dict[str, Any]) -> Frame:
        def f32(k: str) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a[k], dtype=np.float32))

        def i64(k: str) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a[k], dtype=np.int64))

        def bool_(k: str) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a[k], dtype=bool))

        return {
            "images": normalize_images(a["images_u8"]),
            "ego2img": f32("ego2img"),
            "prev2curr": f32("prev2curr"),
            "can_bus": f32("can_bus"),
            "command": torch.tensor(int(a["command"]), dtype=torch.int64),
            "gt_boxes": f32("gt_boxes").reshape(-1, 9),
            "gt_labels": i64("gt_labels"),
            "gt_instance_ids": i64("gt_instance_ids"),
            "gt_future_traj": f32("gt_future_traj"),
            "gt_future_valid": bool_("gt_future_valid"),
            "gt_past_traj": f32("gt_past_traj"),
            "gt_past_valid": bool_("gt_past_valid"),
            "map_masks": bool_("map_masks"),
            "map_thing_labels": i64("map_thing_labels"),
            "map_thing_masks": bool_("map_thing_masks"),
            "has_map": bool(a["has_map"]),
            "occupancy": i64("occupancy"),
            "occupancy_valid": bool_("occupancy_valid"),
            "ego_future_traj": f32("ego_future_traj"),
            "ego_future_valid": bool_("ego_future_valid"),
            "ego_size": f32("ego_size"),
            "ego2global": torch.from_numpy(np.asarray(a["ego2global"], dtype=np.float64)),
            "timestamp_us": int(a["timestamp_us"]),
            "scene_name": str(a["scene_name"]),
            "sample_token": str(a["sample_token"]),
            "index_in_scene": int(a["index_in_scene"]),
            "scene_start": int(a["index_in_scene"]) == 0,
        }

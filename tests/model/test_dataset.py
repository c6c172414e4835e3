"""model.dataset: clips of tensors at the config's sizes, the on-disk cache, the clip order."""

import dataclasses
import shutil

import numpy as np
import pytest
import torch

from uniad.conventions import IMAGE_MEAN_RGB, IMAGE_STD_RGB, MAP_CLASSES
from uniad.dataset import DatasetError, NuScenesDataset
from uniad.model.config import nano
from uniad.model.dataset import ClipDataset, clip_indices, collate_clips, stream_indices

EXPECTED = {  # key: (dtype, shape with None for the box / map-instance count)
    "images": (torch.float32, (6, 3, 128, 224)),
    "ego2img": (torch.float32, (6, 4, 4)),
    "prev2curr": (torch.float32, (4, 4)),
    "can_bus": (torch.float32, (18,)),
    "command": (torch.int64, ()),
    "gt_boxes": (torch.float32, (None, 9)),
    "gt_labels": (torch.int64, (None,)),
    "gt_instance_ids": (torch.int64, (None,)),
    "gt_future_traj": (torch.float32, (None, 12, 2)),
    "gt_future_valid": (torch.bool, (None, 12)),
    "map_masks": (torch.bool, (len(MAP_CLASSES), 50, 50)),
    "map_thing_labels": (torch.int64, (None,)),
    "map_thing_masks": (torch.bool, (None, 50, 50)),
    "occupancy": (torch.int64, (5, 50, 50)),
    "ego_future_traj": (torch.float32, (6, 2)),
    "ego_future_valid": (torch.bool, (6,)),
    "ego_size": (torch.float32, (3,)),
}


def check_frame(f: dict, expected: dict = EXPECTED) -> None:
    n = f["gt_boxes"].shape[0]
    nm = f["map_thing_labels"].shape[0]
    for key, (dtype, shape) in expected.items():
        t = f[key]
        assert isinstance(t, torch.Tensor) and t.dtype == dtype, key
        want = tuple((n if key.startswith("gt_") else nm) if s is None else s for s in shape)
        assert tuple(t.shape) == want, (key, tuple(t.shape), want)
    assert isinstance(f["scene_name"], str) and isinstance(f["sample_token"], str)
    assert isinstance(f["first_in_clip"], bool) and isinstance(f["scene_start"], bool)


@pytest.fixture(scope="module")
def ds(handmade_root):
    return NuScenesDataset(handmade_root, split="train")


def test_clips_are_consecutive_keyframes_of_one_scene(ds):
    cd = ClipDataset(ds, nano(), "train", clip_len=3)
    assert len(cd) == 6  # 8 keyframes, windows of 3, stride 1
    assert len(ClipDataset(ds, nano(), "train", clip_len=3, stride=2)) == 3
    toks = ds.scene_samples("scene-0001")
    clip = cd[2]
    assert [f["sample_token"] for f in clip] == toks[2:5]
    assert [f["first_in_clip"] for f in clip] == [True, False, False]
    assert [f["scene_start"] for f in cd[0]] == [True, False, False]
    assert not any(f["scene_start"] for f in clip)
    for f in clip:
        check_frame(f)
    # the ego drives 2.5 m per keyframe along its own x: prev2curr moves points back by 2.5 m
    np.testing.assert_allclose(clip[1]["prev2curr"][:3, 3].numpy(), [-2.5, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(cd[0][0]["prev2curr"].numpy(), np.eye(4), atol=1e-7)


def test_frame_values_match_the_numpy_sample(ds):
    cfg = nano()
    frame = ClipDataset(ds, cfg, "train", clip_len=1)[2][0]
    s = ds.load(frame["sample_token"], image_size_wh=(224, 128), grid=cfg.grid())
    np.testing.assert_allclose(frame["gt_boxes"].numpy(), s.gt_boxes)
    np.testing.assert_array_equal(frame["occupancy"].numpy(), s.occupancy)
    np.testing.assert_array_equal(frame["map_masks"].numpy(), s.map_masks)
    assert frame["command"].item() == s.command
    # camera 0 is a flat grey of 20: normalised per RGB channel
    want = (20.0 - np.asarray(IMAGE_MEAN_RGB)) / np.asarray(IMAGE_STD_RGB)
    got = frame["images"][0, :, 64, 112].numpy()
    np.testing.assert_allclose(got, want, atol=3 / 57.0)
    assert frame["gt_future_valid"].any() and frame["map_thing_masks"].any()


def test_map_thing_masks_follow_the_mask_downsample(ds):
    cfg = nano()
    cfg = dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, mask_downsample=2))
    f = ClipDataset(ds, cfg, "train", clip_len=1)[0][0]
    expected = dict(EXPECTED, map_thing_masks=(torch.bool, (None, 25, 25)))
    check_frame(f, expected)
    assert f["map_thing_masks"].shape[0] == f["map_thing_labels"].shape[0] > 0


def test_cache_serves_frames_without_the_source_images(handmade_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    ds = NuScenesDataset(root, split="train")
    cached = ClipDataset(ds, nano(), "train", clip_len=2, cache_dir=tmp_path / "cache")
    plain = ClipDataset(ds, nano(), "train", clip_len=2)
    assert cached.precache(show_progress=False) == 8
    assert len(list(cached.cache_dir.glob("*.npz"))) == 8
    before = plain[1]
    shutil.rmtree(root / "samples")  # from now on only the cache can provide images
    for a, b in zip(cached[1], before, strict=True):
        assert a["sample_token"] == b["sample_token"]
        assert torch.equal(a["images"], b["images"]) and torch.equal(a["occupancy"], b["occupancy"])
    with pytest.raises(DatasetError, match="is missing"):
        plain[1]
    fresh = ClipDataset(ds, nano(), "train", clip_len=2, cache_dir=tmp_path / "cache")
    frame = fresh[1][0]
    check_frame(frame)
    # a different image size must not read the old cache
    other = dataclasses.replace(nano(), image_size_hw=(64, 112))
    with pytest.raises(DatasetError, match="is missing"):
        ClipDataset(ds, other, "train", clip_len=2, cache_dir=tmp_path / "cache")[0]


def test_cached_and_uncached_frames_are_equal(ds, tmp_path):
    plain = ClipDataset(ds, nano(), "train", clip_len=2)[3]
    cds = ClipDataset(ds, nano(), "train", clip_len=2, cache_dir=tmp_path / "c")
    first, again = cds[3], cds[3]  # computed then read back
    for a, b, c in zip(plain, first, again, strict=True):
        for k, v in a.items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, b[k]) and torch.equal(v, c[k]), k
            else:
                assert v == b[k] == c[k], k


def test_clip_indices_are_deterministic_permutations():
    a = clip_indices(50, epoch=3, seed=7)
    assert sorted(a) == list(range(50))
    assert a == clip_indices(50, epoch=3, seed=7)
    assert a != clip_indices(50, epoch=4, seed=7)
    assert a != clip_indices(50, epoch=3, seed=8)
    assert clip_indices(0, 0, 0) == []
    with pytest.raises(ValueError):
        clip_indices(5, -1, 0)


def test_stream_indices_give_each_scene_as_back_to_back_clips():
    # three scenes of 12, 9 and 3 keyframes, every start of a clip of 3
    starts = [(sc, k) for sc, n in (("a", 12), ("b", 9), ("c", 3)) for k in range(n - 2)]
    order, continues = stream_indices(starts, clip_len=3, epoch=2, seed=5)
    assert (order, continues) == stream_indices(starts, clip_len=3, epoch=2, seed=5)
    assert order != stream_indices(starts, clip_len=3, epoch=3, seed=5)[0]
    seen = set()
    for i, (idx, cont) in enumerate(zip(order, continues, strict=True)):
        scene, start = starts[idx]
        if cont:  # the clip right after the previous one, in the same scene
            assert starts[order[i - 1]] == (scene, start - 3)
        else:  # a scene's first clip starts within its first clip length
            assert scene not in seen and start < 3
        seen.add(scene)
    assert seen == {"a", "b", "c"}  # the 3-keyframe scene too, from its only start
    assert len(set(order)) == len(order)
    with pytest.raises(ValueError):
        stream_indices(starts, clip_len=0, epoch=0, seed=0)


def test_dataloader_and_errors(ds):
    cd = ClipDataset(ds, nano(), "train", clip_len=3)
    loader = torch.utils.data.DataLoader(cd, batch_size=None, sampler=clip_indices(len(cd), 0, 0))
    clip = next(iter(loader))
    assert len(clip) == 3 and clip[0]["images"].shape == (6, 3, 128, 224)
    batch = next(iter(torch.utils.data.DataLoader(cd, batch_size=2, collate_fn=collate_clips)))
    assert len(batch) == 2 and len(batch[0]) == 3
    with pytest.raises(DatasetError, match="no scene with >= 9 keyframes"):
        ClipDataset(ds, nano(), "train", clip_len=9)
    with pytest.raises(IndexError):
        cd[len(cd)]


def test_small_world_clip(small_dataset):
    cfg = nano()
    cd = ClipDataset(small_dataset, cfg, "all", clip_len=3, stride=8)
    clip = cd[0]
    for f in clip:
        check_frame(f)
    assert clip[0]["has_map"] and clip[0]["map_masks"][-1].any()
    assert any(f["gt_boxes"].shape[0] > 0 for f in clip)

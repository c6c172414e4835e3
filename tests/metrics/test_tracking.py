"""Tracking through the official devkit: submission format, split handling, known answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from nuscenes.eval.common.config import config_factory

from uniad.conventions import CLASSES
from uniad.geometry import quat_to_yaw, transform, yaw_to_quat
from uniad.metrics.tracking import (
    EVAL_SET,
    TRACKING_CONFIG,
    TrackingSubmission,
    devkit_split,
    evaluate_tracking,
    submission_box,
)


def test_submission_box_is_in_the_global_frame() -> None:
    # ego at (100, 50) heading +y; a car 10 m ahead and 3 m to the left, moving forward 6 m/s
    e2g = transform([100.0, 50.0, 0.0], yaw_to_quat(np.pi / 2))
    track = {
        "id": 7, "label": "car", "score": 0.8, "center": [10.0, 3.0, 0.8],
        "size": [1.9, 4.5, 1.6], "yaw": 0.25, "velocity": [6.0, 0.0],
    }  # fmt: skip
    box = submission_box(track, "tok", e2g)
    assert box is not None
    assert box["translation"] == pytest.approx([97.0, 60.0, 0.8])
    assert quat_to_yaw(box["rotation"]) == pytest.approx(np.pi / 2 + 0.25)
    assert box["velocity"] == pytest.approx([0.0, 6.0], abs=1e-9)
    assert box["size"] == pytest.approx([1.9, 4.5, 1.6])
    assert (box["tracking_id"], box["tracking_name"], box["tracking_score"]) == ("7", "car", 0.8)
    assert submission_box({**track, "label": "traffic_cone"}, "tok", e2g) is None


def test_devkit_split_is_scoped() -> None:
    import nuscenes.utils.splits as devkit_splits

    before = devkit_splits._get_custom_splits_file_path
    with devkit_split(["scene-a", "scene-b"]) as name:
        assert name == EVAL_SET
        path = devkit_splits._get_custom_splits_file_path(None)
        assert json.loads(Path(path).read_text()) == {EVAL_SET: ["scene-a", "scene-b"]}
        # "train" / "val" still mean the official lists inside the devkit; ours is separate
        assert not devkit_splits.is_predefined_split(EVAL_SET)
    assert devkit_splits._get_custom_splits_file_path is before


@pytest.fixture(scope="module")
def gt_tracks(small_world: Path) -> tuple[list[tuple], list[str]]:
    """The world's GT as result tracks per keyframe (ego-frame boxes from the dataset reader),
    only the annotations the devkit keeps (with LiDAR or radar points)."""
    from uniad.dataset import NuScenesDataset

    root = Path(small_world)
    ds = NuScenesDataset(root, split="all")
    version = next(p for p in root.glob("v1.0-*"))
    pts = {
        (a["sample_token"], a["instance_token"]): a["num_lidar_pts"] + a["num_radar_pts"]
        for a in json.loads((version / "sample_annotation.json").read_text())
    }
    frames = []
    for scene in ds.scene_names():
        for tok in ds.scene_samples(scene):
            s = ds.load(tok)
            tracks = [
                {
                    "id": int(iid),
                    "label": CLASSES[int(lab)],
                    "score": 0.9,
                    "center": b[:3].tolist(),
                    "size": b[3:6].tolist(),
                    "yaw": float(b[6]),
                    "velocity": b[7:9].tolist(),
                }  # fmt: skip
                for b, lab, iid, itok in zip(
                    s.gt_boxes, s.gt_labels, s.gt_instance_ids, s.gt_instance_tokens, strict=True
                )
                if pts[(tok, itok)] > 0
            ]
            frames.append((tok, tracks, s.ego2global, scene, s.index_in_scene))
    return frames, ds.scene_names()


def _submission(frames: list, out: Path, shift_x: float = 0.0) -> Path:
    """A submission of the GT tracks shifted by ``shift_x`` metres along each ego frame's x."""
    sub = TrackingSubmission()
    for tok, tracks, e2g, *_ in frames:
        moved = [{**t, "center": [t["center"][0] + shift_x, *t["center"][1:]]} for t in tracks]
        sub.add(tok, moved, e2g)
    return sub.write(out / f"submission_{shift_x}.json")


def test_perfect_submission_gives_amota_one(small_world: Path, gt_tracks, tmp_path: Path) -> None:
    frames, scenes = gt_tracks
    assert sum(len(f[1]) for f in frames) > 0, "the small world should have trackable GT"
    m = evaluate_tracking(small_world, _submission(frames, tmp_path), scenes, tmp_path)
    assert m["classes"]
    assert m["amota"] == pytest.approx(1.0)
    assert m["recall"] == pytest.approx(1.0)
    assert m["ids"] == 0
    assert m["amotp"] == pytest.approx(0.0, abs=1e-3)
    for c in m["classes"]:
        assert m["per_class"][c]["amota"] == pytest.approx(1.0)


def test_shifted_submission_gives_exact_motp(small_world: Path, gt_tracks, tmp_path: Path) -> None:
    frames, scenes = gt_tracks
    m = evaluate_tracking(small_world, _submission(frames, tmp_path, 1.0), scenes, tmp_path)
    assert m["motp"] == pytest.approx(1.0, abs=1e-3)  # every match is 1 m off
    # beyond the devkit's 2 m true-positive threshold nothing matches
    m = evaluate_tracking(small_world, _submission(frames, tmp_path, 3.0), scenes, tmp_path)
    assert m["amota"] == 0.0 and m["recall"] == 0.0


def test_identity_switch_is_counted(small_world: Path, gt_tracks, tmp_path: Path) -> None:
    frames, scenes = gt_tracks
    # from the middle of each scene on, every track gets a new id: each GT instance seen
    # before and after that point is one identity switch
    n = {scene: 1 + max(f[4] for f in frames if f[3] == scene) for scene in scenes}
    before: dict[str, set[int]] = {scene: set() for scene in scenes}
    after: dict[str, set[int]] = {scene: set() for scene in scenes}
    switched = []
    class_range = config_factory(TRACKING_CONFIG).class_range  # the devkit drops boxes beyond
    for tok, tracks, e2g, scene, index in frames:
        late = index >= n[scene] // 2
        (after if late else before)[scene].update(
            t["id"]
            for t in tracks
            if t["label"] in class_range and np.hypot(*t["center"][:2]) < class_range[t["label"]]
        )
        switched.append((tok, [{**t, "id": t["id"] + 100000 * late} for t in tracks], e2g))
    expected = sum(len(before[s] & after[s]) for s in scenes)
    m = evaluate_tracking(small_world, _submission(switched, tmp_path), scenes, tmp_path)
    assert expected > 0
    assert m["ids"] == expected


def test_one_scene_split(small_world: Path, gt_tracks, tmp_path: Path) -> None:
    frames, scenes = gt_tracks
    # the submission holds both scenes; the devkit evaluates only the split's samples
    m = evaluate_tracking(small_world, _submission(frames, tmp_path), scenes[:1], tmp_path)
    assert m["amota"] == pytest.approx(1.0)


def test_empty_submission_gets_the_devkit_worst_values(
    small_world: Path, gt_tracks, tmp_path: Path
) -> None:
    frames, scenes = gt_tracks
    empty = [(tok, [], e2g) for tok, _, e2g, *_ in frames]
    m = evaluate_tracking(small_world, _submission(empty, tmp_path), scenes, tmp_path)
    assert m["no_predictions"] is True
    assert (m["amota"], m["amotp"], m["recall"], m["ids"]) == (0.0, 2.0, 0.0, 0.0)

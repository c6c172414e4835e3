"""uniad.dataset: known answers on the hand-made dataroot (tests/fixtures/dataset.py), error
messages for bad input, and consistency checks on the synthetic ``small_world``."""

import json
import math
import shutil

import numpy as np
import pytest

from uniad.conventions import CAMERAS, CLASSES, MAP_CLASSES, BEVGrid, command_index
from uniad.dataset import DatasetError, NuScenesDataset
from uniad.geometry import apply, invert, project
from uniad.map_raster import LANE_DIVIDER, PED_CROSSING, ROAD_BOUNDARY

CAR, PED, CONE = CLASSES.index("car"), CLASSES.index("pedestrian"), CLASSES.index("traffic_cone")


@pytest.fixture(scope="module")
def ds(handmade_root):
    return NuScenesDataset(handmade_root, split="train")


def _row(sample, label):
    (rows,) = np.nonzero(sample.gt_labels == label)
    assert len(rows) == 1
    return int(rows[0])


def test_scenes_splits_and_samples(ds):
    assert ds.scene_names() == ["scene-0001"]
    assert ds.scene_names("val") == ["scene-0002"]
    assert ds.scene_names("all") == ["scene-0001", "scene-0002"]
    toks = ds.scene_samples("scene-0001")
    assert len(toks) == 8 and ds.scene_of(toks[3]) == ("scene-0001", 3)


def test_boxes_in_the_current_ego_frame(ds):
    s = ds.load(ds.scene_samples("scene-0001")[2])
    assert s.gt_boxes.shape == (3, 9)  # the animal has no detection class
    assert sorted(s.gt_labels.tolist()) == sorted([CAR, PED, CONE])
    car = s.gt_boxes[_row(s, CAR)]
    # ego at (100, 55) facing +y; car at (97, 66) facing +y, 6 m/s: 11 m ahead, 3 m left
    np.testing.assert_allclose(car, [11.0, 3.0, 0.8, 1.9, 4.5, 1.6, 0.0, 6.0, 0.0], atol=1e-5)
    ped = s.gt_boxes[_row(s, PED)]
    np.testing.assert_allclose(ped[:3], [5.0, -5.0, 0.9], atol=1e-5)
    assert ped[6] == pytest.approx(-math.pi / 2, abs=1e-5)
    np.testing.assert_allclose(ped[7:9], [0.0, 0.0], atol=1e-6)  # standing still
    assert s.gt_instance_ids[_row(s, CAR)] == 1 and s.gt_instance_ids[_row(s, PED)] == 2
    assert s.gt_instance_tokens[_row(s, CAR)] == "inst-car"
    np.testing.assert_allclose(s.ego2global[:3, 3], [100.0, 55.0, 0.0])


def test_instance_ids_are_stable_across_frames(ds):
    ids = [
        dict(zip(s.gt_instance_tokens, s.gt_instance_ids.tolist(), strict=True))
        for s in (ds.load(t, with_images=False) for t in ds.scene_samples("scene-0001"))
    ]
    assert all(d["inst-car"] == ids[0]["inst-car"] for d in ids)
    assert all(v >= 1 for d in ids for v in d.values())


def test_future_and_past_trajectories_are_the_later_annotations_in_this_frame(ds):
    toks = ds.scene_samples("scene-0001")
    s = ds.load(toks[2], with_images=False)
    car, ped = _row(s, CAR), _row(s, PED)
    # car at keyframe 2 + k is at global (97, 66 + 3 k), the ego stays at (100, 55) facing +y
    np.testing.assert_allclose(
        s.gt_future_traj[car, :5], [[11.0 + 3 * k, 3.0] for k in range(1, 6)], atol=1e-5
    )
    assert s.gt_future_valid[car].tolist() == [True] * 5 + [False] * 7  # the scene ends at 7
    assert s.gt_future_valid[ped].tolist() == [True] * 3 + [False] * 9  # last annotated at 5
    np.testing.assert_allclose(s.gt_future_traj[ped, :3], [[5.0, -5.0]] * 3, atol=1e-5)
    assert s.gt_past_valid[car].tolist() == [False, False, True, True]
    np.testing.assert_allclose(s.gt_past_traj[car, 2:], [[5.0, 3.0], [8.0, 3.0]], atol=1e-5)
    # the same against the table itself: the later annotation mapped with this frame's pose
    later = json.loads((ds.table_root / "sample_annotation.json").read_text())
    ann = next(a for a in later if a["token"] == "ann-inst-car-6")
    np.testing.assert_allclose(
        s.gt_future_traj[car, 3], apply(invert(s.ego2global), np.array([ann["translation"]]))[0, :2]
    )


def test_occupancy_covers_current_boxes_of_vehicles_and_pedestrians(ds):
    grid = BEVGrid()
    s = ds.load(ds.scene_samples("scene-0001")[0], with_images=False, grid=grid)
    assert s.occupancy.shape == (5, 200, 200) and s.occupancy.dtype == np.int32
    assert s.occupancy_valid.all()

    def cell(xy):
        ix, iy = np.floor((np.asarray(xy) - [grid.x_min, grid.y_min]) / grid.res_x).astype(int)
        return iy, ix

    for label in (CAR, PED):
        r = _row(s, label)
        assert s.occupancy[0][cell(s.gt_boxes[r, :2])] == s.gt_instance_ids[r]
    cone = _row(s, CONE)
    assert s.occupancy[0][cell(s.gt_boxes[cone, :2])] == 0  # static classes are not occupancy
    # the car's footprint is ~1.9 x 4.5 m: ~33 cells of 0.512 m
    assert 20 <= (s.occupancy[0] == 1).sum() <= 45
    # future steps follow the car's future positions, in the current frame
    car = _row(s, CAR)
    for k in range(1, 5):
        assert s.occupancy[k][cell(s.gt_future_traj[car, k - 1])] == 1
    assert set(np.unique(s.occupancy).tolist()) == {0, 1, 2}
    last = ds.load(ds.scene_samples("scene-0001")[6], with_images=False)
    assert last.occupancy_valid.tolist() == [True, True, False, False, False]
    assert not last.occupancy[2:].any()


def test_ego_motion_future_and_command(ds):
    toks = ds.scene_samples("scene-0001")
    s0, s2 = ds.load(toks[0], with_images=False), ds.load(toks[2], with_images=False)
    np.testing.assert_allclose(s0.prev2curr, np.eye(4))
    assert np.all(s0.can_bus[:12] == 0)
    np.testing.assert_allclose(s2.prev2curr[:3, 3], [-2.5, 0.0, 0.0], atol=1e-9)
    assert s2.can_bus[0] == pytest.approx(2.5) and s2.can_bus[4] == pytest.approx(5.0)
    np.testing.assert_allclose(
        s2.ego_future_traj[:5], [[2.5 * k, 0.0] for k in range(1, 6)], atol=1e-5
    )
    assert s2.ego_future_valid.tolist() == [True] * 5 + [False]
    assert s2.command == command_index("straight")
    val = NuScenesDataset(ds.dataroot, split="val")
    turn = [val.load(t, with_images=False) for t in val.scene_samples("scene-0002")]
    assert turn[0].command == command_index("left")  # ~6 m to the left 3 s ahead
    assert turn[0].ego_future_traj[5, 1] > 2.0
    np.testing.assert_allclose(s2.ego_size, [1.85, 4.084, 1.56], atol=1e-6)


def test_images_and_calibration_scale_together(ds):
    tok = ds.scene_samples("scene-0001")[0]
    full = ds.load(tok)
    half = ds.load(tok, image_size_wh=(32, 18))
    assert full.images.shape == (6, 36, 64, 3) and half.images.shape == (6, 18, 32, 3)
    assert half.images.dtype == np.uint8
    # each camera's JPEG is a flat grey of 40 k + 20 (JPEG may move it by a level or two)
    np.testing.assert_allclose(half.images[:, 9, 16, 0], [40 * k + 20 for k in range(6)], atol=3)
    np.testing.assert_allclose(half.intrinsics[:, :2], full.intrinsics[:, :2] / 2)
    for c in range(len(CAMERAS)):
        # a point 10 m down the optical axis projects onto the principal point
        s2e = half.sensor2ego[c]
        p = s2e[:3, 3] + 10.0 * s2e[:3, 2]
        uv, depth = project(half.ego2img[c], p[None])
        np.testing.assert_allclose(uv[0], half.intrinsics[c, :2, 2], atol=1e-6)
        assert depth[0] == pytest.approx(10.0)
    assert all(p.endswith(".jpg") for p in full.image_paths)


def test_map_targets(ds):
    grid = BEVGrid()
    s = ds.load(ds.scene_samples("scene-0001")[0], with_images=False, grid=grid)
    assert s.has_map and s.map_masks.shape == (len(MAP_CLASSES), 200, 200)
    # ego at (100, 50) facing +y: the lane divider x = 101.75 is the ego line y = -1.75
    iy = int((-1.75 - grid.y_min) / grid.res_y)
    assert s.map_masks[LANE_DIVIDER][iy].mean() > 0.95
    iy_b = int((6.0 - grid.y_min) / grid.res_y)  # road boundary x = 94 -> y = +6
    assert s.map_masks[ROAD_BOUNDARY][iy_b].mean() > 0.95
    labels = [lab for lab, _ in s.map_things]
    assert labels.count(PED_CROSSING) == 1 and labels.count(LANE_DIVIDER) >= 4
    assert s.map_masks[-1].mean() == pytest.approx(14 / 102.4, abs=0.02)  # 14 m wide road


def test_no_vector_map_gives_empty_flagged_map_targets(handmade_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    shutil.rmtree(root / "maps")
    s = NuScenesDataset(root).load(NuScenesDataset(root).scene_samples("scene-0001")[0])
    assert not s.has_map and not s.map_masks.any() and s.map_things == []
    assert s.gt_boxes.shape[0] == 3  # the rest is unaffected


# --- bad input -----------------------------------------------------------------------------
def test_missing_dataroot(tmp_path):
    with pytest.raises(DatasetError, match="does not exist") as e:
        NuScenesDataset(tmp_path / "nowhere")
    assert "uniad world generate" in str(e.value)
    with pytest.raises(DatasetError, match="no v1.0-"):
        NuScenesDataset(tmp_path)


def test_missing_table_names_table_and_path(handmade_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    (root / "v1.0-handmade" / "instance.json").unlink()
    with pytest.raises(DatasetError, match="table 'instance' is missing") as e:
        NuScenesDataset(root)
    assert str(root / "v1.0-handmade" / "instance.json") in str(e.value)


def test_unknown_camera_channel(handmade_root, tmp_path, ds):
    tok = ds.scene_samples("scene-0001")[0]
    with pytest.raises(DatasetError, match="unknown camera channel 'CAM_TOP'"):
        ds.keyframe_data(tok, "CAM_TOP")
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    path = root / "v1.0-handmade" / "sample_data.json"
    recs = [r for r in json.loads(path.read_text()) if not r["token"].endswith("CAM_BACK_LEFT")]
    path.write_text(json.dumps(recs))
    with pytest.raises(DatasetError, match="'CAM_BACK_LEFT'"):
        NuScenesDataset(root).load(tok)


def test_missing_image_file(handmade_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    (root / "samples" / "CAM_BACK" / "grey3.jpg").unlink()
    d = NuScenesDataset(root)
    with pytest.raises(DatasetError, match=r"image file .*grey3\.jpg of CAM_BACK .* is missing"):
        d.load(d.scene_samples("scene-0001")[0])


def test_unknown_split_and_missing_splits_file(handmade_root, tmp_path):
    with pytest.raises(DatasetError, match="unknown split 'test'"):
        NuScenesDataset(handmade_root, split="test")
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    (root / "splits.json").unlink()
    assert NuScenesDataset(root).scene_names() == ["scene-0001", "scene-0002"]
    with pytest.raises(DatasetError, match="splits.json"):
        NuScenesDataset(root, split="train")


# --- the synthetic world -------------------------------------------------------------------
def test_small_world_loads_and_is_consistent(small_dataset):
    ds = small_dataset
    scene = ds.scene_names()[0]
    toks = ds.scene_samples(scene)
    grid = BEVGrid()
    a = ds.load(toks[3], image_size_wh=(112, 64), grid=grid)
    b = ds.load(toks[4], image_size_wh=(112, 64), grid=grid)
    assert a.images.shape == (6, 64, 112, 3) and a.has_map and a.map_masks[-1].any()
    assert a.num_boxes > 0 and np.all(a.gt_instance_ids >= 1)
    # a's one-step future equals b's boxes of the same instance, mapped back into a's frame
    b_in_a = apply(invert(b.prev2curr), np.c_[b.gt_boxes[:, :2], b.gt_boxes[:, 2]])
    checked = 0
    for r, iid in enumerate(a.gt_instance_ids):
        hit = np.nonzero(b.gt_instance_ids == iid)[0]
        if a.gt_future_valid[r, 0] and len(hit):
            np.testing.assert_allclose(a.gt_future_traj[r, 0], b_in_a[hit[0], :2], atol=1e-3)
            checked += 1
    assert checked > 0
    # occupancy at t covers the centre cell of every vehicle / pedestrian box (up to overlaps)
    occ_rows = [
        r for r in range(a.num_boxes) if CLASSES[a.gt_labels[r]] not in ("barrier", "traffic_cone")
    ]
    inside = [r for r in occ_rows if np.all(np.abs(a.gt_boxes[r, :2]) < 51.0)]
    idx = np.floor((a.gt_boxes[inside, :2] - [grid.x_min, grid.y_min]) / grid.res_x).astype(int)
    hits = a.occupancy[0][idx[:, 1], idx[:, 0]] == a.gt_instance_ids[inside]
    assert hits.mean() >= 0.9


def test_load_annotations_skips_images_and_rasters_only(ds):
    tok = ds.scene_samples("scene-0001")[1]
    full, fast = ds.load(tok), ds.load_annotations(tok)
    assert fast.images.shape == (6, 0, 0, 3) and fast.occupancy.shape == (5, 0, 0)
    assert fast.map_masks.shape == (4, 0, 0) and fast.map_things == []
    for k in ("gt_boxes", "gt_future_traj", "gt_future_valid", "ego_future_traj", "can_bus"):
        np.testing.assert_array_equal(getattr(fast, k), getattr(full, k))
    np.testing.assert_array_equal(fast.ego2img, full.ego2img)
    assert fast.command == full.command


def test_ego_size_from_world_info(handmade_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    (root / "world_info.json").write_text(json.dumps({"ego_size_wlh": [1.73, 4.08, 1.56]}))
    d = NuScenesDataset(root)
    s = d.load_annotations(d.scene_samples("scene-0001")[0])
    np.testing.assert_allclose(s.ego_size, [1.73, 4.08, 1.56], atol=1e-6)


def test_nuscenes_map_expansion_is_used_when_there_is_no_vector_map(handmade_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    vec = json.loads((root / "maps" / "vector" / "handmade-town.json").read_text())
    shutil.rmtree(root / "maps" / "vector")
    # the same road in expansion form: drivable rectangle and the lane divider x = 101.75
    nodes = {
        "a": (94, 0),
        "b": (108, 0),
        "c": (108, 200),
        "d": (94, 200),
        "l1": (101.75, 0),
        "l2": (101.75, 200),
    }
    exp = {
        "node": [{"token": k, "x": x, "y": y} for k, (x, y) in nodes.items()],
        "line": [{"token": "ld", "node_tokens": ["l1", "l2"]}],
        "polygon": [{"token": "da", "exterior_node_tokens": ["a", "b", "c", "d"], "holes": []}],
        "drivable_area": [{"token": "dr", "polygon_tokens": ["da"]}],
        "lane_divider": [{"token": "x", "line_token": "ld", "lane_divider_segments": []}],
    }
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "expansion" / "handmade-town.json").write_text(json.dumps(exp))
    d = NuScenesDataset(root)
    s = d.load(d.scene_samples("scene-0001")[0], with_images=False)
    ref = NuScenesDataset(handmade_root).load(d.scene_samples("scene-0001")[0], with_images=False)
    assert s.has_map and vec["lane_dividers"]
    np.testing.assert_array_equal(s.map_masks[LANE_DIVIDER], ref.map_masks[LANE_DIVIDER])
    np.testing.assert_array_equal(s.map_masks[-1], ref.map_masks[-1])


def test_small_world_matches_the_official_devkit(small_dataset):
    """Boxes in the ego frame and velocities agree with nuscenes-devkit on the same dataroot."""
    devkit = pytest.importorskip("nuscenes.nuscenes")
    from pyquaternion import Quaternion

    nusc = devkit.NuScenes(
        version=small_dataset.version, dataroot=str(small_dataset.dataroot), verbose=False
    )
    tok = small_dataset.scene_samples(small_dataset.scene_names()[0])[5]
    s = small_dataset.load_annotations(tok)
    rec = nusc.get("sample", tok)
    ep = nusc.get("ego_pose", nusc.get("sample_data", rec["data"]["CAM_FRONT"])["ego_pose_token"])
    checked = 0
    for ann_tok in rec["anns"]:
        ann = nusc.get("sample_annotation", ann_tok)
        if ann["instance_token"] not in s.gt_instance_tokens:
            continue
        r = s.gt_instance_tokens.index(ann["instance_token"])
        box = nusc.get_box(ann_tok)
        box.velocity = nusc.box_velocity(ann_tok)
        box.translate(-np.asarray(ep["translation"]))
        box.rotate(Quaternion(ep["rotation"]).inverse)
        np.testing.assert_allclose(s.gt_boxes[r, :3], box.center, atol=1e-4)
        np.testing.assert_allclose(s.gt_boxes[r, 3:6], box.wlh, atol=1e-5)
        yaw = box.orientation.yaw_pitch_roll[0]
        assert abs((s.gt_boxes[r, 6] - yaw + np.pi) % (2 * np.pi) - np.pi) < 1e-4
        np.testing.assert_allclose(s.gt_boxes[r, 7:9], np.nan_to_num(box.velocity[:2]), atol=1e-4)
        checked += 1
    assert checked == s.num_boxes > 0


def test_footprints_match_geometry_box_footprint():
    from uniad.dataset import footprints
    from uniad.geometry import box_footprint

    rng = np.random.default_rng(0)
    boxes = np.c_[
        rng.normal(size=(5, 3)) * 10, rng.uniform(0.5, 5, (5, 3)), rng.uniform(-4, 4, (5, 3))
    ]
    np.testing.assert_allclose(footprints(boxes), np.stack([box_footprint(b) for b in boxes]))
    assert footprints(np.zeros((0, 9))).shape == (0, 4, 2)


def test_a_sample_keeps_the_stored_ego_quaternion_sign(handmade_root, tmp_path):
    """q and -q are one rotation, but the official ``can_bus`` carries the quaternion's values:
    the sample and the frame built from it keep ``ego_pose.json``'s, here all with w < 0."""
    from uniad.frame import sample_frame, sample_pose_json
    from uniad.geometry import quat_to_matrix

    root = tmp_path / "root"
    shutil.copytree(handmade_root, root)
    path = root / "v1.0-handmade" / "ego_pose.json"
    poses = json.loads(path.read_text())
    for p in poses:
        w, x, y, z = p["rotation"]
        p["rotation"] = [-abs(w), *(-v if w > 0 else v for v in (x, y, z))]
    path.write_text(json.dumps(poses))
    d = NuScenesDataset(root)
    stored = {p["token"]: p["rotation"] for p in poses}
    for tok in d.scene_samples("scene-0001"):
        s = d.load(tok, with_images=False, with_rasters=False)
        ref = d.keyframe_data(tok, "LIDAR_TOP") if "LIDAR_TOP" in d._sd[tok] else None  # noqa: SLF001
        ref = ref or d.keyframe_data(tok, "CAM_FRONT")
        q = np.asarray(stored[ref["ego_pose_token"]])
        assert q[0] < 0
        assert np.array_equal(s.ego_rotation, q)
        assert sample_pose_json(s)["rotation"] == q.tolist()  # what uniad replay sends
        assert np.allclose(quat_to_matrix(q), s.ego2global[:3, :3])
        assert np.array_equal(
            sample_frame(s, images=[np.zeros((2, 2, 3), np.uint8)] * 6).ego_rotation, q
        )

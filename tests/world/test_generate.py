"""The generated dataroot: determinism, devkit loading, GT consistency, map, splits, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from uniad.conventions import CAMERAS, CATEGORY_OF_CLASS, STEP_S, WORLD_CLASSES, class_from_category
from uniad.geometry import quat_to_yaw
from uniad.world.cli import register
from uniad.world.generate import generate_world, parse_image_size

VERSION = "v1.0-synth"


def _table(root: Path, name: str) -> list[dict]:
    return json.loads((root / VERSION / f"{name}.json").read_text())


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_same_bytes_any_workers(tmp_path: Path) -> None:
    kw = {"scenes": 2, "seed": 11, "image_size_wh": (64, 48), "frames": 3, "progress": False}
    a = _files(generate_world(tmp_path / "a", workers=1, **kw))
    b = _files(generate_world(tmp_path / "b", workers=2, **kw))
    assert a.keys() == b.keys()
    assert sum(k.endswith(".jpg") for k in a) == 2 * 3 * 6
    for k in a:
        assert a[k] == b[k], f"{k} differs between two runs with the same seed"
    c = _files(generate_world(tmp_path / "c", workers=1, **{**kw, "seed": 12}))
    assert c[f"{VERSION}/sample_annotation.json"] != a[f"{VERSION}/sample_annotation.json"]


def test_devkit_loads_and_walks_a_scene(small_world: Path) -> None:
    from nuscenes.nuscenes import NuScenes

    nus = NuScenes(version=VERSION, dataroot=str(small_world), verbose=False)
    assert len(nus.scene) == 2
    scene = nus.scene[0]
    tok = scene["first_sample_token"]
    n = 0
    while tok:
        sample = nus.get("sample", tok)
        assert set(sample["data"]) == set(CAMERAS)
        path, boxes, k = nus.get_sample_data(sample["data"]["CAM_FRONT"])
        img = cv2.imread(path)
        assert img is not None and img.shape == (128, 224, 3)
        assert k.shape == (3, 3)
        assert len(sample["anns"]) > 0
        for b in boxes:  # boxes come back in the camera frame; the visible ones are in front
            assert np.isfinite(b.center).all()
        tok = sample["next"]
        n += 1
    assert n == scene["nbr_samples"] == 16
    ann = nus.get("sample_annotation", nus.sample[3]["anns"][0])
    assert np.isfinite(nus.box_velocity(ann["token"])[:2]).all()


def test_annotations_are_continuous_and_consistent(small_world: Path) -> None:
    anns = {a["token"]: a for a in _table(small_world, "sample_annotation")}
    samples = {s["token"]: s for s in _table(small_world, "sample")}
    cats = {c["token"]: c["name"] for c in _table(small_world, "category")}
    vis = {v["token"] for v in _table(small_world, "visibility")}
    attrs = {a["token"]: a["name"] for a in _table(small_world, "attribute")}
    seen_classes = set()
    for inst in _table(small_world, "instance"):
        cls = class_from_category(cats[inst["category_token"]])
        assert cls in WORLD_CLASSES
        seen_classes.add(cls)
        chain = [anns[inst["first_annotation_token"]]]
        while chain[-1]["next"]:
            nxt = anns[chain[-1]["next"]]
            assert nxt["prev"] == chain[-1]["token"]
            chain.append(nxt)
        assert chain[-1]["token"] == inst["last_annotation_token"]
        assert len(chain) == inst["nbr_annotations"]
        # consecutive keyframes of one scene, constant size, centre at half height
        for a, b in zip(chain, chain[1:], strict=False):
            assert samples[a["sample_token"]]["next"] == b["sample_token"]
            assert a["size"] == b["size"]
            dt = (
                samples[b["sample_token"]]["timestamp"] - samples[a["sample_token"]]["timestamp"]
            ) / 1e6
            assert dt == pytest.approx(STEP_S)
            speed = np.hypot(*(np.subtract(b["translation"], a["translation"])[:2])) / dt
            limit = 3.0 if cls == "pedestrian" else 16.0
            assert speed < limit, f"{cls} jumps {speed:.1f} m/s"
            if cls == "traffic_cone" or "vehicle.parked" in [
                attrs[t] for t in a["attribute_tokens"]
            ]:
                assert speed == 0.0
            # heading follows the motion for vehicles that move
            if cls in ("car", "truck", "bus", "bicycle") and speed > 3.0:
                d = np.subtract(b["translation"], a["translation"])
                yaw = quat_to_yaw(a["rotation"])
                assert np.cos(np.arctan2(d[1], d[0]) - yaw) > 0.8
        for a in chain:
            assert a["translation"][2] == pytest.approx(a["size"][2] / 2)
            assert a["visibility_token"] in vis
            assert a["num_lidar_pts"] >= 0
    assert {"car", "pedestrian", "traffic_cone"} <= seen_classes
    # visibility and lidar proxy agree: any points means some visibility recorded
    for a in anns.values():
        if a["num_lidar_pts"] > 0:
            assert a["visibility_token"] in vis
    assert any(a["num_lidar_pts"] > 0 for a in anns.values())
    assert any(a["visibility_token"] == "4" for a in anns.values())


def test_tables_cover_the_devkit_fields(small_world: Path) -> None:
    cats = {c["name"] for c in _table(small_world, "category")}
    assert {CATEGORY_OF_CLASS[c] for c in WORLD_CLASSES} <= cats
    logs = {lg["token"] for lg in _table(small_world, "log")}
    maps = _table(small_world, "map")
    assert logs == {t for m in maps for t in m["log_tokens"]}
    for m in maps:
        assert (small_world / m["filename"]).exists()
    sd = _table(small_world, "sample_data")
    assert all(r["is_key_frame"] and r["width"] == 224 and r["height"] == 128 for r in sd)
    for r in sd:
        assert (small_world / r["filename"]).exists()
    cs = _table(small_world, "calibrated_sensor")
    k = np.asarray(cs[0]["camera_intrinsic"])
    assert k[0, 2] == pytest.approx(112.0, abs=10)  # principal point scaled to 224 x 128


def test_vector_map_is_in_the_global_frame(small_world: Path) -> None:
    logs = {lg["token"]: lg for lg in _table(small_world, "log")}
    poses = {p["token"]: p for p in _table(small_world, "ego_pose")}
    samples = {s["token"]: s for s in _table(small_world, "sample")}
    sd = _table(small_world, "sample_data")
    for scene in _table(small_world, "scene"):
        loc = logs[scene["log_token"]]["location"]
        vm = json.loads((small_world / "maps" / "vector" / f"{loc}.json").read_text())
        assert vm["format"] == "uniad-vector-map" and vm["version"] == 1 and vm["location"] == loc
        for key in ("lane_dividers", "road_boundaries", "ped_crossings", "drivable_area", "lanes"):
            assert vm[key], f"empty {key}"
        lane_ids = {ln["id"] for ln in vm["lanes"]}
        assert all(s in lane_ids for ln in vm["lanes"] for s in ln["successors"])
        dense = []  # the lane centrelines resampled every ~0.5 m
        for ln in vm["lanes"]:
            c = np.asarray(ln["centerline"])
            for a, b in zip(c[:-1], c[1:], strict=True):
                t = np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / 0.5)))[:, None]
                dense.append(a + t * (b - a))
        lanes = np.concatenate(dense)
        tokens = set()
        tok = scene["first_sample_token"]
        while tok:
            tokens.add(tok)
            tok = samples[tok]["next"]
        ego_xy = np.asarray(
            [
                poses[r["ego_pose_token"]]["translation"][:2]
                for r in sd
                if r["sample_token"] in tokens
            ]
        )
        d = np.min(np.hypot(*(ego_xy[:, None, :] - lanes[None]).transpose(2, 0, 1)), axis=1)
        # the ego follows its lanes (pure pursuit stays within about a metre of the centreline)
        assert np.median(d) < 0.5 and d.max() < 1.5, f"ego off the map lanes in {scene['name']}"


def test_splits(small_world: Path) -> None:
    splits = json.loads((small_world / "splits.json").read_text())
    names = sorted(s["name"] for s in _table(small_world, "scene"))
    assert sorted(splits["train"] + splits["val"]) == names
    assert len(splits["val"]) == 1 and len(splits["train"]) == 1


def test_all_three_commands_occur_in_a_small_set(tmp_path: Path) -> None:
    from uniad.conventions import command_from_future
    from uniad.world.sim import simulate
    from uniad.world.town import build_town

    seen = set()
    for i in range(6):
        rng = np.random.default_rng([5, i])
        rec = simulate(build_town(rng, "t"), rng, 40)
        e = rec.ego
        for f in range(len(e) - 6):
            d = e[f + 6, :2] - e[f, :2]
            lat = -np.sin(e[f, 2]) * d[0] + np.cos(e[f, 2]) * d[1]
            seen.add(command_from_future(float(lat)))
    assert seen == {"left", "right", "straight"}


def test_bad_input_gives_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="scenes must be >= 1"):
        generate_world(tmp_path, scenes=0, seed=0, progress=False)
    with pytest.raises(ValueError, match="frames must be >= 2"):
        generate_world(tmp_path, scenes=1, seed=0, frames=1, progress=False)
    with pytest.raises(ValueError, match="bad version"):
        generate_world(tmp_path, scenes=1, seed=0, version="synth", progress=False)
    with pytest.raises(ValueError, match="val_fraction"):
        generate_world(tmp_path, scenes=1, seed=0, val_fraction=1.5, progress=False)
    for bad in ("224", "axb", "10x10", "224x128x3"):
        with pytest.raises(ValueError, match="image size"):
            parse_image_size(bad)
    assert parse_image_size("224x128") == (224, 128)


def _cli(argv: list[str]) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="uniad")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


def test_cli_reports_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = _cli(["world", "generate", "--out", str(tmp_path / "x"), "--scenes", "0", "--seed", "1"])
    assert rc == 2 and "scenes must be >= 1" in capsys.readouterr().err
    rc = _cli(
        [
            "world",
            "generate",
            "--out",
            str(tmp_path / "x"),
            "--scenes",
            "1",
            "--seed",
            "1",
            "--image-size",
            "big",
        ]
    )
    assert rc == 2 and "expected WIDTHxHEIGHT" in capsys.readouterr().err
    rc = _cli(
        ["world", "show", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "s.png")]
    )
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_show_writes_a_picture(
    small_world: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "show.png"
    assert (
        _cli(["world", "show", "--data", str(small_world), "--sample", "3", "--out", str(out)]) == 0
    )
    pic = cv2.imread(str(out))
    assert pic is not None and pic.shape[0] >= 256 and pic.shape[1] > pic.shape[0]
    assert (
        _cli(["world", "show", "--data", str(small_world), "--scene", "nope", "--out", str(out)])
        == 2
    )
    assert "unknown scene" in capsys.readouterr().err
    assert (
        _cli(["world", "show", "--data", str(small_world), "--sample", "99", "--out", str(out)])
        == 2
    )
    assert "out of range" in capsys.readouterr().err


def test_written_annotations_project_onto_the_rendered_agents(small_world: Path) -> None:
    """End to end: the devkit's boxes (from the written tables) cover the renderer's id pixels."""
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.geometry_utils import view_points

    from tests.fixtures.world import SMALL_WORLD
    from uniad.world.generate import SceneWorld, token

    nus = NuScenes(version=VERSION, dataroot=str(small_world), verbose=False)
    scene = next(s for s in nus.scene if s["name"] == "scene-0000")
    f = 5
    tok = scene["first_sample_token"]
    for _ in range(f):
        tok = nus.get("sample", tok)["next"]
    sample = nus.get("sample", tok)
    sc = SceneWorld.build(
        SMALL_WORLD["seed"], 0, SMALL_WORLD["image_size_wh"], SMALL_WORLD["frames"]
    )
    _images, ids, _areas = sc.render(f)
    inst_of = {
        token(SMALL_WORLD["seed"], "scene-0000", "instance", k): k + 1
        for k in range(len(sc.rec.agents))
    }
    checked = 0
    for ci, cam in enumerate(CAMERAS):
        _path, boxes, k = nus.get_sample_data(sample["data"][cam])
        for b in boxes:
            ann = nus.get("sample_annotation", b.token)
            oid = inst_of[ann["instance_token"]]
            drawn = ids[ci] == oid
            corners = b.corners()
            if drawn.sum() < 20 or (corners[2] < 0.5).any():
                continue
            uv = view_points(corners, k, normalize=True)[:2].T.astype(np.float32)
            m = np.zeros(ids[ci].shape, np.uint8)
            cv2.fillConvexPoly(
                m, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, cv2.LINE_8, 4
            )
            m = cv2.dilate(m, np.ones((5, 5), np.uint8)).astype(bool)
            assert (drawn & m).sum() == drawn.sum(), (
                f"{cam}: annotation {b.token} misses its pixels"
            )
            checked += 1
    assert checked >= 5


def test_devkit_velocities_match_the_simulated_speeds(small_world: Path) -> None:
    """The velocity the devkit derives from prev/next agrees with the simulator's own speed."""
    from nuscenes.nuscenes import NuScenes

    from tests.fixtures.world import SMALL_WORLD
    from uniad.world.generate import SceneWorld, token

    nus = NuScenes(version=VERSION, dataroot=str(small_world), verbose=False)
    sc = SceneWorld.build(
        SMALL_WORLD["seed"], 0, SMALL_WORLD["image_size_wh"], SMALL_WORLD["frames"]
    )
    samples = [nus.scene[0]["first_sample_token"]]
    while nus.get("sample", samples[-1])["next"]:
        samples.append(nus.get("sample", samples[-1])["next"])
    index = {
        token(SMALL_WORLD["seed"], "scene-0000", "instance", k): k
        for k in range(len(sc.rec.agents))
    }
    errors = []
    for f in range(2, len(samples) - 2):
        for ann_tok in nus.get("sample", samples[f])["anns"]:
            ann = nus.get("sample_annotation", ann_tok)
            if not (ann["prev"] and ann["next"]):
                continue
            k = index[ann["instance_token"]]
            if sc.rec.agents[k].cls not in ("car", "truck", "bus", "bicycle"):
                continue
            v_dev = float(np.hypot(*nus.box_velocity(ann_tok)[:2]))
            v_sim = float(sc.rec.states[f - 1 : f + 2, k, 3].mean())
            errors.append(abs(v_dev - v_sim))
    assert len(errors) > 20
    assert np.median(errors) < 0.3 and np.max(errors) < 2.0

"""The evaluation glue: results built from ground truth score perfectly, shifted ones exactly;
``uniad eval`` end to end through the runtime on the small world with the nano export."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from uniad.conventions import CLASSES, MAP_CLASSES, BEVGrid
from uniad.metrics.evaluate import MOTION_KEYS, OCC_KEYS, Evaluator
from uniad.runtime.result import occupancy_json
from uniad.wire import rle_encode

#: A coarse grid keeps the rasters cheap (50 x 50 cells of 2.048 m).
GRID = BEVGrid().downsample(4)


def _gt_result(sample: Any, shift_y: float = 0.0) -> dict[str, Any]:
    """A result (docs/ARCHITECTURE.md schema) that repeats the sample's ground truth; forecasts and
    plans shifted by ``shift_y`` metres."""
    boxes = sample.gt_boxes.astype(np.float64)
    ids = sample.gt_instance_ids
    tracks = [
        {
            "id": int(i),
            "label": CLASSES[int(lab)],
            "score": 0.9,
            "center": b[0:3].tolist(),
            "size": b[3:6].tolist(),
            "yaw": float(b[6]),
            "velocity": b[7:9].tolist(),
        }  # fmt: skip
        for i, lab, b in zip(ids, sample.gt_labels, boxes, strict=True)
    ]
    shift = np.array([0.0, shift_y])
    forecasts = [
        {"track_id": int(i), "modes": [{"probability": 1.0, "trajectory": (f + shift).tolist()}]}
        for i, f in zip(ids, sample.gt_future_traj.astype(np.float64), strict=True)
    ]
    occ = occupancy_json(sample.occupancy > 0, sample.grid)
    occ["instances"] = [
        {"track_id": int(i), "data": rle_encode(sample.occupancy == i)}
        for i in np.unique(sample.occupancy[sample.occupancy > 0])
    ]
    g = sample.grid
    map_obj = {
        "classes": list(MAP_CLASSES),
        "shape": list(g.shape),
        "range_m": [[g.x_min, g.x_max], [g.y_min, g.y_max]],
        "encoding": "rle",
        "masks": {c: rle_encode(sample.map_masks[k]) for k, c in enumerate(MAP_CLASSES)},
    }
    plan = (sample.ego_future_traj.astype(np.float64) + shift).tolist()
    return {
        "tracks": tracks,
        "forecasts": forecasts,
        "occupancy": occ,
        "map": map_obj,
        "plan": {"command": "straight", "trajectory": plan, "trajectory_raw": plan},
    }


@pytest.fixture(scope="module")
def gt_samples(small_world: Path) -> list[list[Any]]:
    from uniad.dataset import NuScenesDataset

    ds = NuScenesDataset(small_world, split="all")
    return [
        [ds.load(t, grid=GRID, with_images=False) for t in ds.scene_samples(s)]
        for s in ds.scene_names()
    ]


def _evaluate(scenes: list[list[Any]], shift_y: float = 0.0) -> dict[str, Any]:
    ev = Evaluator(GRID)
    for samples in scenes:
        for s in samples:
            ev.add(s, _gt_result(s, shift_y))
        ev.end_scene()
    return ev.compute(tracking={})


def test_ground_truth_result_scores_perfectly(gt_samples: list[list[Any]]) -> None:
    m = _evaluate(gt_samples)
    mo = m["motion"]
    assert mo["groups"]["vehicle"]["num_tp"] > 0
    assert (mo["min_ade"], mo["min_fde"], mo["miss_rate"], mo["epa"]) == (0.0, 0.0, 0.0, 1.0)
    assert m["motion"]["groups"]["all"]["epa"] == 1.0
    present = [c for c, v in m["map"]["iou"].items() if not math.isnan(v)]
    assert "drivable_area" in present
    assert all(m["map"]["iou"][c] == 1.0 for c in present)
    for k in OCC_KEYS:
        assert m["occupancy"][k] == 1.0
    assert m["occupancy"]["num_samples"] > 0
    pl = m["planning"]
    assert pl["num_samples"] > 0
    assert pl["l2"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    assert pl["collision"]["avg"] == 0.0  # the world's ego does not drive through agents
    # the baselines are scored on the same keyframes and are worse or equal
    b = m["baselines"]
    assert b["planning_constant_velocity"]["num_samples"] == pl["num_samples"]
    assert b["planning_constant_velocity"]["l2"]["avg"] >= 0.0
    assert b["motion_constant_position"]["min_ade"] > 0.0
    assert b["occupancy_constant_velocity"]["iou_far"] <= 1.0


def test_shifted_result_gives_exact_errors(gt_samples: list[list[Any]]) -> None:
    m = _evaluate(gt_samples, shift_y=1.0)
    assert m["motion"]["min_ade"] == pytest.approx(1.0)
    assert m["motion"]["min_fde"] == pytest.approx(1.0)
    assert m["motion"]["miss_rate"] == 0.0
    for h in ("1s", "2s", "3s", "avg"):
        assert m["planning"]["l2"][h] == pytest.approx(1.0)
        assert m["baselines"]["planning_raw"]["l2"][h] == pytest.approx(1.0)


def _contract_keys() -> dict[str, Any]:
    plan = {"l2": ["1s", "2s", "3s", "avg"], "collision": ["1s", "2s", "3s", "avg"]}
    return {
        "tracking": ["amota", "amotp", "recall", "ids"],
        "map": {"iou": list(MAP_CLASSES)},
        "motion": list(MOTION_KEYS),
        "occupancy": list(OCC_KEYS),
        "planning": plan,
        "baselines": {
            "motion_constant_velocity": list(MOTION_KEYS),
            "motion_constant_position": list(MOTION_KEYS),
            "planning_constant_velocity": plan,
            "planning_raw": plan,
            "occupancy_constant_velocity": list(OCC_KEYS),
        },
    }


def _leaves(spec: Any, d: dict[str, Any], path: str = "") -> list[tuple[str, dict, Any]]:
    """(path, containing block, value) of every contract key; asserts each is present."""
    out = []
    for k in spec:
        assert k in d, f"metrics.json lacks {path}{k}"
        if isinstance(spec, dict):
            out += _leaves(spec[k], d[k], f"{path}{k}.")
        else:
            out.append((f"{path}{k}", d, d[k]))
    return out


@pytest.mark.slow
def test_uniad_eval_end_to_end(
    small_world: Path, request: pytest.FixtureRequest, tmp_path: Path, capsys: Any
) -> None:
    from uniad.cli import main

    try:
        models_dir, _ = request.getfixturevalue("nano_export")
    except pytest.FixtureLookupError:
        pytest.skip("the nano_export fixture (tests/fixtures/models.py) has not landed yet")
    except ModuleNotFoundError as e:
        if not str(e.name).startswith(("model.", "export.")):
            raise
        pytest.skip(f"nano_export needs {e.name}, which has not landed yet")
    out = tmp_path / "eval"
    rc = main(
        ["eval", "--data", str(small_world), "--split", "val", "--models", str(models_dir),
         "--out", str(out), "--threads", "2", "--no-progress"]
    )  # fmt: skip
    printed = capsys.readouterr().out
    assert rc == 0
    assert "AMOTA" in printed and "minADE" in printed and "avg L2" in printed
    m = json.loads((out / "metrics.json").read_text())
    leaves = _leaves(_contract_keys(), m)
    assert len(leaves) == 4 + 4 + 4 + 4 + 8 + 4 + 4 + 8 + 8 + 4
    for path, block, v in leaves:
        if v is None:
            # documented: ADE / FDE / MR are undefined without a matched agent (an untrained
            # model rarely puts a track within 1 m of one); everything else is always defined
            assert path.rsplit(".", 1)[-1] in ("min_ade", "min_fde", "miss_rate"), f"{path} null"
            assert block["groups"]["vehicle"]["num_tp"] == 0, f"{path} null despite matches"
        else:
            assert isinstance(v, int | float) and math.isfinite(v), f"{path} = {v!r}"
    assert m["meta"]["frames"] == 16 and m["meta"]["split"] == "val"
    assert m["planning"]["num_samples"] > 0
    assert (out / "metrics.md").read_text().startswith("# UniAD evaluation")
    for name in ("motion_ade_per_step", "planning_l2_per_step", "planning_collision_per_step"):
        assert (out / f"{name}.png").stat().st_size > 1000
    assert (out / "tracking_submission.json").exists()


def test_occupancy_instances_from_the_occ_trace() -> None:
    from uniad.metrics.evaluate import _check_instances, occupancy_instances
    from uniad.wire import rle_decode

    h = w = 8
    logits = np.full((1, 3, 5, h, w), -5.0, dtype=np.float32)  # (1, Na, To, H, W), 2 live rows
    logits[0, 0, :, 0:4, 0:4] = 2.0  # agent row 0: top-left block
    logits[0, 1, :, 2:6, 2:6] = 3.0  # agent row 1 overlaps it and wins where both are on
    logits[0, 2] = 9.0  # a padded row (agent_mask 0) must be ignored
    boxes = np.zeros((1, 3, 9), dtype=np.float32)
    boxes[0, 0, :2] = [10.0, 0.0]
    boxes[0, 1, :2] = [-4.0, 3.0]
    trace = {
        "occ": {
            "inputs": {"agent_mask": np.array([[1.0, 1.0, 0.0]]), "agent_boxes": boxes},
            "outputs": {"occ_logits": logits},
        }
    }
    result = {
        "tracks": [
            {"id": 21, "label": "car", "score": 0.5, "center": [-4.0, 3.0, 0.0],
             "size": [2, 4, 1.5], "yaw": 0.0, "velocity": [0, 0]},
            {"id": 20, "label": "car", "score": 0.5, "center": [10.0, 0.0, 0.0],
             "size": [2, 4, 1.5], "yaw": 0.0, "velocity": [0, 0]},
        ]
    }  # fmt: skip
    inst = occupancy_instances(trace, result, logit_threshold=0.0)
    by_id = {i["track_id"]: rle_decode(i["data"], (5, h, w)) for i in inst}
    assert set(by_id) == {20, 21}
    assert by_id[21][:, 2:6, 2:6].all() and by_id[21].sum() == 5 * 16
    assert by_id[20].sum() == 5 * (16 - 4)  # its block minus the overlap taken by row 1
    merged = (logits[0, :2] > 0.0).any(axis=0)
    occ = {"shape": [5, h, w], "data": rle_encode(merged), "instances": inst}
    _check_instances(occ)  # the union is the merged occupancy
    occ["data"] = rle_encode(np.zeros_like(merged))
    with pytest.raises(RuntimeError, match="merge rule"):
        _check_instances(occ)


def test_report_and_plots(gt_samples: list[list[Any]], tmp_path: Path) -> None:
    from uniad.metrics.report import markdown_report, write_plots

    m = _evaluate(gt_samples, shift_y=1.0)
    m["tracking"] = {"amota": 0.25, "amotp": 1.5, "recall": 0.5, "ids": 3.0, "per_class": {}}
    text = markdown_report(m)
    header, _, row = text.split("## Main table")[1].strip().splitlines()[2:5]
    cells = dict(zip(header.strip("|").split("|"), row.strip("|").split("|"), strict=True))
    cells = {k.strip(): v.strip() for k, v in cells.items()}
    assert (cells["AMOTA↑"], cells["IDS↓"]) == ("0.250", "3")
    assert cells["minADE↓"] == "1.000" and cells["avg L2↓"] == "1.00"
    assert cells["IoU-Drivable↑"] == "1.000" and cells["VPQ-f↑"] == "1.000"
    assert "constant velocity" in text and "model (raw)" in text
    paths = write_plots(m, tmp_path)
    assert [p.name for p in paths] == [
        "motion_ade_per_step.png",
        "planning_l2_per_step.png",
        "planning_collision_per_step.png",
    ]
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in paths)


def test_uniad_eval_reports_bad_arguments(small_world: Path, tmp_path: Path, capsys: Any) -> None:
    from uniad.cli import main

    rc = main(["eval", "--data", str(tmp_path / "nope"), "--split", "val", "--out", str(tmp_path)])
    assert rc == 2
    assert "is not a directory" in capsys.readouterr().err
    out = tmp_path / "never"
    rc = main(
        ["eval", "--data", str(small_world), "--split", "val", "--out", str(out),
         "--max-scenes", "0"]
    )  # fmt: skip
    assert rc == 2
    assert "--max-scenes must be >= 1" in capsys.readouterr().err
    assert not out.exists()


def test_image_noise_is_seeded_grey_levels_kept_in_uint8(small_world: Path, tmp_path: Path) -> None:
    """``uniad eval --image-noise``: noise of SIGMA grey levels, rounded, clipped, reproducible;
    a negative SIGMA is refused before anything runs."""
    from uniad.cli import main
    from uniad.metrics.evaluate import noisy_images

    img = np.full((6, 40, 50, 3), 128, np.uint8)
    img[0, :, :10] = 0
    img[0, :, 10:20] = 255
    a = noisy_images(img, 2.0, np.random.default_rng(3))
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert np.array_equal(a, noisy_images(img, 2.0, np.random.default_rng(3)))
    d = a[1:].astype(float) - 128.0
    assert abs(d.mean()) < 0.05 and 1.9 < d.std() < 2.1  # rounding adds 1/12 of a level^2
    assert a[0, :, :10].min() == 0 and a[0, :, 10:20].max() == 255  # clipped, not wrapped
    rc = main(["eval", "--data", str(small_world), "--split", "val", "--out", str(tmp_path / "x"),
               "--image-noise", "-1"])  # fmt: skip
    assert rc == 2 and not (tmp_path / "x").exists()


def test_uniad_eval_feeds_the_noisy_images_to_the_runtime(
    small_world: Path, nano_export, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from uniad.cli import main
    from uniad.dataset import NuScenesDataset
    from uniad.runtime.orchestrator import Runtime

    seen: list[np.ndarray] = []
    step = Runtime.step

    def recording_step(self, state, frame, **kw):
        seen.append(np.asarray(frame.images["CAM_FRONT"]))
        return step(self, state, frame, **kw)

    monkeypatch.setattr(Runtime, "step", recording_step)
    out = tmp_path / "noisy"
    rc = main(["eval", "--data", str(small_world), "--split", "val", "--models",
               str(nano_export[0]), "--out", str(out), "--threads", "1", "--no-progress",
               "--max-scenes", "1", "--image-noise", "3", "--noise-seed", "7"])  # fmt: skip
    assert rc == 0
    meta = json.loads((out / "metrics.json").read_text())["meta"]
    assert meta["image_noise"] == {"sigma": 3.0, "seed": 7}
    ds = NuScenesDataset(small_world, split="val")
    clean = ds.load(ds.scene_samples(meta["scenes"][0])[0]).images[0]
    d = seen[0].astype(float) - clean.astype(float)
    assert seen[0].shape == clean.shape and 2.5 < d.std() < 3.5

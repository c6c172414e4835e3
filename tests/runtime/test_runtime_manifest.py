"""Manifest validation: a model directory that cannot be served is refused with a clear error."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from uniad.runtime.manifest import MODELS_ENV, ManifestError, bundled_models_dir, sha256_file
from uniad.runtime.orchestrator import Runtime

#: The provider of the tests of manifest runtime settings (thresholds, offsets, threads): they
#: act on what the graphs output or on how sessions are set up, whichever provider runs them,
#: and the CPU provider opens a model's sessions in about a quarter of OpenVINO's time (each of
#: these tests opens several runtimes). Loading on the default provider: the first test.
SETTINGS_PROVIDER = "cpu"


@pytest.fixture()
def model_copy(nano_export, tmp_path: Path) -> Path:
    d = tmp_path / "model"
    shutil.copytree(nano_export[0], d)
    return d


def _edit_manifest(d: Path, fn: Callable[[dict], None]) -> None:
    m = json.loads((d / "manifest.json").read_text())
    fn(m)
    (d / "manifest.json").write_text(json.dumps(m))


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_the_copy_itself_loads(model_copy: Path) -> None:
    rt = Runtime(model_copy, threads=1)
    assert rt.model_name == "uniad-nano"
    assert rt.summary()["graphs"].keys() == rt.manifest["graphs"].keys()


@pytest.mark.parametrize(
    "tamper, match",
    [
        (lambda d: shutil.rmtree(d), "does not exist"),
        (lambda d: (d / "manifest.json").unlink(), "manifest.json is missing"),
        (lambda d: (d / "manifest.json").write_text("{not json"), "not valid JSON"),
        (lambda d: _edit_manifest(d, lambda m: m.update(format_version=99)), "format_version 99"),
        (lambda d: _edit_manifest(d, lambda m: m.update(format="other")), "not a 'uniad-manifest'"),
        (lambda d: _edit_manifest(d, lambda m: m["graphs"].pop("planner")), "graph 'planner' is missing"),
        (lambda d: (d / "occ.onnx").unlink(), "occ.onnx is missing"),
        (lambda d: _flip_byte(d / "map.onnx"), "sha256"),
        (lambda d: (d / "track.onnx").write_bytes((d / "track.onnx").read_bytes() + b"x"), "bytes, the manifest says"),
        (
            lambda d: _edit_manifest(d, lambda m: m["graphs"]["track"]["inputs"][1].update(shape=[1, 8, 128])),
            "graph 'track' inputs .* do not match the graph contract",
        ),
        (
            lambda d: _edit_manifest(d, lambda m: m["config"]["track"].update(track_capacity=16)),
            "do not match the graph contract for config 'nano'",
        ),
        (lambda d: _edit_manifest(d, lambda m: m["config"].pop("track")), "config is incomplete"),
    ],
)  # fmt: skip
def test_bad_model_dirs_are_refused(model_copy: Path, tamper, match: str) -> None:
    tamper(model_copy)
    with pytest.raises(ManifestError, match=match):
        Runtime(model_copy, threads=1)


def test_a_valid_manifest_over_the_wrong_onnx_file_is_refused(model_copy: Path) -> None:
    shutil.copy(model_copy / "track.onnx", model_copy / "map.onnx")

    def fix(m: dict) -> None:
        m["graphs"]["map"]["sha256"] = sha256_file(model_copy / "map.onnx")
        m["graphs"]["map"]["size_bytes"] = (model_copy / "map.onnx").stat().st_size

    _edit_manifest(model_copy, fix)
    with pytest.raises(ManifestError, match="the ONNX graph has inputs"):
        Runtime(model_copy, threads=1)


def test_models_env_overrides_the_bundled_dir(nano_export, monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv(MODELS_ENV, str(nano_export[0]))
    assert bundled_models_dir() == nano_export[0]
    assert Runtime(threads=1).models_dir == nano_export[0]
    monkeypatch.setenv(MODELS_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(ManifestError, match="nowhere does not exist"):
        Runtime()
    monkeypatch.delenv(MODELS_ENV)
    assert bundled_models_dir() == Path(__file__).resolve().parents[2] / "models" / "uniad-nano"


def test_map_mask_thresholds_come_from_the_manifest(model_copy: Path, small_world) -> None:
    from tests.fixtures.models import scene_frames
    from uniad.metrics.map_iou import decode_map

    frames, calib = scene_frames(small_world, 1)

    def cells(thing: float, stuff: float) -> np.ndarray:
        _edit_manifest(
            model_copy,
            lambda m: m["runtime"].update(map_mask_threshold=thing, map_stuff_threshold=stuff),
        )
        rt = Runtime(model_copy, threads=1, provider=SETTINGS_PROVIDER)
        _, res = rt.step(rt.new_state(calib), frames[0], include_map=True)
        return decode_map(res["map"])[0]

    default, strict = cells(0.5, 0.5), cells(0.99, 0.99)
    loose = cells(0.01, 0.01)
    assert not (strict & ~default).any() and not (default & ~loose).any()  # nested masks
    assert strict.sum() < loose.sum()
    with pytest.raises(ManifestError, match="probability in"):
        cells(1.5, 0.5)


def test_map_thresholds_can_be_given_per_thing_class(model_copy: Path, small_world) -> None:
    from tests.fixtures.models import scene_frames
    from uniad.conventions import MAP_THING_CLASSES
    from uniad.metrics.map_iou import decode_map

    frames, calib = scene_frames(small_world, 1)

    def cells(**runtime: object) -> np.ndarray:  # loose defaults, then the given values
        loose = {"map_query_score": 0.0, "map_mask_threshold": 0.01}
        _edit_manifest(model_copy, lambda m: m["runtime"].update({**loose, **runtime}))
        rt = Runtime(model_copy, threads=1, provider=SETTINGS_PROVIDER)
        _, res = rt.step(rt.new_state(calib), frames[0], include_map=True)
        return decode_map(res["map"])[0]

    lane, other = MAP_THING_CLASSES[0], list(MAP_THING_CLASSES[1:])
    every = {c: 0.0 for c in MAP_THING_CLASSES}
    base = cells()
    same = cells(map_query_score=every, map_mask_threshold={c: 0.01 for c in MAP_THING_CLASSES})
    np.testing.assert_array_equal(base, same)  # a dict of equal values = the number
    assert base[0].any() and base[1:3].any()  # random weights, loose thresholds: cells of each
    # a strict lane threshold (query score or mask) empties the lanes and leaves the others
    for key, strict in (("map_query_score", 1.1), ("map_mask_threshold", 0.999999)):
        loose = 0.0 if key == "map_query_score" else 0.01
        got = cells(**{key: {lane: strict, **{c: loose for c in other}}})
        assert not got[0].any(), key
        np.testing.assert_array_equal(got[1:], base[1:])
    with pytest.raises(ManifestError, match="missing \\['ped_crossing'\\]"):
        cells(map_mask_threshold={c: 0.5 for c in MAP_THING_CLASSES[:2]})
    with pytest.raises(ManifestError, match="unknown \\['lanes'\\]"):
        cells(map_query_score={**every, "lanes": 0.5})
    with pytest.raises(ManifestError, match="probability in"):
        cells(map_mask_threshold={**{c: 0.5 for c in MAP_THING_CLASSES}, lane: 1.0})
    with pytest.raises(ManifestError, match="a number or"):
        cells(map_query_score="high")


def test_split_threads_only_when_the_manifest_asks(model_copy: Path) -> None:
    _edit_manifest(model_copy, lambda m: m["runtime"].update(overlap_split_threads=False))
    assert set(
        Runtime(
            model_copy, threads=2, overlap=True, provider=SETTINGS_PROVIDER
        ).backend.graph_threads.values()
    ) == {2}
    _edit_manifest(model_copy, lambda m: m["runtime"].update(overlap_split_threads=True))
    assert (
        Runtime(
            model_copy, threads=2, overlap=True, provider=SETTINGS_PROVIDER
        ).backend.graph_threads["planner"]
        == 1
    )
    assert set(
        Runtime(
            model_copy, threads=2, overlap=False, provider=SETTINGS_PROVIDER
        ).backend.graph_threads.values()
    ) == {2}


def test_graph_threads_override_the_thread_count_per_graph() -> None:
    rt = Runtime(threads=2, graph_threads={"map": 1, "planner": 1})
    got = {g: s.get_session_options().intra_op_num_threads for g, s in rt.backend.sessions.items()}
    assert got["map"] == got["planner"] == 1
    assert all(n == 2 for g, n in got.items() if g not in ("map", "planner")), got
    with pytest.raises(ValueError, match="unknown graphs"):
        Runtime(threads=2, graph_threads={"mapformer": 1})
    with pytest.raises(ValueError, match="must be >= 1"):
        Runtime(threads=2, graph_threads={"map": 0})


def test_the_map_output_score_does_not_change_what_motion_attends(
    model_copy: Path, small_world
) -> None:
    from tests.fixtures.models import scene_frames

    frames, calib = scene_frames(small_world, 1)

    def run(**runtime: float) -> tuple[dict, dict]:
        _edit_manifest(model_copy, lambda m: m["runtime"].update(runtime))
        rt = Runtime(model_copy, threads=1, provider=SETTINGS_PROVIDER)
        trace: dict = {}
        _, res = rt.step(rt.new_state(calib), frames[0], include_map=True, trace=trace)
        return res, trace["motion"]["inputs"]

    base, base_in = run(map_query_score=0.3, motion_map_score=0.3)
    out_only, out_in = run(map_query_score=0.0, motion_map_score=0.3)
    np.testing.assert_array_equal(base_in["map_mask"], out_in["map_mask"])
    assert base["forecasts"] == out_only["forecasts"] and base["plan"] == out_only["plan"]
    assert len(out_only["map"]["elements"]) >= len(base["map"]["elements"])
    _, all_in = run(map_query_score=0.3, motion_map_score=0.0)  # motion attends every query
    _, none_in = run(map_query_score=0.3, motion_map_score=1.1)  # and none
    assert all_in["map_mask"].all() and not none_in["map_mask"].any()


def test_overlapped_runtime_gives_the_sequential_results(small_world) -> None:
    # overlap (side thread + per-graph threads of overlap_threads) changes the wall time only
    from tests.fixtures.models import scene_frames
    from uniad.runtime.backend import SIDE_BY_SIDE, overlap_threads

    assert overlap_threads(2) == {g: 1 for g in SIDE_BY_SIDE}
    assert overlap_threads(1) == {g: 1 for g in SIDE_BY_SIDE}
    assert overlap_threads(8) == {g: 4 for g in SIDE_BY_SIDE}
    frames, calib = scene_frames(small_world, 4)
    ovl, seq = Runtime(threads=2, overlap=True), Runtime(threads=2, overlap=False)
    # the bundled manifest asks for split threads (overhead-bound nano graphs)
    assert ovl.backend.graph_threads["map"] == 1 and seq.backend.graph_threads["map"] == 2
    s_o, s_s = ovl.new_state(calib), seq.new_state(calib)
    for fr in frames:
        s_o, a = ovl.step(s_o, fr)
        s_s, b = seq.step(s_s, fr)
        assert [t["id"] for t in a["tracks"]] == [t["id"] for t in b["tracks"]]
        for ta, tb in zip(a["tracks"], b["tracks"], strict=True):
            np.testing.assert_allclose(ta["center"], tb["center"], atol=1e-3)
        np.testing.assert_allclose(a["plan"]["trajectory"], b["plan"]["trajectory"], atol=1e-3)
        assert a["occupancy"]["shape"] == b["occupancy"]["shape"]
    ovl.close()


def test_occupancy_thresholds_can_be_given_per_step(model_copy: Path, small_world) -> None:
    from tests.fixtures.models import scene_frames
    from uniad.metrics.occupancy import decode_occupancy

    frames, calib = scene_frames(small_world, 1)

    def cells(threshold: object) -> np.ndarray:  # (T_o, H, W) bool
        _edit_manifest(model_copy, lambda m: m["runtime"].update(occ_threshold=threshold))
        rt = Runtime(model_copy, threads=1, provider=SETTINGS_PROVIDER)
        _, res = rt.step(rt.new_state(calib), frames[0])
        return decode_occupancy(res["occupancy"])[0] > 0

    base = cells(0.5)
    steps = base.shape[0]
    np.testing.assert_array_equal(cells([0.5] * steps), base)  # a list of equal values = the number
    loose = cells(0.01)
    # a loose first step and a strict second one, the rest as the single number
    got = cells([0.01, 0.999999] + [0.5] * (steps - 2))
    np.testing.assert_array_equal(got[0], loose[0])
    assert not got[1].any() and loose[1].any()
    np.testing.assert_array_equal(got[2:], base[2:])
    with pytest.raises(ManifestError, match=f"one number or {steps}"):
        cells([0.5] * (steps - 1))
    with pytest.raises(ManifestError, match="probabilities in"):
        cells([0.5] * (steps - 1) + [1.0])
    with pytest.raises(ManifestError, match="a number or a list"):
        cells("high")


def test_update_runtime_merges_values_and_their_calibration_record(tmp_path: Path) -> None:
    from uniad.runtime.manifest import update_runtime

    (tmp_path / "manifest.json").write_text(
        json.dumps({"model": {"name": "x"}, "runtime": {"occ_threshold": 0.5, "keep": 1}})
    )
    path = update_runtime(tmp_path, {"occ_threshold": 0.4}, {"occ_calibration": {"keyframes": 3}})
    m = json.loads(path.read_text())
    assert m["model"] == {"name": "x"}
    assert m["runtime"] == {"occ_threshold": 0.4, "keep": 1, "occ_calibration": {"keyframes": 3}}


def test_track_logit_offsets_move_the_scores_the_lifecycle_reads(
    model_copy: Path, small_world
) -> None:
    from tests.fixtures.models import scene_frames

    frames, calib = scene_frames(small_world, 2)

    def run(offset: object) -> list[list[dict]]:  # the tracks of two frames
        def edit(m: dict) -> None:
            m["runtime"].pop("track_logit_offset", None)
            if offset is not None:
                m["runtime"]["track_logit_offset"] = offset

        _edit_manifest(model_copy, edit)
        rt = Runtime(model_copy, threads=1, provider=SETTINGS_PROVIDER)
        state, out = rt.new_state(calib), []
        for f in frames:
            state, res = rt.step(state, f)
            out.append(res["tracks"])
        return out

    plain = run(None)
    assert plain == run({"detection": 0.0, "track": {"car": 0.0}})  # zero = no offset
    assert run({"detection": -30.0}) == [[], []]  # no detection query reaches the birth score
    # every detection query is a sure car: what is born is a car of score 1
    born = run({"detection": {"car": 30.0}})[0]
    assert born and all(t["label"] == "car" and t["score"] == 1.0 for t in born)
    # live tracks never hit again: the second frame reports only tracks born on it
    first, second = run({"track": -30.0})
    assert first == plain[0] and first
    assert not {t["id"] for t in first} & {t["id"] for t in second}
    for bad, match in [
        ({"birth": 1.0}, "must be an object with the keys"),
        (0.5, "must be an object with the keys"),
        ({"detection": {"carr": 1.0}}, r"unknown \['carr'\]"),
        ({"track": "high"}, "a number or"),
        ({"track": float("nan")}, "finite"),
    ]:
        with pytest.raises(ManifestError, match=match):
            run(bad)

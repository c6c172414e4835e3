"""The orchestrator's rules with a torch-free numpy test double of a Backend.

``FakeBackend`` computes every graph output as a simple deterministic numpy function of its
inputs with the shapes of ``uniad.graph_spec`` (it is not the model: the real model is tested
in test_runtime_parity.py). It is built so that the lifecycle has something to do: detection
scores depend on the images (new tracks appear on some frames), a slot's score is carried in
its query and decays by a fixed step per frame (tracks are reported, then missed, then
removed), boxes follow the slots' reference points, and occupancy is a disc around each agent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uniad.conventions import CAMERAS, TRACK_OUTPUT_SCORE, default_rig
from uniad.export.manifest import build_manifest, write_manifest
from uniad.geometry import yaw_to_quat
from uniad.graph_spec import GRAPHS, symbols
from uniad.runtime.orchestrator import Frame, FrameError, Runtime, StreamState
from uniad.wire import rle_decode

T0 = 1_600_000_000_000_000
DECAY = 0.9  # slot logit drop per frame


def _tiny_cfg() -> dict:
    from uniad.model.config import nano

    cfg = nano()
    cfg.track.num_det_queries = 6
    cfg.track.track_capacity = 4
    cfg.map.num_thing_queries = 5
    cfg.bev.bev_h = cfg.bev.bev_w = 20
    return cfg.to_dict()


class FakeBackend:
    """Deterministic numpy stand-in for the seven graphs (see the module docstring)."""

    def __init__(self, cfg: dict) -> None:
        self.s = symbols(cfg)
        self.calls: list[str] = []
        rng = np.random.default_rng(0)
        s = self.s
        self.w_img = rng.standard_normal((18, s["D"])).astype(np.float32)
        self.det_gain = rng.standard_normal((s["Nd"], s["C"])).astype(np.float32) * 3.0
        self.det_xy = rng.uniform(0.2, 0.8, (s["Nd"], 2)).astype(np.float32)
        self.map_q = rng.standard_normal((s["M"], s["D"])).astype(np.float32)
        self.map_logits = rng.standard_normal((s["M"], s["MC"])).astype(np.float32)
        self.map_masks = rng.standard_normal((s["M"], s["Hm"], s["Wm"])).astype(np.float32)

    def run(self, graph: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        self.calls.append(graph)
        return getattr(self, "_" + graph)(**inputs)

    def _bev_encoder(self, images, ego2img, prev_bev, prev_bev_valid, prev2curr, can_bus):
        feat = images.mean(axis=(3, 4)).reshape(-1)  # (18,)
        hw = self.s["H"] * self.s["W"]
        bev = np.tanh(feat @ self.w_img)[None, None].repeat(hw, 1)
        return {"bev": (bev + 0.5 * prev_bev_valid[0] * prev_bev).astype(np.float32)}

    def _track(self, bev, track_query, track_ref, track_mask):
        s = self.s
        d, c, nd, nt = s["D"], s["C"], s["Nd"], s["Nt"]
        m = float(bev.mean())
        det_logits = np.sin(self.det_gain * (1.0 + 5.0 * m)) * 3.0  # (Nd, C), varies per frame
        slot_logits = np.repeat(track_query[0, :, :1], c, 1) - 3.0 * (1 - track_mask[0, :, None])
        cls = np.concatenate([det_logits, slot_logits])[None]
        ref = np.concatenate(
            [np.concatenate([self.det_xy, np.full((nd, 1), 0.6, np.float32)], 1), track_ref[0]]
        )
        xy = (ref[:, :2] - 0.5) * 102.4
        code = np.zeros((nd + nt, 10), np.float32)
        code[:, :2] = xy
        code[:, 2:4] = np.log([1.9, 4.5])
        code[:, 4] = ref[:, 2] * 8.0 - 5.0
        code[:, 5] = np.log(1.6)
        code[:, 7] = 1.0
        qpos = np.zeros((nd + nt, d), np.float32)
        qpos[:nd, 0] = det_logits.max(1)
        qpos[nd:] = track_query[0, :, :d]
        qfeat = np.zeros((nd + nt, d), np.float32)
        qfeat[:nd, 1] = np.arange(nd)
        qfeat[nd:] = track_query[0, :, d:]
        return {
            "cls_logits": cls.astype(np.float32),
            "box_code": code[None],
            "ref_points": ref[None].astype(np.float32),
            "query_feat": qfeat[None],
            "query_pos": qpos[None],
            "sdc_box_code": np.array([[[0, 0, 0.6, 1.5, 0, 0.4, 0, 1, 0, 0]]], np.float32),
            "sdc_query": bev[:, :1, :].copy(),
        }

    def _track_update(self, query_feat, query_pos, track_mask, memory, memory_mask):
        qpos = query_pos.copy()
        qpos[..., 0] -= DECAY
        agent = query_feat + (memory * memory_mask[..., None]).sum(2)
        return {
            "agent_queries": agent.astype(np.float32),
            "next_track_query": np.concatenate([qpos, query_feat], -1).astype(np.float32),
            "memory_entry": query_feat.copy(),
        }

    def _map(self, bev):
        s = self.s
        boxes = np.tile(np.array([0.5, 0.5, 0.1, 0.2], np.float32), (s["M"], 1))
        return {
            "map_queries": self.map_q[None],
            "map_cls_logits": self.map_logits[None],
            "map_boxes": boxes[None],
            "map_thing_masks": self.map_masks[None],
            "map_stuff_masks": np.ones((1, s["S"], s["Hm"], s["Wm"]), np.float32),
        }

    def _motion(self, bev, agent_queries, agent_boxes, agent_labels, agent_mask, sdc_query,
                sdc_box, map_queries, map_boxes, map_mask):  # fmt: skip
        s = self.s
        k, t, na = s["K"], s["T"], s["Na"]
        steps = np.arange(1, t + 1, dtype=np.float32) * 0.5
        traj = np.zeros((na + 1, k, t, 5), np.float32)
        for m in range(k):
            traj[:na, m, :, 0] = agent_boxes[0, :, 0:1] + (m + 1) * steps
            traj[:na, m, :, 1] = agent_boxes[0, :, 1:2]
        logits = np.tile(np.arange(k, dtype=np.float32), (na + 1, 1))
        mq = np.zeros((na + 1, k, s["D"]), np.float32)
        mq[:na] = agent_queries[0, :, None, :]
        mq[na] = sdc_query[0, 0]
        return {"traj": traj[None], "traj_logits": logits[None], "motion_queries": mq[None]}

    def _occ(self, bev, agent_queries, motion_queries, agent_boxes, agent_mask):
        s = self.s
        h, w = s["H"], s["W"]
        xs = (np.arange(w) + 0.5) / w * 102.4 - 51.2
        ys = (np.arange(h) + 0.5) / h * 102.4 - 51.2
        gx, gy = np.meshgrid(xs, ys)
        d = np.hypot(
            gx[None] - agent_boxes[0, :, 0, None, None], gy[None] - agent_boxes[0, :, 1, None, None]
        )
        logits = np.repeat((8.0 - d)[:, None], s["To"], 1)
        return {"occ_logits": logits[None].astype(np.float32)}

    def _planner(self, bev, sdc_query, sdc_motion_queries, command):
        tp = self.s["Tp"]
        steps = np.arange(1, tp + 1, dtype=np.float32)
        plan = np.stack([2.0 * steps, (int(command[0]) - 1) * 0.5 * steps], -1)
        return {"plan": plan[None].astype(np.float32)}


@pytest.fixture(scope="module")
def fake_models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A manifest for the fake config; the graph files are placeholders the fake never reads."""
    d = tmp_path_factory.mktemp("fake_model")
    files = {}
    for g in GRAPHS:
        (d / f"{g}.onnx").write_bytes(f"placeholder for {g}".encode())
        files[g] = f"{g}.onnx"
    write_manifest(d, build_manifest(d, _tiny_cfg(), files, exporter="test double"))
    return d


@pytest.fixture()
def runtime(fake_models_dir: Path) -> Runtime:
    # sequential, so that the order of the graph calls is the one tested below
    return Runtime(fake_models_dir, backend=FakeBackend(_tiny_cfg()), overlap=False)


def _frame(i: int, scene: str = "scene-a", ts: int | None = None, **kw) -> Frame:
    rng = np.random.default_rng(100 + i)
    images = {c: rng.integers(0, 255, (36, 64, 3), dtype=np.uint8) for c in CAMERAS}
    return Frame(
        images=images,
        timestamp_us=T0 + i * 500_000 if ts is None else ts,
        command="straight",
        ego_translation=[2.5 * i, 0.0, 0.0],
        ego_rotation=yaw_to_quat(0.0),
        scene=scene,
        **kw,
    )


def _calib() -> dict:
    return {k: v.to_json() for k, v in default_rig((64, 36)).items()}


def test_stream_runs_graphs_in_order_and_result_has_the_schema(runtime: Runtime) -> None:
    state = runtime.new_state(_calib())
    ids_seen: dict[int, int] = {}
    n_reported = 0
    for i in range(12):
        runtime.backend.calls.clear()
        state, res = runtime.step(state, _frame(i), include_map=True)
        assert runtime.backend.calls == list(GRAPHS)
        assert res["frame_index"] == i and res["timestamp"] == T0 + i * 500_000
        assert res["model"]["name"] == "uniad-nano"
        assert set(res["timing_ms"]) >= set(GRAPHS) | {"total", "preprocess", "optimizer"}
        for t in res["tracks"]:
            assert t["score"] >= TRACK_OUTPUT_SCORE
            assert len(t["center"]) == 3 and len(t["size"]) == 3 and len(t["velocity"]) == 2
            ids_seen.setdefault(t["id"], i)
        n_reported += len(res["tracks"])
        assert [f["track_id"] for f in res["forecasts"]] == sorted(t["id"] for t in res["tracks"])
        for f in res["forecasts"]:
            assert len(f["modes"]) == 6
            assert abs(sum(m["probability"] for m in f["modes"]) - 1.0) < 1e-6
            assert np.asarray(f["modes"][0]["trajectory"]).shape == (12, 2)
        occ = res["occupancy"]
        assert occ["encoding"] == "rle" and occ["shape"] == [5, 20, 20]
        mask = rle_decode(occ["data"], occ["shape"])
        assert mask.any() == bool(res["tracks"])  # a disc around every reported agent
        assert np.asarray(res["plan"]["trajectory"]).shape == (6, 2)
        assert np.asarray(res["plan"]["trajectory_raw"]).shape == (6, 2)
        assert set(res["map"]["masks"]) == {"lane_divider", "road_boundary", "ped_crossing",
                                            "drivable_area"}  # fmt: skip
    assert n_reported > 0 and len(ids_seen) >= 2  # tracks were born on more than one frame
    assert state.frame_index == 12 and state.scene == "scene-a"


def test_track_ids_persist_and_slots_follow_ego_motion(runtime: Runtime) -> None:
    state = runtime.new_state(_calib())
    state, res0 = runtime.step(state, _frame(0))
    assert res0["tracks"], "the double must give tracks on frame 0"
    centres = {t["id"]: np.array(t["center"][:2]) for t in res0["tracks"]}
    state, res1 = runtime.step(state, _frame(1))  # ego moved 2.5 m forward (+x)
    c1 = {t["id"]: np.array(t["center"][:2]) for t in res1["tracks"]}
    common = set(centres) & set(c1)
    assert common, "a track must survive one frame"
    for tid in common:  # static in the world -> 2.5 m closer in the new ego frame
        np.testing.assert_allclose(c1[tid], centres[tid] - [2.5, 0.0], atol=1e-3)


class MovingFakeBackend(FakeBackend):
    """The double with every box moving at 3 m/s along +x of its frame."""

    def _track(self, bev, track_query, track_ref, track_mask):
        out = super()._track(bev, track_query, track_ref, track_mask)
        out["box_code"][0, :, 8] = 3.0
        return out


@pytest.mark.parametrize("velocity_update", [True, None])
def test_slots_move_by_their_velocity_when_the_model_was_trained_so(
    tmp_path: Path, velocity_update: bool | None
) -> None:
    cfg = _tiny_cfg()
    if velocity_update is None:  # a manifest written before the option existed
        del cfg["track"]["velocity_update"]
    files = {}
    for g in GRAPHS:
        (tmp_path / f"{g}.onnx").write_bytes(b"placeholder")
        files[g] = f"{g}.onnx"
    write_manifest(tmp_path, build_manifest(tmp_path, cfg, files, exporter="test double"))
    rt = Runtime(tmp_path, backend=MovingFakeBackend(_tiny_cfg()), overlap=False)
    assert rt.velocity_update is bool(velocity_update)
    state = rt.new_state(_calib())
    state, res0 = rt.step(state, _frame(0))
    centres = {t["id"]: np.array(t["center"][:2]) for t in res0["tracks"]}
    state, res1 = rt.step(state, _frame(1))  # 0.5 s later, ego 2.5 m further along +x
    c1 = {t["id"]: np.array(t["center"][:2]) for t in res1["tracks"]}
    common = set(centres) & set(c1)
    assert common
    moved = 3.0 * 0.5 if velocity_update else 0.0
    for tid in common:
        np.testing.assert_allclose(c1[tid], centres[tid] + [moved - 2.5, 0.0], atol=1e-3)


def test_results_do_not_depend_on_include_flags_and_omitted_keys_are_none(runtime: Runtime) -> None:
    s0 = runtime.new_state(_calib())
    sa, ra = runtime.step(s0, _frame(0), include_map=True, include_occupancy=True)
    sb, rb = runtime.step(s0, _frame(0), include_map=False, include_occupancy=False)
    assert sa == sb
    assert rb["map"] is None and rb["occupancy"] is None
    assert ra["tracks"] == rb["tracks"] and ra["plan"] == rb["plan"]


def test_reset_rules(runtime: Runtime) -> None:
    state = runtime.new_state(_calib())
    for i in range(3):
        state, res = runtime.step(state, _frame(i))
        assert not res["reset"]
    assert state.track_mask.any()
    next_id = state.next_track_id

    s_scene, r = runtime.step(state, _frame(3, scene="scene-b"))
    assert r["reset_reason"] == "scene_change" and s_scene.scene == "scene-b"
    s_gap, r = runtime.step(state, _frame(3, ts=T0 + 2 * 500_000 + 5_500_000))
    assert r["reset_reason"] == "time_gap"
    s_req, r = runtime.step(state, _frame(3, reset=True))
    assert r["reset_reason"] == "requested"
    s_back, r = runtime.step(state, _frame(0, reset=True))  # backwards is fine with reset
    assert r["reset_reason"] == "requested"
    s_ok, r = runtime.step(state, _frame(3, ts=T0 + 2 * 500_000 + 5_000_000))  # exactly 5 s
    assert r["reset_reason"] is None
    # after a reset no old track survives, ids keep counting
    for s in (s_scene, s_gap, s_req, s_back):
        assert s.track_ids[s.track_mask].min(initial=next_id) >= next_id
        assert s.frame_index == 4


@pytest.mark.parametrize(
    "change, code",
    [
        (lambda f: f.images.pop("CAM_BACK"), "missing_camera"),
        (lambda f: f.images.__setitem__("CAM_ROOF", f.images["CAM_FRONT"]), "unknown_camera"),
        (lambda f: f.images.__setitem__("CAM_FRONT", np.zeros((36, 64), np.uint8)), "bad_image"),
        (lambda f: f.images.__setitem__("CAM_FRONT", np.zeros((36, 64, 3), np.float32)), "bad_image"),
        (lambda f: setattr(f, "ego_translation", [0.0, np.nan, 0.0]), "bad_pose"),
        (lambda f: setattr(f, "ego_rotation", [0.0, 0.0, 0.0, 0.0]), "bad_pose"),
        (lambda f: setattr(f, "ego_rotation", [1.0, 0.0, 0.0]), "bad_pose"),
        (lambda f: setattr(f, "command", "forward"), "bad_command"),
        (lambda f: setattr(f, "timestamp_us", 1.5), "bad_timestamp"),
        (lambda f: setattr(f, "timestamp_us", T0 + 500_000), "non_monotonic_timestamp"),
        (lambda f: setattr(f, "timestamp_us", T0 + 1_000_000), "non_monotonic_timestamp"),
        (
            lambda f: setattr(
                f, "calibration", {**_calib(), "CAM_FRONT": {**_calib()["CAM_FRONT"], "intrinsic": [[np.inf, 0, 1], [0, 1, 1], [0, 0, 1]]}}
            ),
            "bad_calibration",
        ),
    ],
)  # fmt: skip
def test_rejected_frame_leaves_state_untouched(runtime: Runtime, change, code: str) -> None:
    state = runtime.new_state(_calib())
    for i in range(3):
        state, _ = runtime.step(state, _frame(i))
    before = state.to_bytes()
    snapshot = state.copy()
    f = _frame(3)
    change(f)
    with pytest.raises(FrameError) as e:
        runtime.step(state, f)
    assert e.value.code == code
    assert state == snapshot and state.to_bytes() == before


def test_missing_calibration_and_inline_calibration(runtime: Runtime) -> None:
    state = runtime.new_state()
    with pytest.raises(FrameError) as e:
        runtime.step(state, _frame(0))
    assert e.value.code == "missing_calibration"
    state2, _ = runtime.step(state, _frame(0, calibration=_calib()))
    assert state.calibration is None and state2.calibration is not None


def test_any_image_size_scales_intrinsics(runtime: Runtime) -> None:
    """The same scene sent at 64x36 and at 128x72 (intrinsics for the size sent) feeds the
    same projection matrices to the BEV encoder."""
    trace_a: dict = {}
    trace_b: dict = {}
    s = runtime.new_state(_calib())
    runtime.step(s, _frame(0), trace=trace_a)
    big = _frame(0)
    big.images = {c: np.repeat(np.repeat(v, 2, 0), 2, 1) for c, v in big.images.items()}
    big.calibration = {k: v.to_json() for k, v in default_rig((128, 72)).items()}
    runtime.step(s, big, trace=trace_b)
    np.testing.assert_allclose(
        trace_a["bev_encoder"]["inputs"]["ego2img"],
        trace_b["bev_encoder"]["inputs"]["ego2img"],
        rtol=1e-6,
    )
    assert trace_a["bev_encoder"]["inputs"]["images"].shape == (1, 6, 3, 128, 224)


def test_first_frame_uses_prev_bev_valid_zero(runtime: Runtime) -> None:
    trace: dict = {}
    s = runtime.new_state(_calib())
    s, _ = runtime.step(s, _frame(0), trace=trace)
    assert trace["bev_encoder"]["inputs"]["prev_bev_valid"].tolist() == [0.0]
    assert not trace["bev_encoder"]["inputs"]["prev_bev"].any()
    np.testing.assert_array_equal(trace["bev_encoder"]["inputs"]["prev2curr"][0], np.eye(4))
    s, _ = runtime.step(s, _frame(1), trace=trace)
    assert trace["bev_encoder"]["inputs"]["prev_bev_valid"].tolist() == [1.0]
    np.testing.assert_allclose(
        trace["bev_encoder"]["inputs"]["prev2curr"][0, 0, 3], -2.5, atol=1e-6
    )


def test_snapshot_round_trip_continues_identically(runtime: Runtime) -> None:
    def strip(r: dict) -> dict:
        return {k: v for k, v in r.items() if k != "timing_ms"}

    s = runtime.new_state(_calib())
    straight = []
    for i in range(8):
        s, r = runtime.step(s, _frame(i))
        straight.append(strip(r))
    s = runtime.new_state(_calib())
    for i in range(4):
        s, _ = runtime.step(s, _frame(i))
    s = StreamState.from_bytes(s.to_bytes())
    for i in range(4, 8):
        s, r = runtime.step(s, _frame(i))
        assert strip(r) == straight[i]


def test_state_of_another_model_is_rejected(runtime: Runtime) -> None:
    s = runtime.new_state(_calib())
    s.model = "uniad-base"
    with pytest.raises(FrameError) as e:
        runtime.step(s, _frame(0))
    assert e.value.code == "bad_state"


def test_overlapping_graphs_gives_the_sequential_results(fake_models_dir: Path) -> None:
    seq = Runtime(fake_models_dir, backend=FakeBackend(_tiny_cfg()), overlap=False)
    par = Runtime(fake_models_dir, backend=FakeBackend(_tiny_cfg()), overlap=True)
    s_state, p_state = seq.new_state(_calib()), par.new_state(_calib())
    try:
        for i in range(8):
            par.backend.calls.clear()
            s_state, s_res = seq.step(s_state, _frame(i), include_map=True)
            p_state, p_res = par.step(p_state, _frame(i), include_map=True)
            assert sorted(par.backend.calls) == sorted(GRAPHS)  # each graph once
            assert par.backend.calls[0] == "bev_encoder"
            assert {k: v for k, v in p_res.items() if k != "timing_ms"} == {
                k: v for k, v in s_res.items() if k != "timing_ms"
            }
            assert set(p_res["timing_ms"]) == set(s_res["timing_ms"])
        assert p_state.to_bytes() == s_state.to_bytes()
    finally:
        par.close()


def test_a_rig_seeing_more_cells_than_the_graph_computes_is_rejected(
    tmp_path: Path,
) -> None:
    from uniad.geometry import bev_cells_seen, ego2img

    cfg = _tiny_cfg()
    hi, wi = cfg["image_size_hw"]
    rig = default_rig((wi, hi))
    e2i = np.stack([ego2img(np.asarray(rig[c].intrinsic), _s2e(rig[c])) for c in CAMERAS])
    rt0 = Runtime(_models_dir(tmp_path / "a", cfg), backend=FakeBackend(cfg), overlap=False)
    seen = bev_cells_seen(
        e2i, rt0.grid, tuple(cfg["bev"]["z_range"]), cfg["bev"]["num_points_in_pillar"], (hi, wi)
    )
    cfg["bev"]["sca_max_queries"] = int(seen.max())  # the default rig just fits
    rt = Runtime(_models_dir(tmp_path / "b", cfg), backend=FakeBackend(cfg), overlap=False)
    state = rt.new_state(_calib())
    state, _ = rt.step(state, _frame(0))  # fits
    wide = {k: dict(v) for k, v in _calib().items()}
    for v in wide.values():  # a third of the focal length: three times the field of view
        k = np.asarray(v["intrinsic"], dtype=np.float64)
        k[0, 0] /= 3.0
        k[1, 1] /= 3.0
        v["intrinsic"] = k.tolist()
    with pytest.raises(FrameError, match="sca_max_queries") as e:
        rt.step(state, _frame(1, calibration=wide))
    assert e.value.code == "bad_calibration"
    state2, _ = rt.step(state, _frame(1))  # the stream goes on with its own rig
    assert state2.frame_index == 2


def _s2e(cam) -> np.ndarray:
    from uniad.geometry import transform

    return transform(list(cam.translation), list(cam.rotation))


def _models_dir(d: Path, cfg: dict) -> Path:
    d.mkdir(parents=True)
    files = {}
    for g in GRAPHS:
        (d / f"{g}.onnx").write_bytes(f"placeholder for {g}".encode())
        files[g] = f"{g}.onnx"
    write_manifest(d, build_manifest(d, cfg, files, exporter="test double"))
    return d

"""The official-conventions path of the runtime, end to end on a small model: an export with
``conventions = "official"`` (nano-sized, random weights), ``uniad trace`` on a generated
dataroot, and every traced input against its formula, the served BEV against torch eager."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uniad.geometry import invert, transform
from uniad.official import (
    IMAGE_MEAN_BGR,
    bev_alignment,
    can_bus_delta,
    can_bus_raw,
    lidar2ego_matrix,
    lidar2img,
    motion_signals_step,
    resize_scale,
)

RESIZE_HW = (120, 224)  # official_small (tests/fixtures/official.py): padded to 128 x 224


@pytest.fixture(scope="module")
def traced(official_small, small_world, tmp_path_factory):
    from uniad.metrics.trace import trace

    out = tmp_path_factory.mktemp("trace") / "trace.npz"
    trace(official_small[0], small_world, "scene-0000", 3, out, start=1, progress=False)
    return np.load(out)


def test_trace_writes_the_official_keys(traced, official_small):
    assert tuple(official_small[1].config.image_resize_hw) == RESIZE_HW
    for k in range(3):
        p = f"f{k}/"
        assert traced[p + "in/lidar2img"].shape == (6, 4, 4)
        assert traced[p + "in/can_bus_model"].shape == (18,)
        for lvl, hw in enumerate([(16, 28)]):
            assert traced[p + f"img_feat_l{lvl}"].shape == (6, 64, *hw)
            assert traced[p + f"img_feat_l{lvl}_std"].shape == (6, 64)
        assert traced[p + "bev_embed"].shape == (2500, 64)
    assert tuple(traced["meta/image_hw"]) == RESIZE_HW


def test_traced_inputs_follow_the_official_formulas(traced, small_world):
    from uniad.dataset import NuScenesDataset

    ds = NuScenesDataset(small_world)
    tokens = ds.scene_samples("scene-0000")[1:4]
    stored = _stored_rotations(small_world)
    l2e = transform([0.9, 0.0, 1.8], [0.7071067811865476, 0.0, 0.0, -0.7071067811865476])
    prev_pose = prev_vel = None
    prev_ts = 0
    prev_pos, prev_ang = np.zeros(3), 0.0
    for k, tok in enumerate(tokens):
        s = ds.load(tok, with_images=False, with_rasters=False)
        want = [
            resize_scale((128, 224), RESIZE_HW) @ lidar2img(s.intrinsics[c], s.sensor2ego[c], l2e)
            for c in range(6)
        ]
        got = traced[f"f{k}/in/lidar2img"]
        assert np.allclose(got, np.stack(want), rtol=1e-6, atol=1e-6 * np.abs(got).max())
        e2g = np.asarray(s.ego2global)
        dt = (s.timestamp_us - prev_ts) / 1e6
        sig = motion_signals_step(e2g, prev_pose, dt, prev_vel)
        raw = can_bus_raw(
            e2g[:3, 3], stored[tok], sig["velocity"], sig["acceleration"], sig["rotation_rate"]
        )  # the pose's quaternion as ego_pose.json stores it, sign included
        can, prev_pos, prev_ang = can_bus_delta(raw, prev_pos, prev_ang)
        assert np.allclose(traced[f"f{k}/in/can_bus_model"], can, atol=1e-9)
        if k == 0:  # the stream's first frame keeps the absolute position (official quirk)
            assert np.allclose(traced["f0/in/can_bus_model"][0:3], e2g[:3, 3])
        prev_vel = sig["velocity"] if prev_pose is not None else None
        prev_pose, prev_ts = e2g, s.timestamp_us


def _stored_rotations(root) -> dict[str, list[float]]:
    """sample token -> the LIDAR_TOP (else CAM_FRONT) ego pose rotation as the json stores it."""
    import json
    from pathlib import Path

    tables = {
        n: json.loads(next(Path(root).glob(f"v1.0-*/{n}.json")).read_text())
        for n in ("sample_data", "ego_pose")
    }
    poses = {e["token"]: e["rotation"] for e in tables["ego_pose"]}
    out: dict[str, list[float]] = {}
    for channel in ("CAM_FRONT", "LIDAR_TOP"):  # LIDAR_TOP wins where a sample has one
        for sd in tables["sample_data"]:
            if sd["is_key_frame"] and sd.get("channel", sd["filename"].split("/")[1]) == channel:
                out[sd["sample_token"]] = poses[sd["ego_pose_token"]]
    return out


def test_can_bus_carries_the_quaternion_as_sent_sign_included(official_small, small_world):
    """The official ``can_bus`` holds the pose's quaternion values (``can_bus[3:7]``), so q and
    -q (one rotation) give different inputs: a frame's ``ego_pose.rotation`` goes in as sent, and
    a frame built from a dataroot sends the stored one (official ``ego_pose`` record)."""
    from uniad.dataset import NuScenesDataset
    from uniad.frame import sample_frame
    from uniad.metrics.trace import official_frames
    from uniad.runtime.orchestrator import Runtime

    rt = Runtime(official_small[0], provider="cpu", precision="fp32")
    ds = NuScenesDataset(small_world)
    ((tok, frame, calib, _),) = official_frames(ds, "scene-0000", 0, 1, rt.lidar2ego)
    q = np.asarray(_stored_rotations(small_world)[tok], np.float64)
    assert np.array_equal(frame.ego_rotation, q)
    assert np.array_equal(sample_frame(ds.load(tok, with_rasters=False)).ego_rotation, q)
    state = rt.new_state(calib)
    for sign in (1.0, -1.0):
        frame.ego_rotation = sign * q
        p = rt.prepare(state, frame)
        assert np.array_equal(p.can_bus[3:7], sign * q)


def test_served_bev_equals_torch_eager(official_small, traced, small_world):
    """The exported official bev_encoder on the runtime's inputs equals the PyTorch model; the
    images are BGR minus the caffe means, padded with zeros at the bottom."""
    from uniad.dataset import NuScenesDataset
    from uniad.metrics.trace import official_frames
    from uniad.runtime.orchestrator import Runtime

    models, model = official_small
    rt = Runtime(models, provider="cpu", precision="fp32")
    ds = NuScenesDataset(small_world)
    tok, frame, calib, l2e = official_frames(ds, "scene-0000", 1, 1, rt.lidar2ego)[0]
    tr: dict = {}
    rt.step(rt.new_state(calib), frame, trace=tr)
    ins = tr["bev_encoder"]["inputs"]
    img = ins["images"][0]
    assert np.all(img[:, :, RESIZE_HW[0] :, :] == 0)  # padding rows
    bgr = frame.images["CAM_FRONT"][..., ::-1].astype(np.float32)
    import cv2

    want = cv2.resize(bgr, (RESIZE_HW[1], RESIZE_HW[0]), interpolation=cv2.INTER_LINEAR)
    want = (want - np.asarray(IMAGE_MEAN_BGR, np.float32)).transpose(2, 0, 1)
    assert np.allclose(img[0, :, : RESIZE_HW[0]], want, atol=1e-4)
    with torch.no_grad():
        feats = model.image_encoder(torch.from_numpy(ins["images"]))
        bev = model.bev_encoder(
            feats, torch.from_numpy(ins["lidar2img"]), torch.from_numpy(ins["prev_bev"]),
            torch.from_numpy(ins["prev_bev_valid"]), None, torch.from_numpy(ins["can_bus"]),
            bev_shift=torch.from_numpy(ins["bev_shift"]),
        )  # fmt: skip
    got = tr["bev_encoder"]["outputs"]["bev"]
    assert np.abs(got - bev.numpy()).max() <= 1e-4 * np.abs(bev.numpy()).max()
    want_align = bev_alignment(tr["prepare"]["outputs"]["can_bus"], 102.4 / 50, (50, 50))
    assert np.allclose(ins["bev_shift"][0], want_align.astype(np.float32))


def test_official_state_survives_a_snapshot(official_small, small_world):
    from uniad.dataset import NuScenesDataset
    from uniad.metrics.trace import official_frames
    from uniad.runtime.orchestrator import Runtime

    rt = Runtime(official_small[0], provider="cpu", precision="fp32")
    ds = NuScenesDataset(small_world)
    frames = official_frames(ds, "scene-0000", 0, 3, rt.lidar2ego)
    state = rt.new_state(frames[0][2])
    state, _ = rt.step(state, frames[0][1])
    state, _ = rt.step(state, frames[1][1])
    restored = rt.load_state(state.to_bytes())
    assert restored == state and restored.official_prev[7] == 1.0
    a, r1 = rt.step(state, frames[2][1])
    b, r2 = rt.step(restored, frames[2][1])
    assert a == b


def test_lidar_extrinsic_comes_from_the_manifest(official_small):
    from uniad.runtime.orchestrator import Runtime

    rt = Runtime(official_small[0], provider="cpu")
    assert rt.official
    assert np.allclose(
        rt.lidar2ego, transform([0.9, 0, 1.8], [0.7071067811865476, 0, 0, -0.7071067811865476])
    )
    assert not np.allclose(rt.lidar2ego, lidar2ego_matrix())
    assert np.allclose(invert(rt.lidar2ego) @ rt.lidar2ego, np.eye(4))

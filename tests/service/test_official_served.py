"""Served over HTTP, an official-conventions model's results are its traced LiDAR-frame
outputs transformed to the ego frame (runtime.official_frame), frame by frame."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
import pytest

from uniad.clients.http_client import HttpClient
from uniad.conventions import CLASSES
from uniad.geometry import transform
from uniad.official_planning import official_occ_grid
from uniad.runtime.official_frame import boxes_to_ego, raster_to_ego
from uniad.wire import rle_decode

FRAMES = 3
#: a stream's own LiDAR extrinsic, not the model's (manifest) one
LIDAR = {"translation": [0.95, 0.02, 1.85], "rotation": [0.7, 0.01, -0.01, -0.71]}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def official_runtime(official_small) -> Any:
    from uniad.runtime.orchestrator import Runtime

    return Runtime(official_small[0], provider="cpu", precision="fp32", threads=2)


@pytest.fixture(scope="module")
def official_service(official_runtime) -> Iterator[Any]:
    from uniad.service.server import Service
    from uniad.service.settings import Settings

    settings = Settings(
        port=0,
        zenoh_listen=[f"tcp/127.0.0.1:{_free_port()}"],
        max_concurrent_streams=2,
        log_level="warning",
    )
    svc = Service(settings, runtime=official_runtime).start()
    try:
        yield svc
    finally:
        svc.stop()


def _png(img: np.ndarray) -> bytes:
    """RGB (H, W, 3) uint8 -> PNG bytes (lossless: the service decodes the same pixels)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    assert ok
    return buf.tobytes()


def test_served_results_are_the_traced_ones_in_the_ego_frame(
    official_runtime, official_service, small_world
) -> None:
    from uniad.dataset import NuScenesDataset
    from uniad.metrics.trace import official_frames

    rt = official_runtime
    frames = official_frames(NuScenesDataset(small_world), "scene-0000", 0, FRAMES, rt.lidar2ego)
    state = rt.new_state(frames[0][2], LIDAR)
    l2e = rt.lidar2ego_of(state)
    q = np.asarray(LIDAR["rotation"]) / np.linalg.norm(LIDAR["rotation"])
    assert np.allclose(l2e, transform(LIDAR["translation"], q.tolist()))
    seen = lanes = 0
    with HttpClient(official_service.url, "official") as c:
        c.register_stream(frames[0][2], LIDAR)
        for k, (_, frame, calib, _) in enumerate(frames):
            tr: dict = {}
            state, direct = rt.step(state, frame, trace=tr, include_map=True)
            meta = {
                "timestamp": frame.timestamp_us,
                "command": frame.command,
                "ego_pose": {
                    "translation": [float(v) for v in frame.ego_translation],
                    "rotation": [float(v) for v in frame.ego_rotation],
                },
                "scene": frame.scene,
                "cameras": calib,
                "include_map": True,
            }
            served = c.send_frame({cam: _png(im) for cam, im in frame.images.items()}, meta)
            assert served["frame_index"] == k
            # tracks: the official tracker's reported tracks, LiDAR -> ego
            heads = tr["official_heads"]["outputs"]
            kept = tr["tracker"]["outputs"]  # kept order: the motion rows
            # forecasts: the official offsets plus the box centre, LiDAR -> ego, by track id
            n = len(kept["kept_track_ids"])
            traj = heads["motion/traj"][:n, :, :, :2].astype(np.float64)
            xy = traj + kept["kept_boxes_3d"][:, None, None, :2].astype(np.float64)
            xy_ego = xy @ l2e[:2, :2].T + l2e[:2, 3]
            order = np.argsort(kept["kept_track_ids"], kind="stable")
            fc = served["forecasts"]
            assert [f["track_id"] for f in fc] == [int(i) for i in kept["kept_track_ids"][order]]
            if n:
                got_xy = np.array([[m["trajectory"] for m in f["modes"]] for f in fc])
                np.testing.assert_allclose(got_xy, xy_ego[order], atol=1e-4)
                probs = np.array([[m["probability"] for m in f["modes"]] for f in fc])
                np.testing.assert_allclose(
                    probs, np.exp(heads["motion/traj_scores"][:n][order]), atol=1e-5
                )
            # occupancy: seg_out on the +-50 m grid, resampled into the ego frame
            seg = heads["occ/seg_out"][0, :, 0] != 0
            grid = official_occ_grid(seg.shape[2], seg.shape[1])
            occ = served["occupancy"]
            assert occ["range_m"] == [[-50.0, 50.0], [-50.0, 50.0]]
            got_occ = rle_decode(occ["data"], occ["shape"]).astype(bool)
            np.testing.assert_array_equal(got_occ, raster_to_ego(seg, grid, l2e))
            # plan: the official waypoints (positions of the LiDAR origin), LiDAR -> ego
            for key, name in (
                ("plan/sdc_traj", "trajectory"),
                ("plan/sdc_traj_raw", "trajectory_raw"),
            ):
                want_plan = heads[key][0].astype(np.float64) @ l2e[:2, :2].T + l2e[:2, 3]
                np.testing.assert_allclose(served["plan"][name], want_plan, atol=1e-5)
            # map: the drivable area, LiDAR BEV grid -> ego
            mp = served["map"]
            drivable = rle_decode(mp["masks"]["drivable_area"], mp["shape"]).astype(bool)
            np.testing.assert_array_equal(
                drivable, raster_to_ego(heads["seg/drivable"], rt.grid, l2e)
            )
            # and the lanes per class (official order 0 divider, 1 crossing, 2 contours)
            for cls, name in enumerate(("lane_divider", "ped_crossing", "road_boundary")):
                lane = rle_decode(mp["masks"][name], mp["shape"]).astype(bool)
                want_lane = raster_to_ego(heads["seg/lane"][cls] != 0, rt.grid, l2e)
                np.testing.assert_array_equal(lane, want_lane, err_msg=name)
                lanes += int(want_lane.sum())
            # (the trace keeps the official order, highest score first; the API orders by id)
            out = tr["tracker"]["outputs"]
            by_id = np.argsort(out["kept_track_ids"], kind="stable")
            out = {k: np.asarray(v)[by_id] for k, v in out.items() if k.startswith("kept_")}
            want = boxes_to_ego(out["kept_boxes_3d"], l2e)
            got = served["tracks"]
            assert [t["id"] for t in got] == [int(i) for i in out["kept_track_ids"]]
            assert [t["label"] for t in got] == [CLASSES[int(i)] for i in out["kept_labels_3d"]]
            seen += len(got)
            if got:
                centre = np.array([t["center"] for t in got])
                size = np.array([t["size"] for t in got])
                yaw = np.array([t["yaw"] for t in got])
                vel = np.array([t["velocity"] for t in got])
                np.testing.assert_allclose(centre, want[:, 0:3], atol=1e-4)
                np.testing.assert_allclose(size, want[:, 3:6], atol=1e-4)
                np.testing.assert_allclose(np.cos(yaw - want[:, 6]), 1.0, atol=1e-8)
                np.testing.assert_allclose(vel, want[:, 7:9], atol=1e-4)
                # and not the LiDAR-frame boxes themselves
                assert not np.allclose(centre, out["kept_boxes_3d"][:, 0:3], atol=0.5)
            for key in ("tracks", "forecasts", "occupancy", "map", "plan"):
                assert served[key] == direct[key], key
    assert seen > 0  # the random-weight model reports tracks: the boxes were compared
    assert lanes > 0  # and its map has lanes

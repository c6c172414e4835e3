"""uniad.frame: the frames and calibration of dataset samples, and a stream over scenes."""

from __future__ import annotations

import numpy as np

from uniad.conventions import CAMERAS
from uniad.frame import pose_json, sample_calibration, sample_frame, scene_frames
from uniad.geometry import matrix_to_quat, yaw_to_quat


class _Sample:
    def __init__(self, scene: int, k: int, rig: float) -> None:
        self.intrinsics = [np.eye(3) * rig for _ in range(6)]
        self.sensor2ego = [np.eye(4) for _ in range(6)]
        self.images = [np.zeros((2, 2, 3), np.uint8) for _ in range(6)]
        self.timestamp_us = 1_000_000 * k  # every scene starts at the same time
        self.command = 2
        self.ego2global = np.eye(4)


class _Dataset:
    """Scenes of 3 keyframes; scene ``s1`` has another rig."""

    def __init__(self, names: list[str]) -> None:
        self.names = names

    def scene_names(self) -> list[str]:
        return list(self.names)

    def scene_samples(self, name: str) -> list[tuple[str, int]]:
        return [(name, k) for k in range(3)]

    def load(self, token: tuple[str, int]) -> _Sample:
        name, k = token
        return _Sample(self.names.index(name), k, 2.0 if name == "s1" else 1.0)


def test_frames_go_on_into_the_next_scenes_as_one_stream() -> None:
    ds = _Dataset(["s0", "s1", "s2"])
    cal, frames = scene_frames(ds, "s1", 8, continue_scenes=True)
    assert [f.scene for f in frames] == ["s1"] * 3 + ["s2"] * 3 + ["s0"] * 2
    assert cal["CAM_FRONT"]["intrinsic"][0][0] == 2.0  # the first scene's rig
    assert not any(f.reset for f in frames)  # scene changes reset the stream by themselves
    # the rig changes at s2 (inline, once), not again at s0 (the same as s2's)
    inline = [i for i, f in enumerate(frames) if f.calibration is not None]
    assert inline == [3] and frames[3].calibration["CAM_FRONT"]["intrinsic"][0][0] == 1.0
    # without continuing: the scene's keyframes only
    assert len(scene_frames(ds, "s1", 8)[1]) == 3
    # one scene: it follows itself, so the repeat asks for a reset (time goes back)
    _, again = scene_frames(_Dataset(["s0"]), "s0", 5, continue_scenes=True)
    assert [f.reset for f in again] == [False, False, False, True, False]


def test_a_sample_becomes_the_frame_and_calibration_the_runtime_takes() -> None:
    s = _Sample(0, 3, 1.5)
    s.scene_name = "s0"
    s.ego2global = np.eye(4)
    s.ego2global[:3, 3] = [10.0, -2.0, 0.5]
    cal = sample_calibration(s)
    assert list(cal) == list(CAMERAS)
    assert cal["CAM_BACK"]["intrinsic"][0][0] == 1.5 and cal["CAM_BACK"]["rotation"] == [1, 0, 0, 0]
    f = sample_frame(s)
    assert f.timestamp_us == 3_000_000 and f.command == "straight" and f.scene == "s0"
    assert list(f.images) == list(CAMERAS) and f.images["CAM_FRONT"].shape == (2, 2, 3)
    np.testing.assert_allclose(f.ego_translation, [10.0, -2.0, 0.5])
    assert sample_frame(s, scene=False).scene is None
    m = np.eye(4)
    m[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    np.testing.assert_allclose(pose_json(m)["rotation"], yaw_to_quat(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat(m[:3, :3]), pose_json(m)["rotation"])

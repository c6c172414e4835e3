"""Replay a scene of a nuScenes-format dataroot through the service (``uniad replay``).

Each keyframe is sent as it is on disk: the six camera JPEGs unchanged, the calibration of the
scene's cameras, the ego pose, the timestamp and the navigation command of the dataset rule
(``uniad.dataset``). The results go to ``OUT/results.jsonl`` (one result per line, in order),
``OUT/bev/NNNNNN.png`` (a forward-up BEV rendering per frame, ``uniad.render``) and
``OUT/bev.mp4`` (those frames at the keyframe rate, codec ``mp4v``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from uniad.conventions import CAMERAS, COMMANDS, KEYFRAME_HZ
from uniad.frame import sample_calibration, sample_pose_json


class StreamClient(Protocol):
    """What replay needs: ``HttpClient`` and ``ZenohClient`` both provide it."""

    def register_stream(self, calibration: dict[str, Any]) -> dict[str, Any]: ...
    def send_frame(self, images: dict[str, bytes], meta: dict[str, Any]) -> dict[str, Any]: ...
    def close(self) -> None: ...


@dataclass
class ReplayFrame:
    """One keyframe ready to send: encoded images as on disk and the meta JSON."""

    index: int
    sample_token: str
    images: dict[str, bytes]
    meta: dict[str, Any]


def replay_frames(
    dataroot: str | Path, scene: str, max_frames: int | None = None
) -> tuple[dict[str, dict[str, Any]], Iterator[ReplayFrame], int]:
    """(calibration, frames, count) of a scene; the frames are read lazily, in time order.

    Raises ``uniad.dataset.DatasetError`` (a ValueError) naming the missing dataroot or scene.
    """
    from uniad.dataset import DatasetError, NuScenesDataset

    ds = NuScenesDataset(dataroot)
    names = ds.scene_names()
    if scene not in names:
        raise DatasetError(
            f"scene {scene!r} is not in {dataroot}; its scenes are {', '.join(names) or 'none'}"
        )
    tokens = ds.scene_samples(scene)
    if max_frames is not None:
        tokens = tokens[: max(0, int(max_frames))]
    if not tokens:
        raise DatasetError(f"scene {scene!r} of {dataroot} has no keyframes")
    calibration = sample_calibration(ds.load_annotations(tokens[0]))
    root = Path(ds.dataroot)

    def frames() -> Iterator[ReplayFrame]:
        for i, token in enumerate(tokens):
            s = ds.load_annotations(token)
            images = {
                cam: (root / ds.keyframe_data(token, cam)["filename"]).read_bytes()
                for cam in CAMERAS
            }
            meta = {
                "timestamp": int(s.timestamp_us),
                "command": COMMANDS[int(s.command)],
                "ego_pose": sample_pose_json(s),
                "scene": scene,
            }
            yield ReplayFrame(i, token, images, meta)

    return calibration, frames(), len(tokens)


class VideoSink:
    """PNG per frame plus an MP4 (``mp4v``) of the same frames."""

    def __init__(self, out_dir: Path, fps: float = KEYFRAME_HZ) -> None:
        self.png_dir = out_dir / "bev"
        self.png_dir.mkdir(parents=True, exist_ok=True)
        self.mp4_path = out_dir / "bev.mp4"
        self.fps = fps
        self._writer: cv2.VideoWriter | None = None

    def add(self, index: int, img_bgr: np.ndarray) -> Path:
        path = self.png_dir / f"{index:06d}.png"
        if not cv2.imwrite(str(path), img_bgr):
            raise OSError(f"could not write {path}")
        if self._writer is None:
            h, w = img_bgr.shape[:2]
            self._writer = cv2.VideoWriter(
                str(self.mp4_path), cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h)
            )
            if not self._writer.isOpened():
                raise OSError(f"OpenCV cannot write MP4 (mp4v) to {self.mp4_path}")
        self._writer.write(img_bgr)
        return path

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


def replay(
    client: StreamClient,
    dataroot: str | Path,
    scene: str,
    out_dir: str | Path,
    realtime: bool = False,
    max_frames: int | None = None,
    render: bool = True,
    bev_size: int = 512,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Register the scene's calibration, send its keyframes in order, write the outputs.

    ``realtime`` paces the frames by their timestamps (else as fast as the service answers).
    Returns the results in frame order. A frame the service rejects stops the replay with the
    ``ClientError``; what was received so far is already written.
    """
    from tqdm import tqdm

    from uniad.render import render_bev

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    calibration, frames, count = replay_frames(dataroot, scene, max_frames)
    client.register_stream(calibration)
    sink = VideoSink(out) if render else None
    results: list[dict[str, Any]] = []
    t_wall0: float | None = None
    ts0 = 0
    try:
        with (out / "results.jsonl").open("w") as f:
            for fr in tqdm(
                frames, total=count, desc=f"replay {scene}", unit="frame", disable=not progress
            ):
                if realtime:
                    if t_wall0 is None:
                        t_wall0, ts0 = time.monotonic(), fr.meta["timestamp"]
                    wait = t_wall0 + (fr.meta["timestamp"] - ts0) / 1e6 - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                result = client.send_frame(fr.images, fr.meta)
                results.append(result)
                f.write(json.dumps(result) + "\n")
                f.flush()
                if sink is not None:
                    sink.add(
                        fr.index, render_bev(result, size=bev_size, title=f"{scene} #{fr.index}")
                    )
    finally:
        if sink is not None:
            sink.close()
    return results

"""A frame as the runtime takes it, and the frames and calibration of a dataset sample.

``Frame`` is the input of ``uniad.runtime.orchestrator.Runtime.step``: the six decoded images,
the ego pose, the time and the command. The functions below turn ``uniad.dataset.Sample`` s into
frames and calibrations; the evaluation, the benchmark, the export's quantisation and the
replay client all use them, so a sample means one thing everywhere. Torch-free.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from uniad.conventions import CAMERAS, COMMANDS
from uniad.geometry import matrix_to_quat


@dataclass
class Frame:
    """One multi-camera keyframe of a stream, as a client sends it.

    ``images``: the six CAMERAS -> (H, W, 3) uint8 RGB (any size; see ``decode_image``);
    ``timestamp_us``: int microseconds; ``command``: "right" | "left" | "straight";
    ``ego_translation`` (3,) and ``ego_rotation`` (4,) wxyz: ego-to-global pose;
    ``scene``: optional scene name (a change resets the stream); ``reset``: start over;
    ``calibration``: optional inline rig (replaces the stream's from this frame on);
    ``image_sizes``: optional camera -> (h, w) the images were sent at, when they were decoded
    smaller than that (``decode_image(data, min_hw)``); the intrinsics are for those sizes;
    ``can_signals``: optional ``{"velocity", "acceleration", "rotation_rate"}``, each 3 floats in
    the ego frame (m/s, m/s^2, rad/s): the CAN bus signals an official-conventions model puts in
    its ``can_bus`` (without them they are estimated from the poses; other models ignore them).
    """

    images: Mapping[str, np.ndarray]
    timestamp_us: int
    command: str
    ego_translation: Any
    ego_rotation: Any
    scene: str | None = None
    reset: bool = False
    calibration: Mapping[str, Any] | None = None
    image_sizes: Mapping[str, tuple[int, int]] | None = None
    can_signals: Mapping[str, Any] | None = None


def pose_json(m: np.ndarray) -> dict[str, list[float]]:
    """A 4x4 pose -> ``{"translation": [3], "rotation": [w, x, y, z]}`` (nuScenes convention)."""
    m = np.asarray(m, dtype=np.float64)
    return {"translation": m[:3, 3].tolist(), "rotation": matrix_to_quat(m[:3, :3]).tolist()}


def sample_pose_json(sample: Any) -> dict[str, list[float]]:
    """The ``ego_pose`` of a sample's frame (``pose_json``), with the rotation as its dataroot
    stores it (sign included: an official model's ``can_bus`` carries the values)."""
    e2g = np.asarray(sample.ego2global, dtype=np.float64)
    return {"translation": e2g[:3, 3].tolist(), "rotation": _stored_rotation(sample, e2g).tolist()}


def sample_calibration(sample: Any) -> dict[str, dict[str, Any]]:
    """camera -> ``{intrinsic, translation, rotation}`` of a sample (``uniad.dataset.Sample``,
    with or without images): the registration JSON of docs/ARCHITECTURE.md, intrinsics for the
    sample's images as loaded."""
    return {
        cam: {
            "intrinsic": np.asarray(sample.intrinsics[i], dtype=np.float64).tolist(),
            **pose_json(sample.sensor2ego[i]),
        }
        for i, cam in enumerate(CAMERAS)
    }


def sample_frame(
    sample: Any, images: Sequence[np.ndarray] | None = None, scene: bool = True
) -> Frame:
    """The ``Frame`` of a sample: its images (or ``images``, six (H, W, 3) uint8 RGB in CAMERAS
    order), timestamp, command and ego pose; ``scene``: carry the scene name (a change of scene
    then resets the stream)."""
    images = sample.images if images is None else images
    e2g = np.asarray(sample.ego2global, dtype=np.float64)
    return Frame(
        images={cam: np.ascontiguousarray(images[i]) for i, cam in enumerate(CAMERAS)},
        timestamp_us=int(sample.timestamp_us),
        command=COMMANDS[int(sample.command)],
        ego_translation=e2g[:3, 3].copy(),
        ego_rotation=_stored_rotation(sample, e2g),
        scene=sample.scene_name if scene else None,
    )


def scene_frames(
    ds: Any, scene: str, n: int, continue_scenes: bool = False
) -> tuple[dict[str, Any], list[Frame]]:
    """(calibration, frames) of the first ``n`` keyframes of a scene of ``ds``
    (``uniad.dataset.NuScenesDataset``).

    With ``continue_scenes``, a scene with fewer than ``n`` keyframes is followed by the next
    scenes of the dataroot (in order, wrapping around) as one stream, the way a served stream
    goes on: a scene change resets it (``Frame.scene``; ``reset`` where the same scene follows
    itself), and a scene whose rig differs sends it inline (``Frame.calibration``).
    """
    names = ds.scene_names()
    i0 = names.index(scene)
    order = names[i0:] + names[:i0] if continue_scenes else [scene]
    frames: list[Frame] = []
    cal: dict[str, Any] = {}  # the stream's first rig
    rig_now: dict[str, Any] = {}  # the rig the stream has at this point
    passes = -(-n // max(1, min(len(ds.scene_samples(x)) for x in order)))  # enough to wrap
    for k in range(len(order) * passes if continue_scenes else 1):
        name = order[k % len(order)]
        tokens = ds.scene_samples(name)[: n - len(frames)]
        if not tokens:  # done, or a scene without keyframes
            continue
        rig = sample_calibration(ds.load(tokens[0]))  # one rig per scene
        follows = bool(frames)  # this scene follows another part of the stream
        cal = cal or rig
        for j, t in enumerate(tokens):
            frame = sample_frame(ds.load(t), scene=False)
            frame.scene = name
            start = follows and j == 0
            frame.reset = start and frames[-1].scene == name
            frame.calibration = rig if start and rig != rig_now else None
            frames.append(frame)
        rig_now = rig
    return cal, frames


def _stored_rotation(sample: Any, e2g: np.ndarray) -> np.ndarray:
    """The sample's ego rotation as its dataroot stores it (an official model's ``can_bus``
    carries the quaternion's values, sign included), else the one of ``e2g``."""
    q = getattr(sample, "ego_rotation", None)
    return np.array(q, dtype=np.float64) if q is not None else matrix_to_quat(e2g[:3, :3])

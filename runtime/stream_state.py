"""The temporal state of one stream: one explicit dataclass, serialisable to bytes exactly.

Torch-free (numpy only). Everything a frame needs from the frames before it lives here (and
nowhere else): the track slots (query embeddings, reference points, ids, scores, labels, boxes,
missed-time counters, slot mask), the memory bank, the previous BEV, the previous ego pose and
timestamp, the next free track id, the frame index, the scene and the calibration.

Symbols: Nt track slots, L memory-bank length, D embed dims, HW = H * W BEV cells.

The bytes of a state (``to_bytes`` / ``from_bytes``) and their hardened reader are in
``uniad.runtime.snapshot``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from uniad.conventions import CAMERAS, RESET_MAX_GAP_S
from uniad.runtime.snapshot import (
    ARRAY_FIELDS,
    LIDAR_EXTRINSIC_LEN,
    OFFICIAL_PREV_LEN,
    StateError,
    array_shapes,
    read_snapshot,
    write_snapshot,
)
from uniad.runtime.validation import CameraCalibration, FrameError, parse_camera

__all__ = ["StateError", "StreamState", "reset_reason"]


@dataclass(eq=False)
class StreamState:
    """Per-stream temporal state (see the module docstring for the byte format).

    Track slots (fixed capacity Nt; ``track_mask`` marks the live ones):

    - ``track_query`` (Nt, 2D) float32: ``[query_pos | query]`` for the next frame (QIM output)
    - ``track_ref`` (Nt, 3) float32: reference points in [0, 1] in the ego frame of the last
      frame (the runtime compensates ego motion before it feeds them)
    - ``track_mask`` (Nt,) bool, ``track_ids`` (Nt,) int64 (0 for a free slot),
      ``track_scores`` (Nt,) float32, ``track_labels`` (Nt,) int64 (index into CLASSES),
      ``track_boxes`` (Nt, 9) float32 (BOX_FIELDS, ego frame of the last frame),
      ``track_missed_s`` (Nt,) float64 seconds since the slot's score was last >= the output
      threshold (official-conventions models: the official miss count and memory save period,
      packed as ``misses * 4 + period``, ``uniad.runtime.tracker.official_counters``; their
      ``track_boxes`` are in the LiDAR frame)
    - ``memory`` (Nt, L, D) float32 and ``memory_mask`` (Nt, L) float32: memory bank, newest last

    BEV and ego motion: ``prev_bev`` (HW, D) float32 with ``prev_bev_valid``; ``official_prev``
    (8,) float64 (``OFFICIAL_PREV_LEN``; official-conventions models only, else zeros);
    ``lidar_extrinsic`` (7,) float64 (``LIDAR_EXTRINSIC_LEN``: the stream's LiDAR calibration,
    zeros for the model's);
    ``prev_ego2global`` (4, 4) float64 or None; ``last_timestamp_us`` int or None.
    Book-keeping: ``next_track_id`` (ids start at 1 and never repeat within a stream),
    ``frame_index`` (frames accepted so far), ``scene`` (the scene name of the last frame or
    None), ``calibration`` (six CameraCalibration or None), ``model`` (manifest model name).
    """

    model: str
    track_query: np.ndarray
    track_ref: np.ndarray
    track_mask: np.ndarray
    track_ids: np.ndarray
    track_scores: np.ndarray
    track_labels: np.ndarray
    track_boxes: np.ndarray
    track_missed_s: np.ndarray
    memory: np.ndarray
    memory_mask: np.ndarray
    prev_bev: np.ndarray
    official_prev: np.ndarray
    lidar_extrinsic: np.ndarray
    prev_bev_valid: bool = False
    prev_ego2global: np.ndarray | None = None
    last_timestamp_us: int | None = None
    next_track_id: int = 1
    frame_index: int = 0
    scene: str | None = None
    calibration: dict[str, CameraCalibration] | None = field(default=None)

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def empty(
        cls,
        model: str,
        sym: dict[str, int],
        calibration: dict[str, CameraCalibration] | None = None,
    ) -> StreamState:
        """A fresh stream for a model with shape symbols ``sym`` (``uniad.graph_spec.symbols``)."""
        nt, d, mem, hw = sym["Nt"], sym["D"], sym["L"], sym["H"] * sym["W"]
        return cls(
            model=model,
            track_query=np.zeros((nt, 2 * d), np.float32),
            track_ref=np.zeros((nt, 3), np.float32),
            track_mask=np.zeros((nt,), bool),
            track_ids=np.zeros((nt,), np.int64),
            track_scores=np.zeros((nt,), np.float32),
            track_labels=np.zeros((nt,), np.int64),
            track_boxes=np.zeros((nt, 9), np.float32),
            track_missed_s=np.zeros((nt,), np.float64),
            memory=np.zeros((nt, mem, d), np.float32),
            memory_mask=np.zeros((nt, mem), np.float32),
            prev_bev=np.zeros((hw, d), np.float32),
            official_prev=np.zeros((OFFICIAL_PREV_LEN,), np.float64),
            lidar_extrinsic=np.zeros((LIDAR_EXTRINSIC_LEN,), np.float64),
            calibration=calibration,
        )

    def reset_temporal(self) -> None:
        """Forget tracks, memory, previous BEV and pose (in place); keep ids, index, calibration."""
        for name in ARRAY_FIELDS:
            if name not in ("official_prev", "lidar_extrinsic"):
                getattr(self, name)[...] = 0
        self.official_prev[4:] = 0  # the velocity; the delta base (0-3) carries on
        self.prev_bev_valid = False
        self.prev_ego2global = None
        self.last_timestamp_us = None

    def copy(self) -> StreamState:
        """A deep copy (the runtime steps on a copy so a rejected frame changes nothing)."""
        return copy.deepcopy(self)

    # --- checks ------------------------------------------------------------------------------
    def expected_shapes(self, sym: dict[str, int]) -> dict[str, tuple[int, ...]]:
        return array_shapes(sym)

    def check(self, model: str, sym: dict[str, int]) -> None:
        """Raise :class:`StateError` unless this state belongs to ``model`` with shapes ``sym``."""
        if self.model != model:
            raise StateError(
                f"the state was made by model {self.model!r}, this runtime serves {model!r}; "
                "start a new stream (or restore a snapshot made by the same model)"
            )
        for name, shape in self.expected_shapes(sym).items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape:
                got = getattr(arr, "shape", type(arr).__name__)
                raise StateError(f"state field {name} has shape {got}, the model needs {shape}")
            if arr.dtype != np.dtype(ARRAY_FIELDS[name]):
                raise StateError(
                    f"state field {name} has dtype {arr.dtype}, expected {ARRAY_FIELDS[name]}"
                )

    # --- equality ----------------------------------------------------------------------------
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StreamState):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (
                    isinstance(a, np.ndarray)
                    and isinstance(b, np.ndarray)
                    and a.dtype == b.dtype
                    and np.array_equal(a, b)
                ):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    # --- bytes -------------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """Serialise exactly (``uniad.runtime.snapshot``: the layout)."""
        arrays: dict[str, np.ndarray] = {n: getattr(self, n) for n in ARRAY_FIELDS}
        if self.prev_ego2global is not None:
            arrays["prev_ego2global"] = np.asarray(self.prev_ego2global, np.float64)
        if self.calibration is not None:
            for name, attr in (
                ("calib_intrinsic", "intrinsic"),
                ("calib_translation", "translation"),
                ("calib_rotation", "rotation"),
            ):
                arrays[name] = np.stack(
                    [np.asarray(getattr(self.calibration[c], attr), np.float64) for c in CAMERAS]
                )
        header = {
            "model": self.model,
            "scene": self.scene,
            "last_timestamp_us": self.last_timestamp_us,
            "next_track_id": int(self.next_track_id),
            "frame_index": int(self.frame_index),
            "prev_bev_valid": bool(self.prev_bev_valid),
            "has_prev_pose": self.prev_ego2global is not None,
            "has_calibration": self.calibration is not None,
        }
        return write_snapshot(header, arrays)

    @classmethod
    def from_bytes(
        cls, blob: bytes, sym: dict[str, int] | None = None, model: str | None = None
    ) -> StreamState:
        """Restore a state written by :meth:`to_bytes`; raises :class:`StateError` if malformed.

        ``sym``: the model's shape symbols; every array's declared size and shape is checked
        against them before it is read (``Runtime.load_state`` passes them). ``model``: the
        model name the snapshot must carry. Without them the shapes are those the archive
        states (still bounded by the snapshot's size) and the model name is not checked.
        """
        header, arrays = read_snapshot(blob, sym, model)
        return cls._from_parts(header, arrays)

    @classmethod
    def _from_parts(cls, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> StreamState:
        calibration = None
        if header["has_calibration"]:
            calibration = {}
            for i, c in enumerate(CAMERAS):
                cam = {
                    "intrinsic": arrays["calib_intrinsic"][i],
                    "translation": arrays["calib_translation"][i],
                    "rotation": arrays["calib_rotation"][i],
                }
                try:
                    calibration[c] = parse_camera(c, cam)
                except FrameError as e:
                    raise StateError(
                        f"the snapshot's calibration is invalid: {e.message}"
                    ) from None
        return cls(
            model=header["model"],
            **{k: arrays[k] for k in ARRAY_FIELDS},
            prev_bev_valid=header["prev_bev_valid"],
            prev_ego2global=arrays["prev_ego2global"] if header["has_prev_pose"] else None,
            last_timestamp_us=header["last_timestamp_us"],
            next_track_id=header["next_track_id"],
            frame_index=header["frame_index"],
            scene=header["scene"],
            calibration=calibration,
        )

    # --- summary -----------------------------------------------------------------------------
    def live_tracks(self) -> int:
        """Number of occupied track slots."""
        return int(self.track_mask.sum())

    def summary(self) -> dict[str, Any]:
        """What ``GET /v1/streams/{id}`` reports about the state."""
        return {
            "frames_processed": int(self.frame_index),
            "last_timestamp": self.last_timestamp_us,
            "live_tracks": self.live_tracks(),
            "scene": self.scene,
        }


def reset_reason(
    state: StreamState, ts: int, requested: bool = False, scene: str | None = None
) -> str | None:
    """Why a frame at ``ts`` (us) of ``scene`` starts the stream over: ``requested``,
    ``scene_change`` or ``time_gap`` (more than ``RESET_MAX_GAP_S``); None: it continues.
    Raises ``FrameError("non_monotonic_timestamp")`` for a time that is not after the last."""
    if requested:
        return "requested"
    if state.last_timestamp_us is None:
        return None  # a first frame: nothing to forget
    if scene is not None and state.scene is not None and scene != state.scene:
        return "scene_change"
    if ts <= state.last_timestamp_us:
        raise FrameError(
            "non_monotonic_timestamp",
            f"timestamp {ts} is not after the stream's last one ({state.last_timestamp_us}); "
            "send frames in time order, or set reset=true to start the stream over",
        )
    if (ts - state.last_timestamp_us) / 1e6 > RESET_MAX_GAP_S:
        return "time_gap"
    return None

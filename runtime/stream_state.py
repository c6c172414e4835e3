"""The temporal state of one stream: one explicit dataclass, serialisable to bytes exactly.

Torch-free (numpy only). Everything a frame needs from the frames before it lives here (and
nowhere else): the track slots (query embeddings, reference points, ids, scores, labels, boxes,
missed-time counters, slot mask), the memory bank, the previous BEV, the previous ego pose and
timestamp, the next free track id, the frame index, the scene and the calibration.

Symbols: Nt track slots, L memory-bank length, D embed dims, HW = H * W BEV cells.

Binary format (``to_bytes``), version 1::

    b"UNIADSS1" | uint32 little-endian n | n bytes UTF-8 JSON header | np.savez archive

The header holds the scalars (``format``, ``version``, ``model``, ``scene``,
``last_timestamp_us``, ``next_track_id``, ``frame_index``, ``prev_bev_valid``,
``has_prev_pose``, ``has_calibration``, ``array_names``); the archive holds every array with
its dtype (no pickle: it is read with ``allow_pickle=False``). The round trip is exact.
"""

from __future__ import annotations

import copy
import io
import json
import struct
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from uniad.conventions import CAMERAS, RESET_MAX_GAP_S
from uniad.runtime.validation import CameraCalibration, FrameError

STATE_MAGIC = b"UNIADSS1"
STATE_FORMAT = "uniad-stream-state"
STATE_VERSION = 1

#: Array fields of StreamState with their dtype (shape symbols in the class docstring).
ARRAY_FIELDS: dict[str, str] = {
    "track_query": "float32",
    "track_ref": "float32",
    "track_mask": "bool",
    "track_ids": "int64",
    "track_scores": "float32",
    "track_labels": "int64",
    "track_boxes": "float32",
    "track_missed_s": "float64",
    "memory": "float32",
    "memory_mask": "float32",
    "prev_bev": "float32",
}


class StateError(FrameError):
    """A state blob or object that does not fit this runtime (code ``bad_state``)."""

    def __init__(self, message: str) -> None:
        super().__init__("bad_state", message)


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
      threshold
    - ``memory`` (Nt, L, D) float32 and ``memory_mask`` (Nt, L) float32: memory bank, newest last

    BEV and ego motion: ``prev_bev`` (HW, D) float32 with ``prev_bev_valid``;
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
            calibration=calibration,
        )

    def reset_temporal(self) -> None:
        """Forget tracks, memory, previous BEV and pose (in place); keep ids, index, calibration."""
        for name in ARRAY_FIELDS:
            getattr(self, name)[...] = 0
        self.prev_bev_valid = False
        self.prev_ego2global = None
        self.last_timestamp_us = None

    def copy(self) -> StreamState:
        """A deep copy (the runtime steps on a copy so a rejected frame changes nothing)."""
        return copy.deepcopy(self)

    # --- checks ------------------------------------------------------------------------------
    def expected_shapes(self, sym: dict[str, int]) -> dict[str, tuple[int, ...]]:
        nt, d, mem, hw = sym["Nt"], sym["D"], sym["L"], sym["H"] * sym["W"]
        return {
            "track_query": (nt, 2 * d),
            "track_ref": (nt, 3),
            "track_mask": (nt,),
            "track_ids": (nt,),
            "track_scores": (nt,),
            "track_labels": (nt,),
            "track_boxes": (nt, 9),
            "track_missed_s": (nt,),
            "memory": (nt, mem, d),
            "memory_mask": (nt, mem),
            "prev_bev": (hw, d),
        }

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
        """Serialise exactly (see the module docstring for the layout)."""
        arrays: dict[str, np.ndarray] = {n: getattr(self, n) for n in ARRAY_FIELDS}
        if self.prev_ego2global is not None:
            arrays["prev_ego2global"] = np.asarray(self.prev_ego2global, np.float64)
        if self.calibration is not None:
            arrays["calib_intrinsic"] = np.stack([self.calibration[c].intrinsic for c in CAMERAS])
            arrays["calib_translation"] = np.stack(
                [self.calibration[c].translation for c in CAMERAS]
            )
            arrays["calib_rotation"] = np.stack([self.calibration[c].rotation for c in CAMERAS])
        header = {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "model": self.model,
            "scene": self.scene,
            "last_timestamp_us": self.last_timestamp_us,
            "next_track_id": int(self.next_track_id),
            "frame_index": int(self.frame_index),
            "prev_bev_valid": bool(self.prev_bev_valid),
            "has_prev_pose": self.prev_ego2global is not None,
            "has_calibration": self.calibration is not None,
            "array_names": sorted(arrays),
        }
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        head = json.dumps(header, sort_keys=True).encode("utf-8")
        return STATE_MAGIC + struct.pack("<I", len(head)) + head + buf.getvalue()

    @classmethod
    def from_bytes(cls, blob: bytes) -> StreamState:
        """Restore a state written by :meth:`to_bytes`; raises :class:`StateError` if malformed."""
        blob = bytes(blob)
        if len(blob) < 12 or blob[:8] != STATE_MAGIC:
            raise StateError(
                "not a stream state snapshot (bad magic); send the bytes that GET .../state returned"
            )
        (n,) = struct.unpack("<I", blob[8:12])
        try:
            header = json.loads(blob[12 : 12 + n].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise StateError(f"stream state header is not valid JSON: {e}") from None
        if header.get("format") != STATE_FORMAT or header.get("version") != STATE_VERSION:
            raise StateError(
                f"unsupported stream state format {header.get('format')!r} version "
                f"{header.get('version')!r}; this runtime reads {STATE_FORMAT} v{STATE_VERSION}"
            )
        try:
            with np.load(io.BytesIO(blob[12 + n :]), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001 - any archive failure is a bad snapshot
            raise StateError(f"stream state arrays are unreadable: {e}") from None
        expected = set(header.get("array_names", []))
        if set(arrays) != expected or not set(ARRAY_FIELDS) <= expected:
            raise StateError("stream state arrays are incomplete; the snapshot is truncated")
        try:
            return cls._from_parts(header, arrays)
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise StateError(f"stream state snapshot is inconsistent: {e!r}") from None

    @classmethod
    def _from_parts(cls, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> StreamState:
        calibration = None
        if header["has_calibration"]:
            calibration = {
                c: CameraCalibration(
                    arrays["calib_intrinsic"][i],
                    arrays["calib_translation"][i],
                    arrays["calib_rotation"][i],
                )
                for i, c in enumerate(CAMERAS)
            }
        return cls(
            model=str(header["model"]),
            **{k: arrays[k] for k in ARRAY_FIELDS},
            prev_bev_valid=bool(header["prev_bev_valid"]),
            prev_ego2global=arrays["prev_ego2global"] if header["has_prev_pose"] else None,
            last_timestamp_us=header["last_timestamp_us"],
            next_track_id=int(header["next_track_id"]),
            frame_index=int(header["frame_index"]),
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

"""Validation of what a client sends the runtime: images, calibration, ego pose, command.

Torch-free (numpy + OpenCV). Every problem raises :class:`FrameError` with a stable ``code``
that the HTTP and zenoh layers map to their error responses, and a message that names what
was wrong and how to fix it. Nothing here touches a stream's state.

Codes: ``missing_camera``, ``unknown_camera``, ``bad_image``, ``bad_calibration``,
``missing_calibration``, ``bad_pose``, ``bad_timestamp``, ``non_monotonic_timestamp``,
``bad_command``, ``bad_state``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from uniad.conventions import CAMERAS, COMMANDS


class FrameError(ValueError):
    """A frame (or calibration, or state) the runtime rejects; the stream state is unchanged.

    ``code`` is a stable machine-readable identifier (see the module docstring), ``message``
    a sentence for a human.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class CameraCalibration:
    """One camera's calibration as a client sends it (nuScenes ``calibrated_sensor`` form).

    ``intrinsic`` (3, 3) is K for the image size the client sends (the runtime rescales it to
    the model input), ``translation`` (3,) and ``rotation`` (4,) quaternion [w, x, y, z] are
    the sensor-to-ego extrinsics.
    """

    intrinsic: np.ndarray  # (3, 3) float64
    translation: np.ndarray  # (3,) float64
    rotation: np.ndarray  # (4,) float64, wxyz, unit norm

    def to_json(self) -> dict[str, Any]:
        return {
            "intrinsic": self.intrinsic.tolist(),
            "translation": self.translation.tolist(),
            "rotation": self.rotation.tolist(),
        }

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraCalibration):
            return NotImplemented
        return (
            np.array_equal(self.intrinsic, other.intrinsic)
            and np.array_equal(self.translation, other.translation)
            and np.array_equal(self.rotation, other.rotation)
        )

    __hash__ = None  # type: ignore[assignment]


def _field(obj: Any, name: str) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name)
    return getattr(obj, name, None)


def _finite_array(value: Any, shape: tuple[int, ...], what: str, code: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError(code, f"{what} must be numbers of shape {list(shape)}") from None
    if arr.shape != shape:
        raise FrameError(code, f"{what} must have shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise FrameError(code, f"{what} contains NaN or infinity; send finite numbers")
    return arr


def _quaternion(value: Any, what: str, code: str) -> np.ndarray:
    q = _finite_array(value, (4,), what, code)
    n = float(np.linalg.norm(q))
    if n < 1e-6:
        raise FrameError(code, f"{what} is a zero quaternion; send a unit quaternion [w, x, y, z]")
    return q


def parse_camera(name: str, cam: Any) -> CameraCalibration:
    """One camera from a :class:`CameraCalibration`, a ``uniad.conventions.Camera`` or a JSON
    dict ``{"intrinsic": 3x3, "translation": [3], "rotation": [4]}``; raises ``bad_calibration``.
    """
    if cam is None:
        raise FrameError("bad_calibration", f"camera {name}: no calibration given")
    k = _finite_array(
        _field(cam, "intrinsic"), (3, 3), f"camera {name} intrinsic", "bad_calibration"
    )
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise FrameError(
            "bad_calibration", f"camera {name} intrinsic: focal lengths fx, fy must be > 0"
        )
    t = _finite_array(
        _field(cam, "translation"), (3,), f"camera {name} translation", "bad_calibration"
    )
    q = _quaternion(_field(cam, "rotation"), f"camera {name} rotation", "bad_calibration")
    return CameraCalibration(k, t, q)


def parse_calibration(calibration: Mapping[str, Any]) -> dict[str, CameraCalibration]:
    """Validate a full rig ``{camera name: calibration}`` (all six cameras, nothing else)."""
    if not isinstance(calibration, Mapping):
        raise FrameError(
            "bad_calibration",
            f"calibration must map camera names to calibrations, got {type(calibration).__name__}",
        )
    check_camera_names(calibration.keys(), "calibration", "bad_calibration")
    return {name: parse_camera(name, calibration[name]) for name in CAMERAS}


def check_camera_names(names: Any, what: str, code: str | None = None) -> None:
    """Exactly the six ``CAMERAS``: ``missing_camera`` / ``unknown_camera`` otherwise."""
    given = set(names)
    missing = [c for c in CAMERAS if c not in given]
    unknown = sorted(str(n) for n in given if n not in CAMERAS)
    if unknown:
        raise FrameError(
            code or "unknown_camera",
            f"{what}: unknown camera(s) {', '.join(unknown)}; expected exactly {', '.join(CAMERAS)}",
        )
    if missing:
        raise FrameError(
            code or "missing_camera",
            f"{what}: missing camera(s) {', '.join(missing)}; all six are required "
            f"({', '.join(CAMERAS)})",
        )


def check_images(images: Mapping[str, Any]) -> None:
    """All six cameras present, each an (H, W, 3) uint8 RGB array with H, W >= 1."""
    if not isinstance(images, Mapping):
        raise FrameError("bad_image", "images must map camera names to (H, W, 3) uint8 arrays")
    check_camera_names(images.keys(), "images")
    for name in CAMERAS:
        img = images[name]
        if not isinstance(img, np.ndarray):
            raise FrameError(
                "bad_image",
                f"camera {name}: image must be a numpy array, got {type(img).__name__}; "
                "decode encoded images with service.runtime.decode_image",
            )
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
            raise FrameError(
                "bad_image", f"camera {name}: image must be (H, W, 3) RGB, got shape {img.shape}"
            )
        if img.dtype != np.uint8:
            raise FrameError("bad_image", f"camera {name}: image must be uint8, got {img.dtype}")


def check_pose(translation: Any, rotation: Any) -> tuple[np.ndarray, np.ndarray]:
    """Ego-to-global translation (3,) and quaternion (4,) wxyz, finite; raises ``bad_pose``."""
    t = _finite_array(translation, (3,), "ego_pose translation", "bad_pose")
    q = _quaternion(rotation, "ego_pose rotation", "bad_pose")
    return t, q


def check_command(command: Any) -> int:
    """Official command index of ``"right" | "left" | "straight"``; raises ``bad_command``."""
    if command not in COMMANDS:
        raise FrameError(
            "bad_command", f"unknown command {command!r}; expected one of {', '.join(COMMANDS)}"
        )
    return COMMANDS.index(command)


def check_timestamp(timestamp_us: Any) -> int:
    """A timestamp in integer microseconds; raises ``bad_timestamp``."""
    if isinstance(timestamp_us, bool) or not isinstance(timestamp_us, int | np.integer):
        raise FrameError(
            "bad_timestamp",
            f"timestamp must be an integer number of microseconds, got {timestamp_us!r}",
        )
    return int(timestamp_us)


def decode_image(data: bytes) -> np.ndarray:
    """Decode JPEG / PNG (anything OpenCV reads) bytes -> (H, W, 3) uint8 RGB.

    Grey images are expanded to three channels and an alpha channel is dropped. Raises
    ``FrameError("bad_image")`` for empty or undecodable bytes.
    """
    if not isinstance(data, bytes | bytearray | memoryview) or len(data) == 0:
        raise FrameError("bad_image", "image is empty; send a JPEG or PNG file")
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise FrameError(
            "bad_image", f"could not decode the image ({len(data)} bytes); send a JPEG or PNG file"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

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


#: Largest accepted |ego position| coordinate in metres (ten times the Earth's radius): beyond it
#: a pose is a unit or encoding mistake, and the graphs' float32 inputs would lose all precision.
MAX_GLOBAL_M = 1e8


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


def check_camera_names(
    names: Any,
    what: str,
    code: str | None = None,
    missing_code: str = "missing_camera",
    unknown_code: str = "unknown_camera",
) -> None:
    """Exactly the six ``CAMERAS``; else ``FrameError`` with ``missing_code`` /
    ``unknown_code`` (both ``code`` when given)."""
    given = set(names)
    missing = [c for c in CAMERAS if c not in given]
    unknown = sorted(str(n) for n in given if n not in CAMERAS)
    if unknown:
        raise FrameError(
            code or unknown_code,
            f"{what}: unknown camera(s) {', '.join(unknown)}; expected exactly {', '.join(CAMERAS)}",
        )
    if missing:
        raise FrameError(
            code or missing_code,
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
                "decode encoded images with uniad.runtime.orchestrator.decode_image",
            )
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
            raise FrameError(
                "bad_image", f"camera {name}: image must be (H, W, 3) RGB, got shape {img.shape}"
            )
        if img.dtype != np.uint8:
            raise FrameError("bad_image", f"camera {name}: image must be uint8, got {img.dtype}")


def check_image_sizes(
    image_sizes: Mapping[str, Any] | None, images: Mapping[str, np.ndarray]
) -> dict[str, tuple[int, int]] | None:
    """``Frame.image_sizes``: per camera the (h, w) sent, at least the decoded image's size."""
    if image_sizes is None:
        return None
    if not isinstance(image_sizes, Mapping):
        raise FrameError("bad_image", "image_sizes must map camera names to (height, width)")
    check_camera_names(image_sizes.keys(), "image_sizes")
    out: dict[str, tuple[int, int]] = {}
    for name in CAMERAS:
        v = image_sizes[name]
        ok = (
            isinstance(v, tuple | list)
            and len(v) == 2
            and all(isinstance(x, int | np.integer) and not isinstance(x, bool) for x in v)
        )
        hw = images[name].shape[:2]
        if not ok or v[0] < hw[0] or v[1] < hw[1]:
            raise FrameError(
                "bad_image",
                f"camera {name}: image_sizes must be the (height, width) the image was sent at, "
                f"at least its decoded size {tuple(hw)}, got {v!r}",
            )
        out[name] = (int(v[0]), int(v[1]))
    return out


def check_pose(translation: Any, rotation: Any) -> tuple[np.ndarray, np.ndarray]:
    """Ego-to-global translation (3,) and quaternion (4,) wxyz, finite; raises ``bad_pose``."""
    t = _finite_array(translation, (3,), "ego_pose translation", "bad_pose")
    if float(np.abs(t).max()) > MAX_GLOBAL_M:
        raise FrameError(
            "bad_pose",
            f"ego_pose translation {t.tolist()} is more than {MAX_GLOBAL_M:.0e} m from the global "
            "origin; send metres in a local map frame (nuScenes ego_pose convention)",
        )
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


_JPEG_SOI = b"\xff\xd8\xff"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
# start-of-frame markers (baseline, progressive, ...): not DHT (C4), JPG (C8), DAC (CC)
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_REDUCED_FLAGS = {
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


def encoded_image_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG or PNG header without decoding; None if not found."""
    b = bytes(data[:65536]) if not isinstance(data, bytes) else data
    if b.startswith(_PNG_SIG) and len(b) >= 24:
        w, h = int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")
        return (h, w) if h > 0 and w > 0 else None
    if not b.startswith(_JPEG_SOI):
        return None
    i, n = 2, len(b)
    while i + 3 < n:
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        seg = int.from_bytes(b[i + 2 : i + 4], "big")
        if marker in _JPEG_SOF:
            if i + 9 > n:
                return None
            h, w = int.from_bytes(b[i + 5 : i + 7], "big"), int.from_bytes(b[i + 7 : i + 9], "big")
            return (h, w) if h > 0 and w > 0 else None
        if marker == 0xDA or seg < 2:  # scan data before any frame header: not a valid JPEG
            return None
        i += 2 + seg
    return None


def jpeg_reduction(source_hw: tuple[int, int], min_hw: tuple[int, int]) -> int:
    """Largest JPEG DCT-domain reduction (8, 4, 2 or 1) keeping at least ``min_hw`` pixels."""
    h, w = source_hw
    for r in (8, 4, 2):
        if -(-h // r) >= min_hw[0] and -(-w // r) >= min_hw[1]:
            return r
    return 1


def decode_image(data: bytes, min_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Decode JPEG / PNG (anything OpenCV reads) bytes -> (H, W, 3) uint8 RGB.

    Grey images are expanded to three channels and an alpha channel is dropped. Raises
    ``FrameError("bad_image")`` for empty or undecodable bytes.

    ``min_hw`` (the model input size, ``(Hi, Wi)``) allows a JPEG to be decoded at 1/2, 1/4 or
    1/8 of its size in the DCT domain (libjpeg scaled decoding, several times faster than a
    full decode followed by a resize) as long as the result keeps at least ``min_hw`` pixels;
    the image is then smaller than the one sent, so pass the sent size
    (``encoded_image_size``) as ``Frame.image_sizes`` for the intrinsics. PNGs and small
    JPEGs decode at full size.

    An EXIF orientation tag is ignored: the calibration's intrinsics describe the pixel grid
    as the camera stored it (OpenCV would otherwise rotate the image and its size would no
    longer match the intrinsics, or the header size used for the scaled decoding).
    """
    if not isinstance(data, bytes | bytearray | memoryview) or len(data) == 0:
        raise FrameError("bad_image", "image is empty; send a JPEG or PNG file")
    flag = cv2.IMREAD_COLOR
    if min_hw is not None and bytes(data[:3]) == _JPEG_SOI:
        size = encoded_image_size(data)
        if size is not None:
            flag = _REDUCED_FLAGS.get(jpeg_reduction(size, min_hw), cv2.IMREAD_COLOR)
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise FrameError(
            "bad_image", f"could not decode the image ({len(data)} bytes); send a JPEG or PNG file"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_media_type(data: bytes) -> str | None:
    """``image/jpeg`` / ``image/png`` from the first bytes, or None for anything else."""
    if data.startswith(_JPEG_SOI):
        return "image/jpeg"
    if data.startswith(_PNG_SIG):
        return "image/png"
    return None


def decode_encoded_image(
    camera: str, data: bytes, max_pixels: int, min_hw: tuple[int, int] | None = None
) -> tuple[np.ndarray, tuple[int, int]]:
    """One camera's JPEG or PNG bytes as a client sent them -> ((H, W, 3) uint8 RGB, (h, w)
    sent); raises ``FrameError("bad_image")`` naming the camera.

    The decoding itself is ``decode_image`` (cv2), so a frame decoded here and a frame decoded
    by a direct runtime user with the same ``min_hw`` are the same pixels. With
    ``min_hw`` (the model input size; ``UNIAD_FAST_DECODE``) a large JPEG is decoded at a
    reduced scale and the returned image is smaller than the size sent. The pixel limit is
    checked on the header's size before decoding when the header can be read.
    """
    if not data:
        raise FrameError("bad_image", f"image part {camera!r} is empty; send a JPEG or PNG")
    if image_media_type(data) is None:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} is neither JPEG nor PNG (first bytes {data[:8]!r}); "
            "send the camera image encoded as JPEG or PNG",
        )
    sent = encoded_image_size(data)
    if sent is not None and sent[0] * sent[1] > max_pixels:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} is {sent[1]}x{sent[0]}, more than the "
            f"{max_pixels} pixels allowed (UNIAD_MAX_IMAGE_PIXELS)",
        )
    try:
        rgb = decode_image(data, min_hw)
    except Exception as e:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} could not be decoded ({len(data)} bytes): "
            f"{getattr(e, 'message', e)}; the JPEG/PNG is truncated or corrupt",
        ) from None
    if rgb.shape[0] * rgb.shape[1] > max_pixels:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} is {rgb.shape[1]}x{rgb.shape[0]}, more than the "
            f"{max_pixels} pixels allowed (UNIAD_MAX_IMAGE_PIXELS)",
        )
    if sent is None or sent[0] < rgb.shape[0] or sent[1] < rgb.shape[1]:
        sent = (int(rgb.shape[0]), int(rgb.shape[1]))
    return rgb, sent

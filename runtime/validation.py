"""Validation of what a client sends the runtime: images, calibration, ego pose, command.

Torch-free (numpy, OpenCV for decoding images, Pillow for reading their headers). Every problem raises :class:`FrameError` with a stable ``code``
that the HTTP and zenoh layers map to their error responses, and a message that names what
was wrong and how to fix it. Nothing here touches a stream's state.

Codes: ``missing_camera``, ``unknown_camera``, ``bad_image``, ``bad_calibration``,
``missing_calibration``, ``bad_pose``, ``bad_timestamp``, ``non_monotonic_timestamp``,
``bad_command``, ``bad_state``.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from PIL import Image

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


#: Calibration limits (docs/SERVICE.md "Security and limits"), the same in the HTTP / zenoh
#: schemas (``uniad.service.schemas``). Focal lengths in pixels of the image size sent:
#: a 1 px focal length is a 2x2-pixel image with a 90 degree field of view, 1e6 px a 1000 mm
#: lens on 1 um pixels.
MIN_FOCAL_PX = 1.0
MAX_FOCAL_PX = 1e6
#: Largest |skew|, |cx|, |cy| in pixels.
MAX_PRINCIPAL_PX = 1e6
#: Largest condition number of K (a rig's is 1e0..1e7; beyond, K is singular in float32).
MAX_INTRINSIC_CONDITION = 1e10
#: Largest |coordinate| of a camera's position in the ego frame, metres.
MAX_SENSOR_OFFSET_M = 100.0
#: A calibration rotation is a unit quaternion to within this much (it is then normalised).
QUATERNION_NORM_TOLERANCE = 0.01


def check_intrinsic(name: str, value: Any) -> np.ndarray:
    """A pinhole K ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels of the image sent:
    finite, ``MIN_FOCAL_PX <= fx, fy <= MAX_FOCAL_PX``, ``|s|, |cx|, |cy| <=
    MAX_PRINCIPAL_PX``, condition number at most ``MAX_INTRINSIC_CONDITION``; raises
    ``bad_calibration`` naming the camera."""
    what = f"camera {name} intrinsic"
    k = _finite_array(value, (3, 3), what, "bad_calibration")
    if k[1, 0] != 0 or not np.array_equal(k[2], [0.0, 0.0, 1.0]):
        raise FrameError(
            "bad_calibration",
            f"{what} must be a pinhole camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
            f"got {k.tolist()}; send K of the nuScenes calibrated_sensor camera_intrinsic",
        )
    fx, fy = float(k[0, 0]), float(k[1, 1])
    if not (MIN_FOCAL_PX <= fx <= MAX_FOCAL_PX and MIN_FOCAL_PX <= fy <= MAX_FOCAL_PX):
        raise FrameError(
            "bad_calibration",
            f"{what}: focal lengths fx={fx:g}, fy={fy:g} must be between {MIN_FOCAL_PX:g} and "
            f"{MAX_FOCAL_PX:g} pixels; send them in pixels of the image size sent",
        )
    rest = np.abs(k[[0, 0, 1], [1, 2, 2]])
    if float(rest.max()) > MAX_PRINCIPAL_PX:
        raise FrameError(
            "bad_calibration",
            f"{what}: skew and principal point (s, cx, cy) = {k[[0, 0, 1], [1, 2, 2]].tolist()} "
            f"must be within +-{MAX_PRINCIPAL_PX:g} pixels; send them in pixels of the image sent",
        )
    cond = float(np.linalg.cond(k))
    if not cond <= MAX_INTRINSIC_CONDITION:
        raise FrameError(
            "bad_calibration",
            f"{what} is ill-conditioned (condition number {cond:.3g} > "
            f"{MAX_INTRINSIC_CONDITION:g}): the skew or principal point is implausibly large for "
            "the focal lengths; send K in pixels of the image size sent",
        )
    return k


def check_sensor_translation(name: str, value: Any) -> np.ndarray:
    """Sensor-to-ego translation (3,) in metres, each coordinate within
    ``MAX_SENSOR_OFFSET_M``; raises ``bad_calibration`` naming the camera."""
    what = f"camera {name} translation"
    t = _finite_array(value, (3,), what, "bad_calibration")
    if float(np.abs(t).max()) > MAX_SENSOR_OFFSET_M:
        raise FrameError(
            "bad_calibration",
            f"{what} {t.tolist()} puts the camera more than {MAX_SENSOR_OFFSET_M:g} m from the "
            "ego origin; send the sensor-to-ego translation in metres",
        )
    return t


def check_sensor_rotation(name: str, value: Any) -> np.ndarray:
    """Sensor-to-ego rotation, a quaternion [w, x, y, z] of norm 1 to within
    ``QUATERNION_NORM_TOLERANCE`` (normalised where it is used); raises ``bad_calibration``."""
    what = f"camera {name} rotation"
    q = _quaternion(value, what, "bad_calibration")
    n = float(np.linalg.norm(q))
    if not abs(n - 1.0) <= QUATERNION_NORM_TOLERANCE:
        raise FrameError(
            "bad_calibration",
            f"{what} {q.tolist()} has norm {n:.6g}; send a unit quaternion [w, x, y, z] (norm "
            f"1 within {QUATERNION_NORM_TOLERANCE:g})",
        )
    return q


def parse_camera(name: str, cam: Any) -> CameraCalibration:
    """One camera from a :class:`CameraCalibration`, a ``uniad.conventions.Camera`` or a JSON
    dict ``{"intrinsic": 3x3, "translation": [3], "rotation": [4]}``; raises ``bad_calibration``
    naming the camera (``check_intrinsic``, ``check_sensor_translation``,
    ``check_sensor_rotation``: a calibration that registers is one every frame can use).
    """
    if cam is None:
        raise FrameError("bad_calibration", f"camera {name}: no calibration given")
    k = check_intrinsic(name, _field(cam, "intrinsic"))
    t = check_sensor_translation(name, _field(cam, "translation"))
    q = check_sensor_rotation(name, _field(cam, "rotation"))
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


#: The farthest a stream's LiDAR may sit from the ego origin (metres, per axis).
MAX_LIDAR_OFFSET_M = 10.0


def parse_lidar(lidar: Any) -> np.ndarray:
    """A stream's LiDAR -> ego calibration ``{"translation": [3], "rotation": [w, x, y, z]}``
    -> (7,) float64 (translation, unit quaternion); raises ``bad_calibration``."""
    if not isinstance(lidar, Mapping) or set(lidar) != {"translation", "rotation"}:
        got = sorted(lidar) if isinstance(lidar, Mapping) else type(lidar).__name__
        raise FrameError(
            "bad_calibration",
            f"lidar must be {{'translation': [3], 'rotation': [w, x, y, z]}} (the LIDAR_TOP "
            f"calibrated sensor), got {got}",
        )
    t = _finite_array(lidar["translation"], (3,), "lidar translation", "bad_calibration")
    if float(np.abs(t).max()) > MAX_LIDAR_OFFSET_M:
        raise FrameError(
            "bad_calibration",
            f"lidar translation {t.tolist()} is more than {MAX_LIDAR_OFFSET_M:g} m from the ego "
            "origin; send metres in the ego frame",
        )
    q = _quaternion(lidar["rotation"], "lidar rotation", "bad_calibration")
    return np.concatenate([t, q / np.linalg.norm(q)])


#: The frame's CAN signals (``Frame.can_signals``): names, and the largest magnitude accepted.
CAN_SIGNALS: tuple[str, ...] = ("velocity", "acceleration", "rotation_rate")
MAX_CAN_SIGNAL = 1e3


def check_can_signals(signals: Any) -> dict[str, np.ndarray] | None:
    """``None``, or exactly ``{"velocity", "acceleration", "rotation_rate"}`` with 3 finite
    floats each (|value| <= 1e3; m/s, m/s^2, rad/s) -> float64 arrays; raises ``bad_can_bus``."""
    if signals is None:
        return None
    if not isinstance(signals, Mapping) or set(signals) != set(CAN_SIGNALS):
        got = sorted(signals) if isinstance(signals, Mapping) else type(signals).__name__
        raise FrameError(
            "bad_can_bus",
            f"can_bus must have exactly {', '.join(CAN_SIGNALS)} (3 floats each, ego frame), "
            f"got {got}",
        )
    out = {k: _finite_array(signals[k], (3,), f"can_bus {k}", "bad_can_bus") for k in CAN_SIGNALS}
    for k, v in out.items():
        if float(np.abs(v).max()) > MAX_CAN_SIGNAL:
            raise FrameError(
                "bad_can_bus", f"can_bus {k} {v.tolist()} exceeds {MAX_CAN_SIGNAL:g} in magnitude"
            )
    return out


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
_REDUCED_FLAGS = {
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


#: Formats the header reader accepts (Pillow's names); an MPO is a JPEG with more pictures after
#: the first one, which is the one that is decoded.
_HEADER_FORMATS = {"JPEG": "image/jpeg", "MPO": "image/jpeg", "PNG": "image/png"}


def read_image_header(data: bytes) -> tuple[str, tuple[int, int]]:
    """(media type, (height, width)) from a JPEG or PNG header, read with Pillow's lazy
    ``Image.open`` (the header only: no pixel data is decoded or allocated).

    Raises ``FrameError("bad_image")`` when the bytes are not a JPEG or PNG whose header
    parses, and when the header declares more pixels than Pillow's decompression-bomb limit
    (twice ``PIL.Image.MAX_IMAGE_PIXELS``, 178,956,970 pixels by default: such an image is
    refused whatever the caller's own limit is).
    """
    media = image_media_type(bytes(data[:8]))
    if media is None:
        raise FrameError("bad_image", "not a JPEG or PNG file (unknown signature)")
    try:
        with Image.open(io.BytesIO(data), formats=[media.split("/")[1].upper()]) as im:
            fmt, (w, h) = im.format, im.size
    except Image.DecompressionBombError:
        raise FrameError(
            "bad_image",
            f"the header declares more than {2 * (Image.MAX_IMAGE_PIXELS or 0)} pixels",
        ) from None
    except Exception as e:  # UnidentifiedImageError, SyntaxError, struct.error, OSError, ...
        raise FrameError(
            "bad_image", f"the {media} header does not parse ({type(e).__name__}: {e})"
        ) from None
    if fmt not in _HEADER_FORMATS or _HEADER_FORMATS[fmt] != media or h < 1 or w < 1:
        raise FrameError("bad_image", f"the {media} header does not parse ({fmt}, {w}x{h})")
    return media, (int(h), int(w))


def encoded_image_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG or PNG header without decoding (``read_image_header``);
    None where the header does not parse."""
    try:
        return read_image_header(data)[1]
    except FrameError:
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
    size = encoded_image_size(data) if min_hw is not None else None
    return _decode(data, size, min_hw)


def _decode(
    data: bytes, size: tuple[int, int] | None, min_hw: tuple[int, int] | None
) -> np.ndarray:
    """cv2 decode -> RGB; a JPEG of header size ``size`` reduced as far as ``min_hw`` allows."""
    flag = cv2.IMREAD_COLOR
    if min_hw is not None and size is not None and bytes(data[:3]) == _JPEG_SOI:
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
    reduced scale and the returned image is smaller than the size sent.

    Nothing is decoded before the header has been read (``read_image_header``, Pillow) and its
    width x height checked against ``max_pixels``: bytes whose header does not parse, or
    declares more pixels, are refused without allocating the image. A decode whose size is not
    the header's (a file crafted to read differently) is refused as well.
    """
    if not data:
        raise FrameError("bad_image", f"image part {camera!r} is empty; send a JPEG or PNG")
    if image_media_type(data) is None:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} is neither JPEG nor PNG (first bytes {data[:8]!r}); "
            "send the camera image encoded as JPEG or PNG",
        )
    try:
        _, sent = read_image_header(data)
    except FrameError as e:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} was refused before decoding: {e.message}; send the camera "
            f"image as a JPEG or PNG of at most {max_pixels} pixels (UNIAD_MAX_IMAGE_PIXELS)",
        ) from None
    if sent[0] * sent[1] > max_pixels:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} is {sent[1]}x{sent[0]}, more than the "
            f"{max_pixels} pixels allowed (UNIAD_MAX_IMAGE_PIXELS); send a smaller image",
        )
    try:
        rgb = _decode(data, sent, min_hw)
    except Exception as e:
        raise FrameError(
            "bad_image",
            f"image part {camera!r} could not be decoded ({len(data)} bytes): "
            f"{getattr(e, 'message', e)}; the JPEG/PNG is truncated or corrupt",
        ) from None
    if rgb.shape[0] > sent[0] or rgb.shape[1] > sent[1]:  # the decoder read another header
        raise FrameError(
            "bad_image",
            f"image part {camera!r} decodes to {rgb.shape[1]}x{rgb.shape[0]}, not the "
            f"{sent[1]}x{sent[0]} its header declares; the JPEG/PNG is corrupt",
        )
    return rgb, sent

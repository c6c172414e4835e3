"""Invalid frames on the real (exported nano) runtime: a clear FrameError, the state untouched."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import yaw_to_quat
from uniad.runtime.orchestrator import Frame, FrameError, decode_image

T0 = 1_600_000_000_000_000


def _frame(i: int) -> Frame:
    rng = np.random.default_rng(i)
    return Frame(
        images={c: rng.integers(0, 255, (128, 224, 3), dtype=np.uint8) for c in CAMERAS},
        timestamp_us=T0 + i * 500_000,
        command="straight",
        ego_translation=[2.5 * i, 0.0, 0.0],
        ego_rotation=yaw_to_quat(0.0),
    )


def _nan_calibration() -> dict:
    rig = {k: v.to_json() for k, v in default_rig((224, 128)).items()}
    rig["CAM_BACK_LEFT"]["rotation"] = [float("nan"), 0.0, 0.0, 1.0]
    return rig


def test_invalid_frames_raise_and_leave_the_state_untouched(nano_runtime) -> None:
    rt = nano_runtime
    state = rt.new_state({k: v.to_json() for k, v in default_rig((224, 128)).items()})
    for i in range(2):
        state, _ = rt.step(state, _frame(i))
    before = state.to_bytes()

    with pytest.raises(FrameError) as e:
        decode_image(b"\xff\xd8\xff\xe0 truncated jpeg")
    assert e.value.code == "bad_image"

    cases = []
    f = _frame(2)
    del f.images["CAM_FRONT_LEFT"]
    cases.append((f, "missing_camera", "CAM_FRONT_LEFT"))
    f = _frame(2)
    f.images["CAM_BACK"] = f.images["CAM_BACK"][..., :1]
    cases.append((f, "bad_image", "CAM_BACK"))
    f = _frame(2)
    f.calibration = _nan_calibration()
    cases.append((f, "bad_calibration", "CAM_BACK_LEFT rotation"))
    f = _frame(2)
    f.ego_translation = [np.inf, 0.0, 0.0]
    cases.append((f, "bad_pose", "translation"))
    f = _frame(2)
    f.ego_translation = [1e300, 0.0, 0.0]  # finite, but no map frame is that large
    cases.append((f, "bad_pose", "global origin"))
    f = _frame(1)
    cases.append((f, "non_monotonic_timestamp", "reset"))
    for frame, code, words in cases:
        with pytest.raises(FrameError, match=words) as e:
            rt.step(state, frame)
        assert e.value.code == code
        assert state.to_bytes() == before, f"{code} modified the state"
    # the untouched state still continues normally
    state2, res = rt.step(state, _frame(2))
    assert res["frame_index"] == 2 and state.to_bytes() == before


def _rig_json() -> dict:
    return {k: v.to_json() for k, v in default_rig((224, 128)).items()}


#: (camera, field, value, words of the message) of calibrations no frame could use.
IMPLAUSIBLE_CALIBRATIONS = [
    ("CAM_BACK", "intrinsic", [[1, 0, 0], [0, 1, 0], [0, 0, 0]], "pinhole camera matrix"),
    ("CAM_FRONT", "intrinsic", [[1, 1, 1], [1, 1, 1], [0, 0, 1]], "pinhole camera matrix"),
    ("CAM_FRONT", "intrinsic", [[1e-300, 0, 8], [0, 1e-300, 4], [0, 0, 1]], "focal lengths"),
    ("CAM_FRONT", "intrinsic", [[1e30, 0, 8], [0, 1e30, 4], [0, 0, 1]], "focal lengths"),
    ("CAM_BACK_LEFT", "intrinsic", [[0, 0, 8], [0, 0, 4], [0, 0, 1]], "focal lengths"),
    ("CAM_BACK_RIGHT", "intrinsic", [[50, 0, 8], [0, 50, 4], [0, 1, 1]], "pinhole"),
    ("CAM_FRONT", "intrinsic", [[50, 0, 8e6], [0, 50, 4], [0, 0, 1]], "principal point"),
    ("CAM_FRONT", "intrinsic", [[1, 0, 9e5], [0, 1, 9e5], [0, 0, 1]], "ill-conditioned"),
    ("CAM_FRONT_RIGHT", "translation", [1e30, 0, 1.5], "100 m"),
    ("CAM_FRONT_RIGHT", "translation", [0, -101, 1.5], "100 m"),
    ("CAM_BACK", "rotation", [0, 0, 0, 0], "zero quaternion"),
    ("CAM_BACK", "rotation", [1e-300, 0, 0, 0], "zero quaternion"),
    ("CAM_BACK", "rotation", [1e200, 0, 0, 1e200], "unit quaternion"),
    ("CAM_BACK", "rotation", [2.0, 0, 0, 0], "unit quaternion"),
]


@pytest.mark.parametrize(("camera", "field", "value", "words"), IMPLAUSIBLE_CALIBRATIONS)
def test_implausible_calibrations_are_refused(
    nano_runtime, camera: str, field: str, value: list, words: str
) -> None:
    """Singular or implausible calibrations: ``bad_calibration`` naming the camera, both when
    a stream is created and inline in a frame (the state untouched)."""
    rt = nano_runtime
    rig = _rig_json()
    rig[camera][field] = value
    with pytest.raises(FrameError, match=words) as e:
        rt.new_state(rig)
    assert e.value.code == "bad_calibration" and f"camera {camera} {field}" in e.value.message
    state = rt.new_state(_rig_json())
    state, _ = rt.step(state, _frame(0))
    before = state.to_bytes()
    f = _frame(1)
    f.calibration = rig
    with pytest.raises(FrameError, match=words):
        rt.step(state, f)
    assert state.to_bytes() == before


def test_plausible_calibrations_still_register(nano_runtime) -> None:
    """The limits leave real rigs alone: nuScenes at any image size, a slightly non-unit
    quaternion (normalised), skew, a principal point outside a cropped image."""
    from uniad.runtime.validation import parse_calibration

    for size in (None, (1600, 900), (224, 128), (8, 6)):
        parse_calibration({k: v.to_json() for k, v in default_rig(size).items()})
    rig = _rig_json()
    rig["CAM_FRONT"]["rotation"] = [1.005, 0.0, 0.0, 0.0]
    rig["CAM_BACK"]["intrinsic"] = [[900.0, 2.0, -300.0], [0.0, 880.0, 1200.0], [0.0, 0.0, 1.0]]
    rig["CAM_BACK"]["translation"] = [-99.0, 0.0, 100.0]
    state, res = nano_runtime.step(nano_runtime.new_state(rig), _frame(0))
    assert res["frame_index"] == 0


def _declared_jpeg(h: int, w: int, junk: bool) -> bytes:
    """A 16x16 JPEG whose frame header declares h x w, with one stray byte before SOF0."""
    import cv2

    ok, buf = cv2.imencode(".jpg", np.full((16, 16, 3), 90, np.uint8))
    b = bytearray(buf.tobytes())
    i = b.find(b"\xff\xc0")
    b[i + 5 : i + 9] = h.to_bytes(2, "big") + w.to_bytes(2, "big")
    return bytes(b[:i]) + (b"\x00" if junk else b"") + bytes(b[i:])


def test_images_are_refused_on_their_header_without_a_decode(monkeypatch) -> None:
    """``decode_encoded_image`` reads the header with Pillow first: a JPEG with a stray byte
    before its frame header still has its size read; over the limit, or a header that does not
    parse, and OpenCV's decoder is never called."""
    import cv2

    from uniad.runtime import validation
    from uniad.runtime.validation import decode_encoded_image, read_image_header

    calls: list[int] = []
    real = cv2.imdecode

    def spy(buf, flags):
        calls.append(len(buf))
        return real(buf, flags)

    monkeypatch.setattr(validation.cv2, "imdecode", spy)
    assert read_image_header(_declared_jpeg(5000, 4000, junk=True)) == ("image/jpeg", (5000, 4000))
    limit = 4096 * 4096
    for data, words in (
        (_declared_jpeg(5000, 5000, junk=True), "5000x5000"),
        (_declared_jpeg(16000, 16000, junk=True), "more than"),  # Pillow's bomb limit
        (_declared_jpeg(16000, 16000, junk=False), "more than"),
        (b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", "does not parse"),  # no frame header
        (b"\x89PNG\r\n\x1a\n\x00\x00", "does not parse"),
    ):
        with pytest.raises(FrameError, match=words) as e:
            decode_encoded_image("CAM_FRONT", data, limit, (128, 224))
        assert e.value.code == "bad_image" and "CAM_FRONT" in e.value.message
    assert calls == []
    # within the limit the same stray byte decodes as libjpeg reads it, at the header's size
    rgb, sent = decode_encoded_image("CAM_FRONT", _declared_jpeg(64, 48, junk=True), limit)
    assert sent == (64, 48) and rgb.shape == (64, 48, 3) and len(calls) == 1

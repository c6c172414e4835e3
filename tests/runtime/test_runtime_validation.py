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

"""Unit tests of the runtime's numpy pieces: lifecycle, memory bank, RLE, state bytes, validation."""

from __future__ import annotations

import gc

import cv2
import numpy as np
import pytest

from uniad.conventions import CAMERAS, BEVGrid, default_rig
from uniad.geometry import transform, yaw_to_quat
from uniad.runtime.backend import freeze_heap
from uniad.runtime.stream_state import StateError, StreamState
from uniad.runtime.tracker import compensate_refs, output_mask, push_memory, sigmoid, update_tracks
from uniad.runtime.validation import FrameError, decode_image, parse_calibration
from uniad.wire import rle_decode, rle_encode

SYM = {"Nt": 4, "D": 8, "L": 3, "H": 5, "W": 5, "Nd": 3}


def _state() -> StreamState:
    return StreamState.empty("uniad-test", SYM)


def _cands(det: list[float], slots: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scores = np.array(det + slots, np.float32)
    labels = np.arange(len(scores)) % 3
    boxes = np.tile(np.arange(len(scores), dtype=np.float32)[:, None], (1, 9))
    return scores, labels, boxes


def test_birth_needs_new_score_and_takes_lowest_free_slots_in_score_order() -> None:
    st = _state()
    scores, labels, boxes = _cands([0.39, 0.9, 0.45], [0.0] * 4)
    src = update_tracks(st, scores, labels, boxes, num_det=3, dt_s=0.0)
    # 0.39 < TRACK_NEW_SCORE: not born; 0.9 first, then 0.45
    assert src.tolist() == [1, 2, -1, -1]
    assert st.track_ids.tolist() == [1, 2, 0, 0]
    assert st.next_track_id == 3
    assert st.track_mask.tolist() == [True, True, False, False]
    np.testing.assert_array_equal(st.track_boxes[0], boxes[1])
    assert st.track_labels.tolist()[:2] == [labels[1], labels[2]]


def test_miss_keeps_slot_until_track_miss_s_then_frees_it_and_its_memory() -> None:
    st = _state()
    update_tracks(st, *_cands([0.9, 0.0, 0.0], [0.0] * 4), num_det=3, dt_s=0.0)
    push_memory(st, np.ones((4, 8), np.float32))
    assert st.memory_mask[0].tolist() == [0, 0, 1]
    # slot 0 scores 0.2 (< output 0.35): missed 0.5, 1.0, 1.5 s kept (not reported), 2.0 s removed
    for k in range(3):
        update_tracks(st, *_cands([0.0] * 3, [0.2, 0, 0, 0]), num_det=3, dt_s=0.5)
        assert st.track_mask[0] and st.track_ids[0] == 1
        assert not output_mask(st)[0]
        assert st.track_missed_s[0] == pytest.approx(0.5 * (k + 1))
    update_tracks(st, *_cands([0.0] * 3, [0.2, 0, 0, 0]), num_det=3, dt_s=0.5)
    assert not st.track_mask[0] and st.track_ids[0] == 0
    assert not st.memory_mask[0].any() and not st.memory[0].any()


def test_hit_resets_missed_time_and_ids_never_repeat() -> None:
    st = _state()
    update_tracks(st, *_cands([0.9, 0.0, 0.0], [0.0] * 4), num_det=3, dt_s=0.0)
    update_tracks(st, *_cands([0.0] * 3, [0.2, 0, 0, 0]), num_det=3, dt_s=0.5)
    update_tracks(st, *_cands([0.0] * 3, [0.36, 0, 0, 0]), num_det=3, dt_s=0.5)
    assert st.track_missed_s[0] == 0.0 and output_mask(st)[0]
    for _ in range(4):  # removed after 2 s of misses
        update_tracks(st, *_cands([0.0] * 3, [0.1, 0, 0, 0]), num_det=3, dt_s=0.5)
    assert not st.track_mask.any()
    update_tracks(st, *_cands([0.8, 0.0, 0.0], [0.0] * 4), num_det=3, dt_s=0.5)
    assert st.track_ids[0] == 2  # a new id, not 1 again


def _boxes(*rows: tuple[float, float, float]) -> np.ndarray:
    """(N, 9) boxes from (x, y, width) rows (length 4.5 m, the rest 0)."""
    b = np.zeros((len(rows), 9), np.float32)
    for i, (x, y, w) in enumerate(rows):
        b[i, [0, 1, 3, 4]] = x, y, w, 4.5
    return b


def test_an_object_already_tracked_or_just_born_is_not_born_again() -> None:
    st = _state()
    # frame 0: a car at (10, 0); a second detection of it 0.5 m off, scoring lower
    far = (30.0, 0.0, 1.9)
    boxes = _boxes((10.0, 0.0, 1.9), (10.5, 0.0, 1.9), far, *[(0.0, 0.0, 0.0)] * 4)
    update_tracks(
        st, np.array([0.9, 0.8, 0.0] + [0.0] * 4, np.float32), np.zeros(7, np.int64), boxes, 3, 0.0
    )
    assert st.track_ids.tolist() == [1, 0, 0, 0]  # one track for the car
    # frame 1: the track holds the car (slot 0 at 10.2); detections 0.6 m off it (same class:
    # not born), of another class at the same place (born) and 20 m away (born)
    boxes = _boxes(
        (10.8, 0.0, 1.9), (10.8, 0.0, 1.9), far, (10.2, 0.0, 1.9), *[(0.0, 0.0, 0.0)] * 3
    )
    labels = np.array([0, 1, 0, 0, 0, 0, 0])
    scores = np.array([0.9, 0.9, 0.5, 0.8, 0.0, 0.0, 0.0], np.float32)
    src = update_tracks(st, scores, labels, boxes, 3, 0.5)
    assert src.tolist() == [3, 1, 2, -1]
    assert st.track_ids.tolist() == [1, 2, 3, 0]


def test_a_detection_suppressed_as_a_duplicate_suppresses_nothing() -> None:
    st = _state()
    # cars at x = 0, 1.5, 3.0 (1.9 m wide), best first: 1.5 is 0's duplicate; 3.0 is 1.5 m from
    # the suppressed one only, so it is born
    boxes = _boxes((0.0, 0.0, 1.9), (1.5, 0.0, 1.9), (3.0, 0.0, 1.9), *[(0.0, 0.0, 0.0)] * 4)
    scores = np.array([0.9, 0.8, 0.7] + [0.0] * 4, np.float32)
    src = update_tracks(st, scores, np.zeros(7, np.int64), boxes, 3, 0.0)
    assert src.tolist() == [0, 2, -1, -1]


def test_the_younger_of_two_tracks_on_one_object_goes_and_narrow_neighbours_stay() -> None:
    st = _state()
    # three pedestrians (0.6 m wide) born 0.8 m apart: all are born (farther than a width)
    boxes = _boxes((5.0, 0.0, 0.6), (5.0, 0.8, 0.6), (5.0, 1.6, 0.6), *[(0.0, 0.0, 0.0)] * 4)
    update_tracks(
        st, np.array([0.9, 0.8, 0.7] + [0.0] * 4, np.float32), np.zeros(7, np.int64), boxes, 3, 0.0
    )
    assert st.track_ids.tolist() == [1, 2, 3, 0]
    # next frame slot 2 (id 3) drifted onto slot 0's pedestrian (0.2 m) and scores higher: the
    # younger track goes, id 1 stays; slot 1 (0.8 m away) stays
    boxes = _boxes(
        *[(0.0, 0.0, 0.0)] * 3, (5.0, 0.0, 0.6), (5.0, 0.8, 0.6), (5.0, 0.2, 0.6), (0.0, 0.0, 0.0)
    )
    scores = np.array([0.0] * 3 + [0.6, 0.6, 0.9, 0.0], np.float32)
    update_tracks(st, scores, np.zeros(7, np.int64), boxes, 3, 0.5)
    assert st.track_ids.tolist() == [1, 2, 0, 0]
    assert st.track_mask.tolist() == [True, True, False, False]


def test_capacity_is_fixed_lowest_scores_dropped() -> None:
    st = StreamState.empty("uniad-test", {**SYM, "Nt": 2})
    scores = np.array([0.5, 0.95, 0.7, 0.0, 0.0], np.float32)
    src = update_tracks(st, scores, np.zeros(5, np.int64), np.zeros((5, 9), np.float32), 3, 0.0)
    assert src.tolist() == [1, 2]
    assert st.track_mask.shape == (2,)


def test_memory_bank_shifts_newest_last() -> None:
    st = _state()
    st.track_mask[:] = [True, False, True, False]
    for v in (1.0, 2.0, 3.0, 4.0):
        push_memory(st, np.full((4, 8), v, np.float32))
    assert st.memory[0, :, 0].tolist() == [2.0, 3.0, 4.0]
    assert st.memory_mask[0].tolist() == [1, 1, 1]
    assert not st.memory[1].any() and not st.memory_mask[1].any()


def test_compensate_refs_moves_points_with_the_ego() -> None:
    grid = BEVGrid()
    # ego drove 5 m forward and turned 90 deg left: a point 10 m ahead of the old ego is at
    # 5 m ahead in the old heading -> now 5 m to the right (y = -5), x = 0.
    prev2ego_new = np.linalg.inv(transform([5.0, 0.0, 0.0], yaw_to_quat(np.pi / 2)))
    z_range = (-5.0, 3.0)
    ref = np.array([[*grid.normalize(np.array([10.0, 0.0])), (1.0 + 5.0) / 8.0]], np.float32)
    out = compensate_refs(ref, prev2ego_new, grid, z_range)
    xy = grid.denormalize(out[:, :2])[0]
    np.testing.assert_allclose(xy, [0.0, -5.0], atol=1e-4)
    assert out[0, 2] == pytest.approx(6.0 / 8.0)


def test_compensate_refs_applies_velocity_before_the_ego_motion() -> None:
    grid = BEVGrid()
    z_range = (-5.0, 3.0)
    prev2ego_new = np.linalg.inv(transform([5.0, 0.0, 0.0], yaw_to_quat(np.pi / 2)))
    ref = np.array([[*grid.normalize(np.array([10.0, 0.0])), 0.5]], np.float32)
    # 4 m/s along the old y for 0.5 s: (10, 2) in the old frame -> (2, -5) in the new one
    out = compensate_refs(ref, prev2ego_new, grid, z_range, np.array([[0.0, 4.0]]), 0.5)
    np.testing.assert_allclose(grid.denormalize(out[:, :2])[0], [2.0, -5.0], atol=1e-4)
    still = compensate_refs(ref, prev2ego_new, grid, z_range, np.zeros((1, 2)), 0.5)
    np.testing.assert_allclose(still, compensate_refs(ref, prev2ego_new, grid, z_range))


def test_sigmoid_is_stable() -> None:
    x = np.array([-1000.0, 0.0, 1000.0])
    np.testing.assert_allclose(sigmoid(x), [0.0, 0.5, 1.0])


@pytest.mark.parametrize("shape", [(5, 4, 3), (1, 1), (7,)])
def test_rle_round_trip_and_starts_with_zeros(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(1)
    m = rng.random(shape) > 0.6
    runs = rle_encode(m)
    assert sum(runs) == m.size
    np.testing.assert_array_equal(rle_decode(runs, shape), m)


def test_rle_exact_values() -> None:
    m = np.array([[1, 1, 0], [0, 0, 1]], bool)
    assert rle_encode(m) == [0, 2, 3, 1]
    assert rle_encode(np.zeros((2, 2), bool)) == [4]
    with pytest.raises(ValueError, match="cells"):
        rle_decode([1, 2], (2, 2))


def _full_state() -> StreamState:
    rng = np.random.default_rng(3)
    st = StreamState.empty("uniad-test", SYM, parse_calibration(default_rig((64, 36))))
    for name in ("track_query", "track_ref", "track_scores", "track_boxes", "memory", "prev_bev"):
        getattr(st, name)[...] = rng.standard_normal(getattr(st, name).shape)
    st.track_mask[:] = [True, False, True, True]
    st.track_ids[:] = [4, 0, 7, 9]
    st.track_missed_s[:] = [0.0, 0.0, 0.5, 1.5]
    st.prev_bev_valid = True
    st.prev_ego2global = transform([1.0, 2.0, 0.1], yaw_to_quat(0.3))
    st.last_timestamp_us = 1_600_000_000_123_456
    st.next_track_id = 10
    st.frame_index = 17
    st.scene = "scene-0001"
    return st


def test_state_bytes_round_trip_is_exact() -> None:
    st = _full_state()
    back = StreamState.from_bytes(st.to_bytes())
    assert back == st
    assert back.prev_bev.dtype == np.float32 and back.track_ids.dtype == np.int64
    back.track_scores[0] += 1e-7
    assert back != st
    empty = StreamState.empty("uniad-test", SYM)
    assert StreamState.from_bytes(empty.to_bytes()) == empty


def test_state_bytes_rejects_garbage_and_other_models() -> None:
    blob = _full_state().to_bytes()
    with pytest.raises(StateError, match="magic"):
        StreamState.from_bytes(b"hello world, not a state")
    with pytest.raises(StateError):
        StreamState.from_bytes(blob[: len(blob) // 2])
    st = StreamState.from_bytes(blob)
    with pytest.raises(StateError, match="made by model"):
        st.check("uniad-other", SYM)
    with pytest.raises(StateError, match="shape"):
        st.check("uniad-test", {**SYM, "Nt": 5})


def test_decode_image_rgb_and_errors() -> None:
    img = np.zeros((6, 8, 3), np.uint8)
    img[..., 0] = 200  # red
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    out = decode_image(png.tobytes())
    np.testing.assert_array_equal(out, img)
    for bad in (b"", b"\x00not an image"):
        with pytest.raises(FrameError) as e:
            decode_image(bad)
        assert e.value.code == "bad_image"


def test_parse_calibration_errors_name_the_camera() -> None:
    rig = {k: v.to_json() for k, v in default_rig((64, 36)).items()}
    assert set(parse_calibration(rig)) == set(CAMERAS)
    bad = dict(rig)
    bad["CAM_BACK"] = {**rig["CAM_BACK"], "translation": [0.0, float("nan"), 1.0]}
    with pytest.raises(FrameError, match="CAM_BACK translation") as e:
        parse_calibration(bad)
    assert e.value.code == "bad_calibration"
    fewer = {k: v for k, v in rig.items() if k != "CAM_FRONT"}
    with pytest.raises(FrameError, match="CAM_FRONT") as e:
        parse_calibration(fewer)
    assert e.value.code == "bad_calibration"
    bad = dict(rig)
    bad["CAM_FRONT"] = {**rig["CAM_FRONT"], "intrinsic": [[1.0, 0.0], [0.0, 1.0]]}
    with pytest.raises(FrameError, match="shape"):
        parse_calibration(bad)


def test_preprocess_scales_intrinsics_and_normalises() -> None:
    from uniad.conventions import IMAGE_MEAN_RGB, IMAGE_STD_RGB
    from uniad.geometry import project
    from uniad.runtime.preprocess import preprocess_cameras

    rig = parse_calibration(default_rig((64, 36)))
    # a non-contiguous view (every other column of a wider image) of constant colour
    wide = np.zeros((36, 128, 3), np.uint8)
    wide[...] = (10, 120, 250)
    images = {c: wide[:, ::2] for c in CAMERAS}
    imgs, e2i = preprocess_cameras(images, rig, (72, 128))
    assert imgs.shape == (1, 6, 3, 72, 128) and e2i.shape == (1, 6, 4, 4)
    for ch in range(3):
        want = (((10, 120, 250)[ch]) - IMAGE_MEAN_RGB[ch]) / IMAGE_STD_RGB[ch]
        np.testing.assert_allclose(imgs[0, :, ch], want, rtol=1e-5)
    # a point 10 m ahead projects to twice the pixel coordinates of the 64x36 projection
    from uniad.geometry import ego2img

    cam = default_rig((64, 36))["CAM_FRONT"]
    small = ego2img(cam.intrinsic, transform(cam.translation, cam.rotation))
    uv_small, _ = project(small, np.array([[10.0, 0.5, 1.0]]))
    uv_big, _ = project(e2i[0, 0].astype(np.float64), np.array([[10.0, 0.5, 1.0]]))
    np.testing.assert_allclose(uv_big, uv_small * 2.0, rtol=1e-5)


def _jpeg(img: np.ndarray, quality: int = 92, progressive: bool = False) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    if progressive:
        params += [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), params)
    assert ok
    return buf.tobytes()


def _scene_image(h: int, w: int) -> np.ndarray:
    """A smooth image with some structure (gradients and a few blocks)."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 127 // (w + h)], -1).astype(np.uint8)
    img[h // 3 : h // 2, w // 4 : w // 3] = (250, 30, 30)
    img[2 * h // 3 :, w // 2 : 3 * w // 4] = (20, 200, 90)
    return img


def test_encoded_image_size_reads_jpeg_and_png_headers() -> None:
    from uniad.runtime.validation import encoded_image_size

    img = _scene_image(90, 160)
    assert encoded_image_size(_jpeg(img)) == (90, 160)
    assert encoded_image_size(_jpeg(img, progressive=True)) == (90, 160)
    ok, png = cv2.imencode(".png", img)
    assert ok and encoded_image_size(png.tobytes()) == (90, 160)
    for bad in (b"", b"\xff\xd8\xff\xe0", b"GIF89a....", b"\xff\xd8\xff\xda\x00\x02"):
        assert encoded_image_size(bad) is None


def test_jpeg_reduction_keeps_at_least_the_model_size() -> None:
    from uniad.runtime.validation import jpeg_reduction

    assert jpeg_reduction((900, 1600), (128, 224)) == 4  # 225 x 400; 1/8 would be 113 rows
    assert jpeg_reduction((900, 1600), (900, 1600)) == 1
    assert jpeg_reduction((928, 1600), (928, 1600)) == 1
    assert jpeg_reduction((900, 1600), (450, 800)) == 2
    assert jpeg_reduction((1080, 1920), (128, 224)) == 8  # 135 x 240
    assert jpeg_reduction((128, 224), (128, 224)) == 1


def test_reduced_jpeg_decode_matches_full_decode_after_the_resize() -> None:
    """Decoding at 1/4 in the DCT domain, then the model resize, ~= full decode then resize."""
    from uniad.runtime.preprocess import preprocess_cameras

    img = _scene_image(900, 1600)
    data = _jpeg(img)
    small = decode_image(data, (128, 224))
    full = decode_image(data)
    assert small.shape == (225, 400, 3) and full.shape == (900, 1600, 3)
    rig = parse_calibration(default_rig((1600, 900)))
    sent = {c: (900, 1600) for c in CAMERAS}
    a, e2i_a = preprocess_cameras({c: small for c in CAMERAS}, rig, (128, 224), sent)
    b, e2i_b = preprocess_cameras({c: full for c in CAMERAS}, rig, (128, 224))
    np.testing.assert_array_equal(e2i_a, e2i_b)  # the intrinsics follow the size sent
    # the pixels agree to JPEG precision (normalised units: 1 grey level ~ 0.017)
    diff = np.abs(a - b)
    assert float(np.median(diff)) < 0.05 and float(diff.mean()) < 0.1
    # without image_sizes the smaller image would be taken as the size sent
    _, e2i_wrong = preprocess_cameras({c: small for c in CAMERAS}, rig, (128, 224))
    assert not np.allclose(e2i_wrong, e2i_b)
    # PNGs are never reduced
    ok, png = cv2.imencode(".png", img)
    assert ok and decode_image(png.tobytes(), (128, 224)).shape == (900, 1600, 3)


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The JPEG with an APP1 EXIF segment holding only an orientation tag (0x0112)."""
    ifd = (
        (1).to_bytes(2, "little")
        + (0x0112).to_bytes(2, "little")  # tag: orientation
        + (3).to_bytes(2, "little")  # type SHORT
        + (1).to_bytes(4, "little")  # count
        + orientation.to_bytes(2, "little")
        + b"\x00\x00"
        + (0).to_bytes(4, "little")  # no next IFD
    )
    tiff = b"II*\x00" + (8).to_bytes(4, "little") + ifd
    body = b"Exif\x00\x00" + tiff
    app1 = b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body
    return jpeg[:2] + app1 + jpeg[2:]


def test_decode_ignores_exif_orientation_so_the_size_matches_the_intrinsics() -> None:
    from uniad.runtime.validation import encoded_image_size

    img = _scene_image(900, 1600)
    data = _with_exif_orientation(_jpeg(img), 6)  # "rotate 90 degrees clockwise to display"
    # OpenCV on its own applies the tag: the image would arrive as 1600 x 900
    plain = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert plain.shape == (1600, 900, 3)
    assert encoded_image_size(data) == (900, 1600)
    assert decode_image(data).shape == (900, 1600, 3)
    assert decode_image(data, (128, 224)).shape == (225, 400, 3)  # reduced decode, same grid


def test_runtime_checks_image_sizes() -> None:
    from uniad.runtime.validation import check_image_sizes

    imgs = {c: np.zeros((225, 400, 3), np.uint8) for c in CAMERAS}
    assert check_image_sizes(None, imgs) is None
    ok = check_image_sizes({c: (900, 1600) for c in CAMERAS}, imgs)
    assert ok == {c: (900, 1600) for c in CAMERAS}
    for bad in (
        {c: (100, 1600) for c in CAMERAS},  # smaller than the decoded image
        {c: (900,) for c in CAMERAS},
        {c: (900.0, 1600.0) for c in CAMERAS},
    ):
        with pytest.raises(FrameError) as e:
            check_image_sizes(bad, imgs)
        assert e.value.code == "bad_image"
    with pytest.raises(FrameError, match="CAM_BACK_RIGHT") as e:
        check_image_sizes({c: (900, 1600) for c in CAMERAS[:5]}, imgs)
    assert e.value.code == "missing_camera"


def test_config_differences_names_the_keys_and_ignores_fields_one_side_lacks() -> None:
    from uniad.runtime.manifest import config_differences

    a = {"name": "nano", "track": {"num_det_queries": 96, "query_init": "bev_heatmap"}, "x": [1, 2]}
    b = {"name": "nano", "track": {"num_det_queries": 64}, "x": (1, 2)}
    assert config_differences(a, b) == ["track.num_det_queries (96 vs 64)"]
    assert config_differences(a, a) == []
    assert config_differences({"track": {"query_init": "learned"}}, {"track": {}}) == []


def test_normalize_image_matches_the_convention_in_place_or_not() -> None:
    from uniad.conventions import IMAGE_MEAN_RGB, IMAGE_STD_RGB, normalize_image

    img = np.random.default_rng(0).integers(0, 256, (9, 13, 3), dtype=np.uint8)
    want = (img.astype(np.float64) - IMAGE_MEAN_RGB) / IMAGE_STD_RGB
    want = want.transpose(2, 0, 1)
    got = normalize_image(img)
    assert got.shape == (3, 9, 13) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    out = np.full((3, 9, 13), np.nan, np.float32)
    assert normalize_image(img[:, :, :], out=out) is out
    np.testing.assert_array_equal(out, got)


def test_freeze_heap_moves_live_objects_out_of_the_collections() -> None:
    cycle: list = []
    cycle.append(cycle)  # a reference cycle: tracked by the cyclic collector
    try:
        gc.unfreeze()
        assert any(o is cycle for o in gc.get_objects())
        n = freeze_heap()
        # frozen objects still die by reference counting, also in threads of earlier tests, so
        # the count can only have fallen since (CI once saw 688944 -> 688941)
        assert 0 < gc.get_freeze_count() <= n
        assert not any(o is cycle for o in gc.get_objects())  # in the permanent generation
        later: list = []
        later.append(later)
        assert any(o is later for o in gc.get_objects())  # objects made later: collected as usual
    finally:
        gc.unfreeze()

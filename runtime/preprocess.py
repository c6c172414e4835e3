"""Camera preprocessing: resize to the model input, normalise, scale intrinsics, ego2img.

Torch-free (numpy + OpenCV). Images may arrive at any size; the calibration's intrinsics are
for the size sent, so they are scaled by the same factors as the image
(``K[0] *= Wi / w``, ``K[1] *= Hi / h``, the convention of ``uniad.conventions.Camera.scaled``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from uniad.conventions import CAMERAS, BEVGrid, normalize_image
from uniad.geometry import bev_cells_seen, ego2img, transform
from uniad.official import IMAGE_MEAN_BGR, lidar2img, resize_scale
from uniad.runtime.validation import CameraCalibration, FrameError


def resize_image(img: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) uint8 -> (Hi, Wi, 3) uint8; area interpolation when shrinking, else bilinear."""
    hi, wi = size_hw
    h, w = img.shape[:2]
    if (h, w) == (hi, wi):
        return img
    interp = cv2.INTER_AREA if (h > hi and w > wi) else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(img), (wi, hi), interpolation=interp)


def scaled_intrinsic(k: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """3x3 K for an image of ``from_hw`` -> K for the same image resized to ``to_hw``."""
    out = np.asarray(k, dtype=np.float64).copy()
    out[0, :] *= to_hw[1] / from_hw[1]
    out[1, :] *= to_hw[0] / from_hw[0]
    return out


def preprocess_cameras(
    images: Mapping[str, np.ndarray],
    calibration: Mapping[str, CameraCalibration],
    size_hw: tuple[int, int],
    source_hw: Mapping[str, tuple[int, int]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Six validated RGB images + calibration -> the ``bev_encoder`` camera inputs.

    ``source_hw``: per camera, the (h, w) the image was sent at when it was decoded smaller
    (``decode_image(..., min_hw)``); the intrinsics are for that size. Default: the image's own.

    Returns ``images`` (1, 6, 3, Hi, Wi) float32 normalised RGB in CAMERAS order and
    ``ego2img`` (1, 6, 4, 4) float32 projections for the model input size.
    """
    hi, wi = size_hw
    imgs = np.empty((1, len(CAMERAS), 3, hi, wi), np.float32)
    proj = np.empty((1, len(CAMERAS), 4, 4), np.float32)
    for i, name in enumerate(CAMERAS):
        img = images[name]
        cal = calibration[name]
        normalize_image(resize_image(img, size_hw), out=imgs[0, i])
        sent_hw = source_hw[name] if source_hw is not None else (img.shape[0], img.shape[1])
        k = scaled_intrinsic(cal.intrinsic, sent_hw, size_hw)
        sensor2ego = transform(cal.translation.tolist(), cal.rotation.tolist())
        proj[0, i] = ego2img(k, sensor2ego).astype(np.float32)
    return imgs, proj


def preprocess_official(
    images: Mapping[str, np.ndarray],
    calibration: Mapping[str, CameraCalibration],
    lidar2ego: np.ndarray,
    resize_hw: tuple[int, int],
    net_hw: tuple[int, int],
    source_hw: Mapping[str, tuple[int, int]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Six validated RGB images -> the inputs of an official-conventions ``bev_encoder``.

    As the official test pipeline: the image as float32 BGR, resized to ``resize_hw`` with
    bilinear interpolation on the float image (``mmcv.imresize``; skipped at that size), minus
    the caffe means (std 1), zero-padded at the bottom and the right to ``net_hw``; and
    ``lidar2img`` for the resized image (``diag(W/W0, H/H0, 1, 1) @ K4 @ inv(cam2ego) @
    lidar2ego``, float64, then float32). ``source_hw`` as for :func:`preprocess_cameras`.

    Returns ``images`` (1, 6, 3, Hn, Wn) float32 and ``lidar2img`` (1, 6, 4, 4) float64 (the
    graph takes it as float32, as the official model casts it).
    """
    rh, rw = resize_hw
    hn, wn = net_hw
    if rh > hn or rw > wn:
        raise ValueError(f"resize size {resize_hw} exceeds the network input {net_hw}")
    imgs = np.zeros((1, len(CAMERAS), 3, hn, wn), np.float32)
    proj = np.empty((1, len(CAMERAS), 4, 4), np.float64)
    mean = np.asarray(IMAGE_MEAN_BGR, np.float32)
    for i, name in enumerate(CAMERAS):
        bgr = np.ascontiguousarray(images[name][..., ::-1], dtype=np.float32)
        if bgr.shape[:2] != (rh, rw):
            bgr = cv2.resize(bgr, (rw, rh), interpolation=cv2.INTER_LINEAR)
        imgs[0, i, :, :rh, :rw] = (bgr - mean).transpose(2, 0, 1)
        cal = calibration[name]
        img = images[name]
        sent_hw = source_hw[name] if source_hw is not None else (img.shape[0], img.shape[1])
        cam2ego = transform(cal.translation.tolist(), cal.rotation.tolist())
        m = resize_scale(sent_hw, resize_hw) @ lidar2img(cal.intrinsic, cam2ego, lidar2ego)
        proj[0, i] = m
    return imgs, proj


class CellsSeenCheck:
    """``bad_calibration`` if a camera sees more BEV cells than the exported graph computes.

    The spatial cross-attention of a model with ``bev.sca_max_queries`` = K computes K BEV
    queries per camera (the ones it sees); a rig whose camera sees more would lose some.
    Checked once per distinct projection (cached; at most 64 remembered).
    """

    def __init__(self, config: Mapping[str, Any], grid: BEVGrid, size_hw: tuple[int, int]):
        self.bev = dict(config["bev"])
        self.k = int(self.bev.get("sca_max_queries", 0) or 0)
        self.grid = grid
        self.size_hw = size_hw
        self._ok: set[bytes] = set()

    def check(self, e2i: np.ndarray) -> None:
        """``e2i`` (N, 4, 4): ego -> image of each camera at the model input size."""
        if self.k <= 0:
            return
        key = e2i.tobytes()
        if key in self._ok:
            return
        bev = self.bev
        counts = bev_cells_seen(
            e2i,
            self.grid,
            (float(bev["z_range"][0]), float(bev["z_range"][1])),
            int(bev["num_points_in_pillar"]),
            self.size_hw,
        )
        over = [(CAMERAS[i], int(c)) for i, c in enumerate(counts) if c > self.k]
        if over:
            raise FrameError(
                "bad_calibration",
                "with this calibration "
                + ", ".join(f"{cam} sees {c} BEV cells" for cam, c in over)
                + f", more than the {self.k} per camera the model computes "
                "(bev.sca_max_queries); check the intrinsics and extrinsics, or re-export with a "
                "larger sca_max_queries",
            )
        if len(self._ok) > 64:
            self._ok.clear()
        self._ok.add(key)

"""Shared, torch-free conventions of the whole product.

Every package (world, dataset layer, model, export, runtime, service, metrics) imports its
camera order, class names, command names, time constants and BEV grid from here, so that
each of these facts lives exactly once. Only numpy and the standard library are allowed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

# --- cameras ---------------------------------------------------------------------------------
#: Camera order used everywhere (model inputs, manifests, HTTP parts, zenoh payloads).
CAMERAS: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
NUM_CAMERAS = len(CAMERAS)

# --- classes ---------------------------------------------------------------------------------
#: The ten nuScenes detection classes, in the official order (label index = position).
CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
#: The subset of CLASSES that the synthetic world populates.
WORLD_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "bicycle", "pedestrian", "traffic_cone")
#: nuScenes category names of the annotation table, per detection class.
CATEGORY_OF_CLASS: dict[str, str] = {
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "construction_vehicle": "vehicle.construction",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "barrier": "movable_object.barrier",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
}
#: Classes whose motion is forecast as vehicles (the paper merges them for motion metrics).
VEHICLE_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "motorcycle",
    "bicycle",
)
#: Classes that never move (no forecast / occupancy target).
STATIC_CLASSES: tuple[str, ...] = ("barrier", "traffic_cone")


def class_index(name: str) -> int:
    """Label index of a detection class name; raises with the valid names otherwise."""
    try:
        return CLASSES.index(name)
    except ValueError:
        raise ValueError(f"unknown class {name!r}; expected one of {', '.join(CLASSES)}") from None


def class_from_category(category: str) -> str | None:
    """Map a nuScenes category name (e.g. ``vehicle.bus.bendy``) to a detection class, or None."""
    table = {
        "vehicle.car": "car",
        "vehicle.truck": "truck",
        "vehicle.construction": "construction_vehicle",
        "vehicle.bus.rigid": "bus",
        "vehicle.bus.bendy": "bus",
        "vehicle.trailer": "trailer",
        "movable_object.barrier": "barrier",
        "vehicle.motorcycle": "motorcycle",
        "vehicle.bicycle": "bicycle",
        "movable_object.trafficcone": "traffic_cone",
    }
    if category in table:
        return table[category]
    if category.startswith("human.pedestrian"):
        return "pedestrian"
    return None


# --- map -------------------------------------------------------------------------------------
#: MapFormer "thing" classes (instances, one query each) in label order.
MAP_THING_CLASSES: tuple[str, ...] = ("lane_divider", "road_boundary", "ped_crossing")
#: MapFormer "stuff" classes (one query each, a semantic mask).
MAP_STUFF_CLASSES: tuple[str, ...] = ("drivable_area",)
#: All map classes, in the channel order of rasterised BEV map masks.
MAP_CLASSES: tuple[str, ...] = MAP_THING_CLASSES + MAP_STUFF_CLASSES
#: Rasterised line width (metres) of line-like map elements in BEV masks.
MAP_LINE_WIDTH_M = 1.0

# --- commands --------------------------------------------------------------------------------
#: Navigation commands; the index is the official UniAD index (0 right, 1 left, 2 forward).
COMMANDS: tuple[str, ...] = ("right", "left", "straight")
#: The command rule: lateral offset (m) of the ego 3 s ahead that makes a turn command.
COMMAND_LATERAL_THRESHOLD_M = 2.0
COMMAND_HORIZON_S = 3.0


def command_index(name: str) -> int:
    """Official index of a command name; raises with the valid names otherwise."""
    try:
        return COMMANDS.index(name)
    except ValueError:
        raise ValueError(
            f"unknown command {name!r}; expected one of {', '.join(COMMANDS)}"
        ) from None


def command_from_future(lateral_offset_m: float) -> str:
    """The command for an ego whose position 3 s ahead is ``lateral_offset_m`` to the left (+y).

    "right" when the ego ends >= 2 m to the right, "left" when >= 2 m to the left, else
    "straight" (docs/ARCHITECTURE.md, Conventions).
    """
    if lateral_offset_m <= -COMMAND_LATERAL_THRESHOLD_M:
        return "right"
    if lateral_offset_m >= COMMAND_LATERAL_THRESHOLD_M:
        return "left"
    return "straight"


# --- time ------------------------------------------------------------------------------------
KEYFRAME_HZ = 2.0
STEP_S = 0.5  # one keyframe step
MOTION_STEPS = 12  # T: 6 s of forecast
OCC_STEPS = 5  # T_o: now and 4 future steps (2 s)
PLAN_STEPS = 6  # T_p: 3 s of plan
TRACK_NEW_SCORE = 0.4  # a new track id is born at this score
TRACK_OUTPUT_SCORE = 0.35  # a track is reported at this score
TRACK_MISS_S = 2.0  # a track is removed after this long without a detection
#: two tracks (or a track and a new detection) of one class whose centres are closer than this,
#: or than the kept track's width when that is smaller, are one object (the younger one goes)
TRACK_DUPLICATE_M = 2.0
RESET_MAX_GAP_S = 5.0  # a time jump larger than this resets a stream


# --- BEV grid --------------------------------------------------------------------------------
@dataclass(frozen=True)
class BEVGrid:
    """A square bird's-eye-view grid in the ego frame (x forward, y left).

    Arrays on the grid have shape (H, W) = (ny, nx): row ``iy`` indexes y and column ``ix``
    indexes x, and cell (iy, ix) has its centre at
    ``x = x_min + (ix + 0.5) * res_x``, ``y = y_min + (iy + 0.5) * res_y``.
    To draw it with forward up, flip both axes (``arr[::-1, ::-1].T`` puts +x up, +y left).
    """

    x_min: float = -51.2
    x_max: float = 51.2
    y_min: float = -51.2
    y_max: float = 51.2
    nx: int = 200
    ny: int = 200

    @property
    def res_x(self) -> float:
        return (self.x_max - self.x_min) / self.nx

    @property
    def res_y(self) -> float:
        return (self.y_max - self.y_min) / self.ny

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(xs, ys) each (H, W): the ego-frame coordinates of every cell centre."""
        xs = self.x_min + (np.arange(self.nx) + 0.5) * self.res_x
        ys = self.y_min + (np.arange(self.ny) + 0.5) * self.res_y
        gx, gy = np.meshgrid(xs, ys)
        return gx, gy

    def to_index(self, xy: np.ndarray) -> np.ndarray:
        """Continuous (col, row) index of ego-frame points (..., 2) -> (..., 2) floats."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (xy[..., 0] - self.x_min) / self.res_x - 0.5
        row = (xy[..., 1] - self.y_min) / self.res_y - 0.5
        return np.stack([col, row], axis=-1)

    def normalize(self, xy: np.ndarray) -> np.ndarray:
        """Ego-frame points (..., 2) -> [0, 1] grid coordinates (the model's reference points)."""
        xy = np.asarray(xy, dtype=np.float64)
        u = (xy[..., 0] - self.x_min) / (self.x_max - self.x_min)
        v = (xy[..., 1] - self.y_min) / (self.y_max - self.y_min)
        return np.stack([u, v], axis=-1)

    def denormalize(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        x = uv[..., 0] * (self.x_max - self.x_min) + self.x_min
        y = uv[..., 1] * (self.y_max - self.y_min) + self.y_min
        return np.stack([x, y], axis=-1)

    def downsample(self, factor: int) -> BEVGrid:
        """The same extent with ``factor`` times fewer cells per axis."""
        if self.nx % factor or self.ny % factor:
            raise ValueError(f"grid {self.nx}x{self.ny} is not divisible by {factor}")
        return BEVGrid(
            self.x_min, self.x_max, self.y_min, self.y_max, self.nx // factor, self.ny // factor
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "x_range_m": [self.x_min, self.x_max],
            "y_range_m": [self.y_min, self.y_max],
            "shape_hw": [self.ny, self.nx],
            "resolution_m": [self.res_x, self.res_y],
            "frame": "ego (x forward, y left, z up), metres",
            "indexing": "array[iy, ix]; cell centre x = x_min + (ix + 0.5) * res_x",
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BEVGrid:
        (x0, x1), (y0, y1), (ny, nx) = d["x_range_m"], d["y_range_m"], d["shape_hw"]
        return cls(float(x0), float(x1), float(y0), float(y1), int(nx), int(ny))


#: Occupancy and evaluation ranges (the paper's near 30 x 30 m and far 100 x 100 m).
OCC_NEAR_HALF_M = 15.0
OCC_FAR_HALF_M = 50.0

# --- box encoding ----------------------------------------------------------------------------
#: Column order of a 3D box array in the ego frame: centre, size (nuScenes w, l, h), yaw, velocity.
BOX_FIELDS: tuple[str, ...] = ("x", "y", "z", "w", "l", "h", "yaw", "vx", "vy")
BOX_DIM = len(BOX_FIELDS)
#: Columns of vx, vy in a BOX_FIELDS box.
BOX_VELOCITY = slice(BOX_FIELDS.index("vx"), BOX_FIELDS.index("vy") + 1)
#: Column order of the model's box regression (the official UniAD code order):
#: centre x, y in metres, log w, log l, centre z, log h, sin yaw, cos yaw, vx, vy.
BOX_CODE_FIELDS: tuple[str, ...] = (
    "x",
    "y",
    "log_w",
    "log_l",
    "z",
    "log_h",
    "sin",
    "cos",
    "vx",
    "vy",
)
BOX_CODE_DIM = len(BOX_CODE_FIELDS)
#: Columns of vx, vy in a box code.
BOX_CODE_VELOCITY = slice(BOX_CODE_FIELDS.index("vx"), BOX_CODE_FIELDS.index("vy") + 1)


def encode_boxes(boxes: np.ndarray) -> np.ndarray:
    """(N, 9) boxes in BOX_FIELDS order -> (N, 10) regression targets in BOX_CODE_FIELDS order."""
    b = np.asarray(boxes, dtype=np.float32).reshape(-1, BOX_DIM)
    out = np.stack(
        [
            b[:, 0],
            b[:, 1],
            np.log(np.maximum(b[:, 3], 1e-3)),
            np.log(np.maximum(b[:, 4], 1e-3)),
            b[:, 2],
            np.log(np.maximum(b[:, 5], 1e-3)),
            np.sin(b[:, 6]),
            np.cos(b[:, 6]),
            b[:, 7],
            b[:, 8],
        ],
        axis=1,
    )
    return out.astype(np.float32)


def decode_boxes(code: np.ndarray) -> np.ndarray:
    """(N, 10) regression output -> (N, 9) boxes in BOX_FIELDS order."""
    c = np.asarray(code, dtype=np.float32).reshape(-1, BOX_CODE_DIM)
    out = np.stack(
        [
            c[:, 0],
            c[:, 1],
            c[:, 4],
            np.exp(np.clip(c[:, 2], -5, 5)),
            np.exp(np.clip(c[:, 3], -5, 5)),
            np.exp(np.clip(c[:, 5], -5, 5)),
            np.arctan2(c[:, 6], c[:, 7]),
            c[:, 8],
            c[:, 9],
        ],
        axis=1,
    )
    return out.astype(np.float32)


# --- image normalisation ---------------------------------------------------------------------
#: ImageNet mean / std (RGB, 0-255) used by the model's input normalisation.
IMAGE_MEAN_RGB = (123.675, 116.28, 103.53)
IMAGE_STD_RGB = (58.395, 57.12, 57.375)
_MEAN = np.asarray(IMAGE_MEAN_RGB, dtype=np.float32)
_STD = np.asarray(IMAGE_STD_RGB, dtype=np.float32)
#: ``(x - mean) / std`` as ``x * _SCALE + _BIAS`` per channel, shaped for a (3, H, W) result
_SCALE = (1.0 / _STD).astype(np.float32)[:, None, None]
_BIAS = (-_MEAN / _STD).astype(np.float32)[:, None, None]


def normalize_image(img: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32, ``(x - IMAGE_MEAN_RGB) / IMAGE_STD_RGB``.

    Written into ``out`` (a (3, H, W) float32 array, e.g. one camera of the graph input) when
    given: one multiply from the transposed view and one add, 0.06 ms for a 224 x 128 image
    against 0.29 ms for subtract, divide and a transposing copy (build machine, scratch timing);
    the values agree to 2.4e-7.
    """
    h, w = img.shape[:2]
    if out is None:
        out = np.empty((3, h, w), np.float32)
    np.multiply(img.transpose(2, 0, 1), _SCALE, out=out)
    out += _BIAS
    return out


# --- the default camera rig ------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """One camera's calibration: intrinsic K for ``image_size_wh``, sensor-to-ego extrinsics."""

    name: str
    intrinsic: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,) sensor -> ego, metres
    rotation: np.ndarray  # (4,) quaternion [w, x, y, z], sensor -> ego
    image_size_wh: tuple[int, int]

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera with intrinsics for an image resized to ``width`` x ``height``."""
        sx = width / self.image_size_wh[0]
        sy = height / self.image_size_wh[1]
        k = self.intrinsic.astype(np.float64).copy()
        k[0, :] *= sx
        k[1, :] *= sy
        return Camera(self.name, k, self.translation, self.rotation, (width, height))

    def to_json(self) -> dict[str, Any]:
        """The HTTP / zenoh calibration form of this camera."""
        return {
            "intrinsic": self.intrinsic.tolist(),
            "translation": self.translation.tolist(),
            "rotation": self.rotation.tolist(),
        }


@lru_cache(maxsize=1)
def _rig_json() -> dict[str, Any]:
    with resources.files("uniad.data").joinpath("nuscenes_rig.json").open() as f:
        return json.load(f)


def default_rig(image_size_wh: tuple[int, int] | None = None) -> dict[str, Camera]:
    """The real nuScenes rig (car n015, scene-0061), optionally scaled to another image size."""
    d = _rig_json()
    native = (int(d["image_size_wh"][0]), int(d["image_size_wh"][1]))
    rig = {}
    for name in CAMERAS:
        c = d["cameras"][name]
        cam = Camera(
            name,
            np.asarray(c["intrinsic"], dtype=np.float64),
            np.asarray(c["sensor2ego_translation"], dtype=np.float64),
            np.asarray(c["sensor2ego_rotation_wxyz"], dtype=np.float64),
            native,
        )
        rig[name] = cam.scaled(*image_size_wh) if image_size_wh else cam
    return rig


def conventions_dict() -> dict[str, Any]:
    """Everything a manifest records about conventions (cameras, classes, frames, time)."""
    return {
        "cameras": list(CAMERAS),
        "classes": list(CLASSES),
        "map_classes": list(MAP_CLASSES),
        "map_thing_classes": list(MAP_THING_CLASSES),
        "commands": list(COMMANDS),
        "output_frame": "ego frame at the frame's timestamp: x forward, y left, z up, metres; "
        "yaw radians counter-clockwise from +x",
        "quaternion_order": "wxyz",
        "box_fields": list(BOX_FIELDS),
        "box_code_fields": list(BOX_CODE_FIELDS),
        "step_s": STEP_S,
        "motion_steps": MOTION_STEPS,
        "occ_steps": OCC_STEPS,
        "plan_steps": PLAN_STEPS,
        "image_mean_rgb": list(IMAGE_MEAN_RGB),
        "image_std_rgb": list(IMAGE_STD_RGB),
        "track_new_score": TRACK_NEW_SCORE,
        "track_output_score": TRACK_OUTPUT_SCORE,
        "track_miss_s": TRACK_MISS_S,
        "track_duplicate_m": TRACK_DUPLICATE_M,
    }


#: Map thing queries with a max class score below this are masked out of motion: the value the
#: model is trained with (``uniad.model.clip``) and the runtime's default (manifest ``runtime``
#: ``motion_map_score``).
MAP_QUERY_SCORE = 0.3

"""Request and response bodies of the HTTP API (``XCreate`` in, ``XPublic`` out).

The same JSON travels over zenoh (calibration puts, frame metas, results, error objects), so
the zenoh server validates with these models too. Numbers must be finite; calibrations must
name exactly the six cameras of ``uniad.conventions.CAMERAS``.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from uniad.conventions import CAMERAS
from uniad.runtime.validation import (
    MAX_FOCAL_PX,
    MAX_INTRINSIC_CONDITION,
    MAX_LIDAR_OFFSET_M,
    MAX_PRINCIPAL_PX,
    MAX_SENSOR_OFFSET_M,
    MIN_FOCAL_PX,
    QUATERNION_NORM_TOLERANCE,
    FrameError,
    parse_camera,
    parse_lidar,
)

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec2 = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Quat = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
# --- stream ids (issue 29 part A): one grammar for HTTP paths and zenoh keys ------------------
#: 1-128 letters, digits, '_', '-', '.', the first not a '.': never '.' or '..' (which
#: URL-normalising clients rewrite) nor a hidden-file name; no '/', wildcards, spaces or control
#: characters (a zenoh key chunk and a URL path segment as they are).
_STREAM_ID = r"[A-Za-z0-9_\-][A-Za-z0-9_\-.]{0,127}"
#: The grammar as a JSON-schema / OpenAPI pattern (ECMA-262: ``$`` is the end of the input;
#: pydantic's Rust regex reads it the same way).
STREAM_ID_PATTERN = rf"^{_STREAM_ID}$"
#: The grammar for Python code, anchored with ``\A...\Z`` (Python's ``$`` also matches before a
#: trailing newline); match with :func:`valid_stream_id`.
STREAM_ID_RE = re.compile(rf"\A{_STREAM_ID}\Z")
STREAM_ID_RULE = "1-128 letters, digits, '_', '-', '.', not starting with '.' (so not '.' or '..')"


def valid_stream_id(value: object) -> bool:
    """True when ``value`` is a stream id of the one grammar (``STREAM_ID_RE``, fullmatch)."""
    return isinstance(value, str) and STREAM_ID_RE.fullmatch(value) is not None


def _unit_quaternion(q: list[float]) -> list[float]:
    if not np.isfinite(q).all() or float(np.linalg.norm(q)) < 1e-6:
        raise ValueError(f"rotation {q} is not a quaternion [w, x, y, z] with non-zero norm")
    return q


# --- calibration (the runtime's checks, uniad.runtime.validation.parse_camera, as a schema) ---
_Focal = Annotated[float, Field(ge=MIN_FOCAL_PX, le=MAX_FOCAL_PX, allow_inf_nan=False)]
_Pixel = Annotated[float, Field(ge=-MAX_PRINCIPAL_PX, le=MAX_PRINCIPAL_PX, allow_inf_nan=False)]
_Zero = Annotated[float, Field(ge=0.0, le=0.0)]
_One = Annotated[float, Field(ge=1.0, le=1.0)]
#: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
Intrinsic = tuple[
    tuple[_Focal, _Pixel, _Pixel], tuple[_Zero, _Focal, _Pixel], tuple[_Zero, _Zero, _One]
]
_Metres = Annotated[
    float, Field(ge=-MAX_SENSOR_OFFSET_M, le=MAX_SENSOR_OFFSET_M, allow_inf_nan=False)
]
_QuatPart = Annotated[
    float,
    Field(ge=-1.0 - QUATERNION_NORM_TOLERANCE, le=1.0 + QUATERNION_NORM_TOLERANCE),
]


class CameraCalibration(BaseModel):
    """One camera: 3x3 intrinsic for the image size sent, sensor-to-ego translation (m) and
    rotation quaternion [w, x, y, z] (nuScenes ``calibrated_sensor`` convention). A
    calibration is refused at registration (422) unless it is one every frame can use: the
    intrinsic a well-conditioned pinhole matrix (condition number at most 1e10), the camera
    within 100 m of the ego origin, the rotation a unit quaternion (norm 1 +- 0.01)."""

    model_config = ConfigDict(extra="forbid")

    intrinsic: Intrinsic = Field(
        description=f"pinhole K [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels of the image "
        f"size sent: {MIN_FOCAL_PX:g} <= fx, fy <= {MAX_FOCAL_PX:g}; |s|, |cx|, |cy| <= "
        f"{MAX_PRINCIPAL_PX:g}; condition number at most {MAX_INTRINSIC_CONDITION:g}"
    )
    translation: list[_Metres] = Field(
        min_length=3,
        max_length=3,
        description=f"sensor-to-ego [x, y, z] in metres, each within +-{MAX_SENSOR_OFFSET_M:g}",
    )
    rotation: list[_QuatPart] = Field(
        min_length=4,
        max_length=4,
        description=f"sensor-to-ego quaternion [w, x, y, z] of norm 1 (within "
        f"{QUATERNION_NORM_TOLERANCE:g}; it is normalised)",
    )


class Rig(BaseModel):
    """The six cameras' calibrations, exactly the cameras of ``uniad.conventions.CAMERAS``."""

    model_config = ConfigDict(extra="forbid")

    CAM_FRONT: CameraCalibration
    CAM_FRONT_RIGHT: CameraCalibration
    CAM_FRONT_LEFT: CameraCalibration
    CAM_BACK: CameraCalibration
    CAM_BACK_LEFT: CameraCalibration
    CAM_BACK_RIGHT: CameraCalibration

    @model_validator(mode="after")
    def _plausible(self) -> Rig:
        """The runtime's own checks (the condition number, which no schema can say)."""
        for name in CAMERAS:
            try:
                parse_camera(name, getattr(self, name).model_dump())
            except FrameError as e:
                raise ValueError(e.message) from None
        return self

    def to_calibration(self) -> dict[str, dict[str, Any]]:
        """The runtime's calibration dict: camera -> {intrinsic, translation, rotation} lists."""
        return {name: getattr(self, name).model_dump(mode="json") for name in CAMERAS}


assert tuple(Rig.model_fields) == CAMERAS  # one camera list, in uniad.conventions


class LidarCalibration(BaseModel):
    """The LIDAR_TOP calibrated sensor: LiDAR-to-ego translation (m) and rotation [w, x, y, z]."""

    model_config = ConfigDict(extra="forbid")

    translation: list[_Metres] = Field(
        min_length=3,
        max_length=3,
        description=f"LiDAR-to-ego [x, y, z] in metres, each within +-{MAX_LIDAR_OFFSET_M:g}",
    )
    rotation: list[_QuatPart] = Field(
        min_length=4, max_length=4, description="LiDAR-to-ego quaternion [w, x, y, z] of norm 1"
    )

    @model_validator(mode="after")
    def _plausible(self) -> LidarCalibration:
        try:
            parse_lidar(self.model_dump())
        except FrameError as e:
            raise ValueError(e.message) from None
        return self


class StreamCreate(BaseModel):
    """``PUT /v1/streams/{id}`` body and the zenoh ``{prefix}/{id}/calibration`` payload."""

    model_config = ConfigDict(extra="forbid")

    cameras: Rig
    lidar: LidarCalibration | None = Field(
        default=None,
        description="the stream's LIDAR_TOP calibration; an official-conventions model works in "
        "the LiDAR frame and uses it (default: the model's, manifest runtime.lidar2ego); other "
        "models ignore it",
    )

    def to_calibration(self) -> dict[str, dict[str, Any]]:
        """The runtime's calibration dict: camera -> {intrinsic, translation, rotation} lists."""
        return self.cameras.to_calibration()


class EgoPose(BaseModel):
    """Ego-to-global pose (nuScenes ``ego_pose`` convention)."""

    model_config = ConfigDict(extra="forbid")

    translation: Vec3
    rotation: Quat

    @field_validator("rotation")
    @classmethod
    def _rotation(cls, v: list[float]) -> list[float]:
        return _unit_quaternion(v)


class CanSignals(BaseModel):
    """The ego's CAN bus signals at a frame, ego frame (nuScenes ``can_bus`` pose message)."""

    model_config = ConfigDict(extra="forbid")

    velocity: Vec3 = Field(description="m/s")
    acceleration: Vec3 = Field(description="m/s^2")
    rotation_rate: Vec3 = Field(description="rad/s")


#: Longest ``FrameMeta.request_id`` (issue 29 part D).
MAX_REQUEST_ID = 128


class FrameMeta(BaseModel):
    """The ``meta`` part of a frame (HTTP multipart) or the meta fields of a zenoh frame."""

    model_config = ConfigDict(extra="forbid")

    timestamp: int = Field(ge=0, le=2**62, description="microseconds")
    command: Literal["right", "left", "straight"]
    ego_pose: EgoPose
    reset: bool = Field(default=False, description="start the stream's temporal state afresh")
    scene: str | None = Field(
        default=None, max_length=256, description="scene name (a change resets)"
    )
    cameras: Rig | None = Field(
        default=None, description="inline calibration: replaces the stream's calibration"
    )
    include_map: bool = Field(default=False, description="add the online map to the result")
    include_occupancy: bool = Field(default=True, description="run OccFormer and add occupancy")
    can_bus: CanSignals | None = Field(
        default=None,
        description="the ego's CAN signals at this frame; an official-conventions model puts "
        "them in its can_bus input (without them: estimated from the poses); others ignore them",
    )
    # issue 29 part D: a client-chosen id echoed in the result (and zenoh error objects)
    request_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_REQUEST_ID,
        description="client-chosen id of this frame (1-128 characters), echoed as the "
        "result's request_id so that a client can match a result to its request",
    )


class ErrorDetail(BaseModel):
    code: str = Field(description="machine-readable error code, e.g. unknown_stream")
    message: str = Field(description="what was wrong and how to fix it")


class ErrorPublic(BaseModel):
    """Every error answer: ``{"error": {"code", "message"}}``."""

    error: ErrorDetail


class StreamPublic(BaseModel):
    """Status of a registered stream."""

    stream_id: str
    created: bool = Field(description="true when this request created the stream")
    frames_processed: int
    last_timestamp: int | None
    live_tracks: int
    queue_depth: int
    idle_s: float
    cameras: list[str]


class StreamListPublic(BaseModel):
    streams: list[StreamPublic]


class StateRestoredPublic(BaseModel):
    stream_id: str
    restored_bytes: int
    created: bool


class TrackPublic(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: int
    label: str
    score: float
    center: Vec3
    size: Vec3
    yaw: float
    velocity: Vec2


class ModePublic(BaseModel):
    probability: float
    trajectory: list[Vec2]


class ForecastPublic(BaseModel):
    track_id: int
    modes: list[ModePublic]


class OccupancyPublic(BaseModel):
    model_config = ConfigDict(extra="allow")
    times_s: list[float]
    resolution_m: Any
    range_m: Any
    shape: list[int]
    encoding: str
    data: Any


class PlanPublic(BaseModel):
    model_config = ConfigDict(extra="allow")
    command: str
    trajectory: list[Vec2]
    trajectory_raw: list[Vec2]


class ResultPublic(BaseModel):
    """One frame's result (docs/ARCHITECTURE.md "Result"); identical over HTTP and zenoh."""

    model_config = ConfigDict(extra="allow")
    stream_id: str
    request_id: str | None = Field(
        default=None, description="the frame's meta request_id; null when it had none"
    )
    frame_index: int
    timestamp: int
    model: dict[str, Any]
    timing_ms: dict[str, float]
    tracks: list[TrackPublic]
    forecasts: list[ForecastPublic]
    occupancy: OccupancyPublic | None = None
    map: Any | None = None
    plan: PlanPublic


class GraphFilePublic(BaseModel):
    model_config = ConfigDict(extra="allow")
    file: str
    size_bytes: int
    sha256: str


class RuntimePublic(BaseModel):
    """How the service runs the export (``GET /v1/models`` ``runtime``)."""

    provider: str | None = Field(
        default=None, description="onnxruntime execution provider: cpu or openvino"
    )
    precision: str | None = Field(
        default=None,
        description="what was asked: auto (the export's per-graph choice), fp32 or bf16",
    )
    graph_precision: dict[str, str] | None = Field(
        default=None, description="what each graph runs at: fp32 or bf16"
    )
    overlap: bool = Field(description="independent graphs run side by side on a second thread")


class ModelsPublic(BaseModel):
    """``GET /v1/models``: the summary of the served export's ``manifest.json``."""

    model_config = ConfigDict(extra="allow")
    name: str
    version: str
    config: str | None = None
    created: str | None = None
    graphs: dict[str, GraphFilePublic]
    classes: list[str] | None = None
    map_classes: list[str] | None = None
    commands: list[str] | None = None
    grid: dict[str, Any] | None = None
    training: dict[str, Any] | None = None
    runtime: RuntimePublic | None = None


class HealthPublic(BaseModel):
    status: str = Field(description="ok (/healthz) or ready (/readyz)")

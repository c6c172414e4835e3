"""Request and response bodies of the HTTP API (``XCreate`` in, ``XPublic`` out).

The same JSON travels over zenoh (calibration puts, frame metas, results, error objects), so
the zenoh server validates with these models too. Numbers must be finite; calibrations must
name exactly the six cameras of ``uniad.conventions.CAMERAS``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from uniad.conventions import CAMERAS

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec2 = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Quat = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
Row3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Row3], Field(min_length=3, max_length=3)]
#: Stream ids travel in URL paths and zenoh keys: no '/', no wildcards, no spaces.
STREAM_ID_PATTERN = r"^[A-Za-z0-9_\-.]{1,128}$"


def _unit_quaternion(q: list[float]) -> list[float]:
    if not np.isfinite(q).all() or float(np.linalg.norm(q)) < 1e-6:
        raise ValueError(f"rotation {q} is not a quaternion [w, x, y, z] with non-zero norm")
    return q


class CameraCalibration(BaseModel):
    """One camera: 3x3 intrinsic for the image size sent, sensor-to-ego translation (m) and
    rotation quaternion [w, x, y, z] (nuScenes ``calibrated_sensor`` convention)."""

    model_config = ConfigDict(extra="forbid")

    intrinsic: Mat3
    translation: Vec3
    rotation: Quat

    @field_validator("rotation")
    @classmethod
    def _rotation(cls, v: list[float]) -> list[float]:
        return _unit_quaternion(v)

    @field_validator("intrinsic")
    @classmethod
    def _intrinsic(cls, v: list[list[float]]) -> list[list[float]]:
        k = np.asarray(v, dtype=np.float64)
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(
                f"intrinsic focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}"
            )
        return v


class Rig(BaseModel):
    """The six cameras' calibrations, exactly the cameras of ``uniad.conventions.CAMERAS``."""

    model_config = ConfigDict(extra="forbid")

    CAM_FRONT: CameraCalibration
    CAM_FRONT_RIGHT: CameraCalibration
    CAM_FRONT_LEFT: CameraCalibration
    CAM_BACK: CameraCalibration
    CAM_BACK_LEFT: CameraCalibration
    CAM_BACK_RIGHT: CameraCalibration

    def to_calibration(self) -> dict[str, dict[str, Any]]:
        """The runtime's calibration dict: camera -> {intrinsic, translation, rotation} lists."""
        return {name: getattr(self, name).model_dump() for name in CAMERAS}


assert tuple(Rig.model_fields) == CAMERAS  # one camera list, in uniad.conventions


class StreamCreate(BaseModel):
    """``PUT /v1/streams/{id}`` body and the zenoh ``{prefix}/{id}/calibration`` payload."""

    model_config = ConfigDict(extra="forbid")

    cameras: Rig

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

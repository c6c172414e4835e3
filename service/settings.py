"""Service settings: command-line flags and ``UNIAD_*`` environment variables, validated.

One ``Settings`` object configures the HTTP app, the zenoh session and the engine. Defaults are
loopback-safe (HTTP on 127.0.0.1, zenoh listening on tcp/127.0.0.1:7447, multicast scouting
always off); every limit must be positive, and zenoh endpoints must look like
``tcp/HOST:PORT`` so that a typo fails at start-up instead of inside the zenoh session.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from pydantic import Field, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from uniad.runtime.providers import PRECISIONS, PROVIDER_CHOICES
from uniad.wire import check_endpoint

#: A zenoh key-expression prefix: chunks of ``[A-Za-z0-9_\-.]`` separated by ``/``, no wildcards.
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_\-.]+(/[A-Za-z0-9_\-.]+)*$")


def _split_list(value: object) -> object:
    """Accept ``a,b`` strings (environment variables) as well as lists for list settings."""
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


class Settings(BaseSettings):
    """Everything ``uniad serve`` can be told; environment variables use the ``UNIAD_`` prefix."""

    model_config = SettingsConfigDict(env_prefix="UNIAD_", extra="ignore")

    models_dir: Path | None = Field(
        default=None, description="exported model directory (manifest.json); None = bundled model"
    )
    host: str = Field(default="127.0.0.1", description="HTTP bind address")
    port: int = Field(default=8000, ge=0, le=65535, description="HTTP port (0 = any free port)")
    zenoh_enabled: bool = Field(default=True, description="open the zenoh session")
    zenoh_listen: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="zenoh listen endpoints"
    )
    zenoh_connect: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="zenoh endpoints to connect to"
    )
    zenoh_prefix: str = Field(default="uniad", description="zenoh key prefix")
    threads: int | None = Field(
        default=None, ge=1, description="onnxruntime intra-op threads per session (None = auto)"
    )
    provider: str = Field(
        default="auto",
        description="onnxruntime execution provider: auto (openvino where installed, else "
        "cpu), cpu or openvino",
    )
    precision: str = Field(
        default="auto",
        description="graph precision: auto (each graph as its export names it where openvino "
        "and AMX bf16 are here, else fp32), fp32, or bf16 with the openvino provider",
    )
    max_concurrent_streams: int = Field(
        default=2, ge=1, description="streams whose frames run at the same time (worker threads)"
    )
    max_queue_per_stream: int = Field(
        default=8, ge=1, description="frames waiting or running per stream before 503"
    )
    max_queue_total: int = Field(
        default=64, ge=1, description="frames waiting or running in total before 503"
    )
    max_streams: int = Field(default=256, ge=1, description="registered streams before 503")
    stream_idle_s: float = Field(
        default=600.0, gt=0, description="a stream without requests for this long is removed"
    )
    max_body_bytes: int = Field(
        default=32 * 1024 * 1024, ge=1024, description="largest accepted request body (413 above)"
    )
    max_image_pixels: int = Field(
        default=4096 * 4096, ge=1, description="largest accepted decoded image (width x height)"
    )
    fast_decode: bool = Field(
        default=True,
        description="decode large JPEGs at 1/2, 1/4 or 1/8 scale (libjpeg DCT scaling) when "
        "that still covers the model input size; false: full decode, then resize",
    )
    decode_threads: int = Field(
        default=0,
        ge=0,
        description="threads that decode a frame's six images in parallel (0 = one per CPU "
        "core, at most six; 1 = decode in the stream's worker thread)",
    )
    request_timeout_s: float = Field(
        default=120.0, gt=0, description="longest wait for a frame's result before 503"
    )
    retry_after_s: int = Field(default=1, ge=1, description="Retry-After of 503 answers")
    api_key: str | None = Field(
        default=None, description="when set, HTTP requests need the header X-API-Key"
    )
    log_level: str = Field(default="info", description="uvicorn log level")

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _lists(cls, v: object) -> object:
        return _split_list(v)

    @field_validator("zenoh_listen", "zenoh_connect")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        return [check_endpoint(e) for e in v]

    @field_validator("provider", "precision")
    @classmethod
    def _choice(cls, v: str, info: ValidationInfo) -> str:
        v = v.strip().lower()
        choices = PROVIDER_CHOICES if info.field_name == "provider" else PRECISIONS
        if v not in choices:
            raise ValueError(f"unknown {info.field_name} {v!r}; choose one of {', '.join(choices)}")
        return v

    @field_validator("zenoh_prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        v = v.strip().strip("/")
        if not _PREFIX_RE.match(v):
            raise ValueError(
                f"invalid zenoh prefix {v!r}: use key chunks of letters, digits, '_', '-', '.' "
                "separated by '/', without wildcards (e.g. 'uniad' or 'fleet/car7')"
            )
        return v

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        v = v.strip()
        if not v:
            raise ValueError("host must not be empty; use 127.0.0.1 (local) or 0.0.0.0 (container)")
        return v

    @field_validator("api_key")
    @classmethod
    def _api_key(cls, v: str | None) -> str | None:
        if v is not None and not v.strip():
            return None  # UNIAD_API_KEY="" means no key
        return v

    @field_validator("log_level")
    @classmethod
    def _log_level(cls, v: str) -> str:
        v = v.lower()
        if v not in {"critical", "error", "warning", "info", "debug", "trace"}:
            raise ValueError(f"invalid log level {v!r}: expected critical|error|warning|info|debug")
        return v

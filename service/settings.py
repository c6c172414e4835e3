"""Service settings: command-line flags and ``UNIAD_*`` environment variables, validated.

One ``Settings`` object configures the HTTP app, the zenoh session and the engine. Defaults are
loopback-safe (HTTP on 127.0.0.1, zenoh listening on tcp/127.0.0.1:7447, multicast scouting
always off); every limit must be positive, and zenoh endpoints must look like
``tcp/HOST:PORT`` so that a typo fails at start-up instead of inside the zenoh session.
"""

from __future__ import annotations

import ipaddress
import re
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from uniad.runtime.providers import PRECISIONS, PROVIDER_CHOICES
from uniad.wire import check_endpoint

#: A zenoh key-expression prefix: chunks of ``[A-Za-z0-9_\-.]`` separated by ``/``, no wildcards.
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_\-.]+(/[A-Za-z0-9_\-.]+)*$")


def zenoh_usernames(dictionary: str) -> list[str]:
    """The user names of a zenoh user/password dictionary (``user:password`` lines; part D)."""
    return [
        line.split(":", 1)[0].strip()
        for line in dictionary.splitlines()
        if ":" in line and line.split(":", 1)[0].strip()
    ]


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for a zenoh endpoint on 127.0.0.0/8, [::1] or localhost (part D)."""
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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
        "that still covers the model input size; false: full decode, then resize (always "
        "for a model converted from the official checkpoint, whose pipeline resizes the full "
        "image)",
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
    # --- issue 29 part B (images): the viewer's last-frame image cache ---
    image_cache_bytes: int = Field(
        default=64 * 1024 * 1024,
        ge=0,
        description="bytes of the last frames' encoded images kept for the viewer's camera "
        "endpoint, over all streams together; beyond it the least recently updated streams' "
        "images are dropped (their camera endpoint answers 404 no_frame); 0 = keep none",
    )
    # --- end of part B ---
    # --- issue 29 part A (snapshots): the largest accepted state snapshot ---------------------
    # A snapshot's size follows from the model's shapes: 0.69 MiB for the bundled nano model,
    # 3.2 MiB for tiny, 39.8 MiB (41,764,493 bytes) for base, where both this limit and
    # UNIAD_MAX_BODY_BYTES (HTTP) must be raised, e.g. to 48 MiB (50331648).
    max_state_bytes: int = Field(
        default=8 * 1024 * 1024,
        ge=1024,
        description="largest accepted state snapshot, PUT .../state over HTTP and the zenoh "
        "state query alike (413 payload_too_large above)",
    )
    # --- issue 29 part C (HTTP): read timeouts, Host allow-list, cross-origin refusal ---------
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="a request's line and headers must arrive within this many seconds of the "
        "connection opening or of the request's first byte; otherwise the connection is closed",
    )
    body_timeout_s: float = Field(
        default=60.0,
        gt=0,
        description="a request's whole body must arrive within this many seconds of its "
        "headers; otherwise 408 request_timeout and the connection is closed",
    )
    allowed_hosts: Annotated[list[str] | None, NoDecode] = Field(
        default=None,
        description="Host header names HTTP answers (400 bad_host otherwise; '*.example.com' "
        "wildcards, '*' = any); unset: localhost, 127.0.0.1, [::1] and UNIAD_HOST",
    )
    allowed_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="origins (scheme://host[:port]) besides the service's own whose browser "
        "pages may send POST/PUT/DELETE (403 cross_origin otherwise); '*' = any",
    )
    # --- end of part C ---
    # --- issue 29 part D (zenoh access control): zenoh's own authentication and ACL ----------
    zenoh_auth_file: Path | None = Field(
        default=None,
        description="zenoh user/password dictionary (one 'user:password' line per peer): when "
        "set, a zenoh peer without one of these logins gets no session, and the generated "
        "access control lets these users use the service's keys only",
    )
    zenoh_user: str | None = Field(
        default=None,
        description="the service's own zenoh user name, presented on the links it opens "
        "(UNIAD_ZENOH_CONNECT to a router or peer that authenticates)",
    )
    zenoh_password: SecretStr | None = Field(
        default=None, description="the password of UNIAD_ZENOH_USER"
    )
    zenoh_acl_file: Path | None = Field(
        default=None,
        description="a JSON5 file with zenoh's access_control object (enabled, "
        "default_permission, rules, subjects, policies); replaces the generated one",
    )
    zenoh_tls_root_ca: Path | None = Field(
        default=None,
        description="PEM CA certificate for tls/ endpoints; with UNIAD_ZENOH_TLS_CERT and _KEY "
        "peers must present a client certificate it signed (mTLS)",
    )
    zenoh_tls_cert: Path | None = Field(
        default=None, description="PEM certificate of the service for tls/ endpoints"
    )
    zenoh_tls_key: Path | None = Field(
        default=None, description="PEM private key of UNIAD_ZENOH_TLS_CERT"
    )
    zenoh_allow_unauthenticated: bool = Field(
        default=False,
        description="allow UNIAD_API_KEY together with zenoh listening beyond loopback without "
        "zenoh authentication (every zenoh peer can then use every stream)",
    )
    # --- end of part D ---
    # --- cluster (docs/SCALING.md): workers on one zenoh network, state in a store -----------
    zenoh_mode: str = Field(
        default="peer",
        description="zenoh session mode: peer (listens on UNIAD_ZENOH_LISTEN) or client (only "
        "connects to UNIAD_ZENOH_CONNECT, a zenoh router: the cluster topology)",
    )
    cluster_store: str | None = Field(
        default=None,
        description="Redis URL (redis://HOST:PORT/DB) of the cluster's state store; when set "
        "this process is a cluster worker: it announces itself with a zenoh liveliness token, "
        "owns the streams that rendezvous-hash to it, forwards the others to their owner and "
        "writes every stream's snapshot to the store after each frame",
    )
    worker_id: str | None = Field(
        default=None,
        description="this worker's name in the cluster (letters, digits, '_', '-', '.'); "
        "unset: HOSTNAME-PID",
    )

    @field_validator("zenoh_mode")
    @classmethod
    def _zenoh_mode(cls, v: str) -> str:
        v = v.strip().lower()
        if v not in ("peer", "client"):
            raise ValueError(f"invalid zenoh mode {v!r}: peer or client")
        return v

    @field_validator("cluster_store")
    @classmethod
    def _cluster_store(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        v = v.strip()
        if not re.fullmatch(r"rediss?://[^\s/]+(/\d+)?", v):
            raise ValueError(
                f"invalid cluster store {re.sub(r'//[^@]*@', '//***@', v)!r}: use a Redis URL, "
                "redis://[USER:PASSWORD@]HOST:PORT/DB"
            )
        return v

    @field_validator("worker_id")
    @classmethod
    def _worker_id(cls, v: str | None) -> str | None:
        if v is not None and not re.fullmatch(r"[A-Za-z0-9_\-][A-Za-z0-9_\-.]{0,63}", v):
            raise ValueError(
                f"invalid worker id {v!r}: 1-64 letters, digits, '_', '-', '.' (not first)"
            )
        return v

    @model_validator(mode="after")
    def _cluster(self) -> Settings:
        if self.cluster_store is not None and not self.zenoh_enabled:
            raise ValueError(
                "UNIAD_CLUSTER_STORE needs zenoh (the workers find each other and forward "
                "frames over it): drop --no-zenoh / UNIAD_ZENOH_ENABLED=false"
            )
        if self.zenoh_mode == "client" and not self.zenoh_connect:
            raise ValueError(
                "UNIAD_ZENOH_MODE=client needs UNIAD_ZENOH_CONNECT (the zenoh router, e.g. "
                "tcp/127.0.0.1:7447 of `uniad router`)"
            )
        return self

    @property
    def cluster_worker_id(self) -> str:
        """This worker's id: ``worker_id``, else HOSTNAME-PID (sanitised)."""
        if self.worker_id:
            return self.worker_id
        import os
        import socket

        host = re.sub(r"[^A-Za-z0-9_\-]", "-", socket.gethostname())[:40] or "worker"
        return f"{host}-{os.getpid()}"

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _lists(cls, v: object) -> object:
        return _split_list(v)

    # part C: the Host and Origin allow-lists
    @field_validator("allowed_hosts", "allowed_origins", mode="before")
    @classmethod
    def _host_lists(cls, v: object) -> object:
        return _split_list(v)

    @field_validator("allowed_hosts")
    @classmethod
    def _hosts(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return None
        out = []
        for h in v:
            h = h.strip().lower()
            if ":" in h and not h.startswith("["):
                h = f"[{h}]"  # an IPv6 literal, as it appears in a Host header
            if "*" in h[1:] or (h.startswith("*") and h != "*" and not h.startswith("*.")):
                raise ValueError(f"invalid host pattern {h!r}: use a name, '*.example.com' or '*'")
            out.append(h)
        return out

    @field_validator("allowed_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        out = []
        for o in v:
            o = o.strip().lower().rstrip("/")
            if o != "*" and not re.fullmatch(r"https?://[^/?#\s]+", o):
                raise ValueError(
                    f"invalid origin {o!r}: use scheme://host[:port], e.g. https://console.example"
                )
            out.append(o)
        return out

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

    # --- part D: zenoh access control ---------------------------------------------------------
    @field_validator("zenoh_user")
    @classmethod
    def _zenoh_user(cls, v: str | None) -> str | None:
        if v is not None and (not v.strip() or ":" in v):
            raise ValueError(f"invalid zenoh user {v!r}: a non-empty name without ':'")
        return v

    @field_validator(
        "zenoh_auth_file", "zenoh_acl_file", "zenoh_tls_root_ca", "zenoh_tls_cert", "zenoh_tls_key"
    )
    @classmethod
    def _readable(cls, v: Path | None, info: ValidationInfo) -> Path | None:
        if v is None:
            return None
        name = f"UNIAD_{info.field_name.upper()}"
        try:
            text = v.read_bytes()
        except OSError as e:
            raise ValueError(f"{name}={v} cannot be read ({e.strerror or e})") from None
        if info.field_name == "zenoh_auth_file" and not zenoh_usernames(
            text.decode("utf-8", "replace")
        ):
            raise ValueError(
                f"{name}={v} has no 'user:password' line; write one line per zenoh login"
            )
        if info.field_name == "zenoh_acl_file":
            import zenoh

            try:
                zenoh.Config().insert_json5("access_control", text.decode("utf-8"))
            except Exception as e:
                raise ValueError(
                    f"{name}={v} is not a zenoh access_control object ({e}); see "
                    "docs/SERVICE.md for an example"
                ) from None
        return v.resolve()

    @model_validator(mode="after")
    def _zenoh_access(self) -> Settings:
        if self.zenoh_password is not None and not self.zenoh_user:
            raise ValueError("UNIAD_ZENOH_PASSWORD needs UNIAD_ZENOH_USER")
        if (self.zenoh_tls_cert is None) != (self.zenoh_tls_key is None):
            raise ValueError("UNIAD_ZENOH_TLS_CERT and UNIAD_ZENOH_TLS_KEY go together")
        if (
            self.api_key
            and self.zenoh_enabled
            and not self.zenoh_authenticated
            and not self.zenoh_allow_unauthenticated
            and not all(is_loopback_endpoint(e) for e in self.zenoh_listen)
        ):
            raise ValueError(
                f"UNIAD_API_KEY protects HTTP only, and zenoh listens on {self.zenoh_listen} "
                "without authentication: every zenoh peer could use every stream. Set "
                "UNIAD_ZENOH_AUTH_FILE (zenoh logins) or UNIAD_ZENOH_TLS_ROOT_CA, _CERT and _KEY "
                "with tls/ endpoints (client certificates), listen on tcp/127.0.0.1, turn zenoh "
                "off (UNIAD_ZENOH_ENABLED=false / --no-zenoh), or accept it with "
                "UNIAD_ZENOH_ALLOW_UNAUTHENTICATED=true"
            )
        return self

    @property
    def zenoh_mtls(self) -> bool:
        """Client certificates are required on tls/ and quic/ endpoints."""
        return None not in (self.zenoh_tls_root_ca, self.zenoh_tls_cert, self.zenoh_tls_key)

    @property
    def zenoh_authenticated(self) -> bool:
        """Every zenoh link the service accepts is authenticated: logins, or client
        certificates on every listener (an ACL file alone authenticates nobody: its rules may
        name interfaces or allow by default)."""
        tls_only = all(e.startswith(("tls/", "quic/")) for e in self.zenoh_listen)
        return bool(self.zenoh_auth_file or (self.zenoh_mtls and tls_only))

    # --- end of part D ---

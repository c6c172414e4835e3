"""Prometheus metrics of one service instance (its own registry, so tests can run several).

Exposed at ``GET /metrics``: requests and errors by transport and code, latency histograms per
stage (``decode`` and every runtime stage, ``total``, ``queue``), live streams and queue depth.
"""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

#: Latency buckets (seconds) from 1 ms to 60 s: CPU frames of the nano model take 10 ms - 1 s.
_BUCKETS = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
    60.0,
)


class Metrics:
    """Counters, histograms and gauges of the service; ``render()`` gives the text format."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "uniad_requests_total",
            "Requests handled, by transport, route and status",
            ["transport", "route", "status"],
            registry=r,
        )
        self.errors = Counter(
            "uniad_errors_total",
            "Error answers, by transport and error code",
            ["transport", "code"],
            registry=r,
        )
        self.frames = Counter(
            "uniad_frames_total",
            "Frames that produced a result, by transport",
            ["transport"],
            registry=r,
        )
        self.request_seconds = Histogram(
            "uniad_request_duration_seconds",
            "Request latency as the transport sees it",
            ["transport", "route"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.stage_seconds = Histogram(
            "uniad_stage_duration_seconds",
            "Per-frame latency of each processing stage",
            ["stage"],
            buckets=_BUCKETS,
            registry=r,
        )
        self.live_streams = Gauge("uniad_live_streams", "Registered streams", registry=r)
        self.queue_depth = Gauge(
            "uniad_queue_depth", "Jobs waiting or running over all streams", registry=r
        )

    def bind_gauges(
        self, live_streams: Callable[[], float], queue_depth: Callable[[], float]
    ) -> None:
        """Read the gauges from the engine at scrape time."""
        self.live_streams.set_function(live_streams)
        self.queue_depth.set_function(queue_depth)

    def observe_stages(self, timing_ms: dict[str, float]) -> None:
        for stage, ms in timing_ms.items():
            if isinstance(ms, int | float):
                self.stage_seconds.labels(stage=stage).observe(float(ms) / 1000.0)

    def error(self, transport: str, code: str) -> None:
        self.errors.labels(transport=transport, code=code).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)

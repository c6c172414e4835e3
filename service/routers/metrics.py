"""``/metrics``: Prometheus text format (requests, errors, stage latencies, streams, queue)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from uniad.service.deps import ApiKey, MetricsDep

router = APIRouter(tags=["metrics"], dependencies=ApiKey)


@router.get("/metrics", response_class=Response)
def get_metrics(metrics: MetricsDep) -> Response:
    """All counters, histograms and gauges of this instance."""
    return Response(metrics.render(), media_type=metrics.content_type)

"""Property-based run of schemathesis against the live service's /openapi.json: whatever a
client sends within (or around) the schema, the service never answers with a 5xx (other than
a 503 overload answer), every error has the ``{"error": {"code", "message"}}`` shape, and every
answer conforms to the schema (status, content type, body, headers).

Bounded (``MAX_EXAMPLES`` per operation, derandomised) to stay well under a minute on two
cores; random bodies rarely decode as images, so the model itself seldom runs. The operations
are driven with hypothesis directly (schemathesis' pytest plugin does not load with this
pytest), one test per operation.
"""

from __future__ import annotations

from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.specs.openapi import checks

pytestmark = pytest.mark.slow
MAX_EXAMPLES = 25
#: Every answer conforms to the schema: documented status, content type, body schema, headers
#: and ``Allow`` of a 405. (Positive-data acceptance is not among them: a schema cannot say
#: which bytes are a state snapshot, or which JPEGs decode.)
CONFORMANCE = [
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
    checks.response_headers_conformance,
    checks.allow_header_conformance,
]
#: Operations of the contract (the test fails if the schema loses one).
OPERATIONS = [
    "GET /healthz", "GET /readyz", "GET /metrics", "GET /v1/models", "GET /v1/streams",
    "PUT /v1/streams/{stream_id}", "GET /v1/streams/{stream_id}", "DELETE /v1/streams/{stream_id}",
    "POST /v1/streams/{stream_id}/frames", "GET /v1/streams/{stream_id}/state",
    "PUT /v1/streams/{stream_id}/state", "GET /viewer", "GET /v1/streams/{stream_id}/bev.png",
    "GET /v1/streams/{stream_id}/cameras/{camera}",
]  # fmt: skip


@pytest.fixture(scope="module")
def operations(live_service) -> dict[str, Any]:
    schema = schemathesis.openapi.from_url(f"{live_service.url}/openapi.json")
    ops = {}
    for result in schema.get_all_operations():
        op = result.ok()
        ops[f"{op.method.upper()} {op.path}"] = op
    return ops


def test_schema_lists_every_operation(operations) -> None:
    assert sorted(operations) == sorted(OPERATIONS)


@pytest.mark.parametrize("label", OPERATIONS)
def test_no_server_error(operations, live_service, label: str) -> None:
    op = operations[label]
    seen: list[int] = []

    @given(data=st.data())
    @settings(
        max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
        suppress_health_check=list(HealthCheck),
    )  # fmt: skip
    def run(data: st.DataObject) -> None:
        case = data.draw(op.as_strategy())
        response = case.call(base_url=live_service.url, timeout=60)
        seen.append(response.status_code)
        case.validate_response(response, checks=CONFORMANCE)
        assert response.status_code < 500 or response.status_code == 503, (
            f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}"
        )
        if response.status_code >= 400:
            body = response.json()
            assert set(body) == {"error"} and {"code", "message"} <= set(body["error"]), body

    run()
    assert seen, f"no request was made for {label}"

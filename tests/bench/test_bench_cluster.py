"""CI smoke run of ``uniad bench --cluster 2``: local clusters of 1 and 2 workers (Redis,
``uniad router``, ``uniad serve``), then the failover; it writes its report (no timing assert)."""

from __future__ import annotations

import json

import pytest

from uniad.cli import main
from uniad.service.cluster_local import redis_server_binary


@pytest.mark.slow
@pytest.mark.skipif(
    redis_server_binary() is None,
    reason="redis-server is not installed (apt-get install redis-server; .ci/run installs it)",
)
def test_bench_cluster_writes_report(small_world, tmp_path) -> None:
    out = tmp_path / "bench"
    rc = main(
        ["bench", "--cluster", "2", "--out", str(out), "--data", str(small_world),
         "--streams", "2", "--service-frames", "3", "--threads", "1"]
    )  # fmt: skip
    assert rc == 0
    report = json.loads((out / "bench_cluster.json").read_text())
    runs = {(r["transport"], r["workers"]): r for r in report["runs"]}
    assert set(runs) == {(t, k) for t in ("http", "zenoh") for k in (1, 2)}
    assert all(r["frames"] == 6 and r["lost"] == 0 for r in runs.values())
    assert all(r["over_one_worker"] is not None for r in runs.values())
    fo = report["failover"]
    assert set(fo["pause_s"]) == {"http", "zenoh"} and all(v > 0 for v in fo["pause_s"].values())
    assert "failover" in (out / "bench_cluster.md").read_text()

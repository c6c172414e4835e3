"""bench.machine: a matmul peak of a slow dtype is measured on a matrix that fits the time budget."""

from __future__ import annotations

from uniad.bench.machine import PEAK_MATMUL_BUDGET_S, PEAK_MATMUL_MIN_N, peak_matmul_size


def test_a_fast_dtype_keeps_the_full_size() -> None:
    # 2048^3 at 80 GFLOP/s: 0.21 s, within the budget
    assert peak_matmul_size(2048, 80.0) == 2048
    assert peak_matmul_size(2048, 0.0) == 2048  # no probe rate: nothing to predict from


def test_a_slow_dtype_is_measured_on_the_largest_matrix_within_the_budget() -> None:
    # emulated bf16 at 0.2 GFLOP/s: 2048^3 would take 86 s a matmul
    n = peak_matmul_size(2048, 0.2)
    assert n % 64 == 0 and PEAK_MATMUL_MIN_N <= n < 2048
    assert 2.0 * n**3 / 0.2e9 <= PEAK_MATMUL_BUDGET_S < 2.0 * (n + 64) ** 3 / 0.2e9
    assert peak_matmul_size(2048, 1e-4) == PEAK_MATMUL_MIN_N  # never below the probe's size

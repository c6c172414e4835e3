"""The numpy collision optimizer (uniad/planning.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uniad.conventions import BEVGrid
from uniad.planning import (
    obstacle_points,
    occupancy_step_for_plan_step,
    optimize_plan,
    plan_cost,
)

GRID = BEVGrid(-25.6, 25.6, -25.6, 25.6, 100, 100)  # 0.512 m cells
TO, TP = 5, 6


def _straight(speed: float = 4.0) -> np.ndarray:
    t = (np.arange(TP) + 1) * 0.5
    return np.stack([speed * t, np.zeros(TP)], -1).astype(np.float32)


def _blob(cx: float, cy: float, half: float) -> np.ndarray:
    xs, ys = GRID.cell_centers()
    return (np.abs(xs - cx) <= half) & (np.abs(ys - cy) <= half)


def _min_clearance(plan: np.ndarray, occ: np.ndarray) -> np.ndarray:
    xs, ys = GRID.cell_centers()
    out = []
    for t in range(len(plan)):
        m = occ[occupancy_step_for_plan_step(t, occ.shape[0])]
        if not m.any():
            out.append(np.inf)
            continue
        d = np.hypot(xs[m] - plan[t, 0], ys[m] - plan[t, 1])
        out.append(d.min())
    return np.asarray(out)


def test_step_mapping() -> None:
    # plan 0.5 .. 3 s onto occupancy 0 .. 2 s: the matching step, then the last one
    assert [occupancy_step_for_plan_step(t, TO) for t in range(TP)] == [1, 2, 3, 4, 4, 4]
    assert occupancy_step_for_plan_step(3, 1) == 0


def test_obstacle_on_the_plan_is_avoided_and_the_cost_decreases() -> None:
    plan = _straight()
    occ = np.zeros((TO, *GRID.shape), bool)
    occ[3] = _blob(6.2, 0.3, 0.8)  # on waypoint 2 (6 m, 1.5 s), slightly off-centre
    before = plan_cost(plan, plan, occ, GRID)
    out = optimize_plan(plan, occ, GRID)
    after = plan_cost(out, plan, occ, GRID)
    assert out.shape == plan.shape and out.dtype == np.float32
    assert after < 0.5 * before
    clearance_before = _min_clearance(plan, occ)[2]
    clearance_after = _min_clearance(out, occ)[2]
    assert clearance_before < 0.6 and clearance_after > 1.5  # pushed off the obstacle
    # the other waypoints see no occupied cell within 5 m of them and stay
    far = [t for t in range(TP) if len(obstacle_points(plan, occ, GRID)[t]) == 0]
    assert far and np.array_equal(out[far], plan[far])


def test_obstacle_exactly_centred_on_a_waypoint_is_escaped() -> None:
    """Zero gradient on top of a symmetric obstacle: the negative-curvature step gets out."""
    xs, ys = GRID.cell_centers()
    plan = _straight().astype(np.float64)
    ix = int(np.argmin(np.abs(xs[0] - 6.0)))
    iy = int(np.argmin(np.abs(ys[:, 0] - 0.0)))
    plan[2] = [xs[0, ix], ys[iy, 0]]  # exactly on a cell centre
    occ = np.zeros((TO, *GRID.shape), bool)
    occ[3, iy, ix] = True
    out = optimize_plan(plan, occ, GRID)
    assert np.hypot(*(out[2] - plan[2])) > 1.0
    assert plan_cost(out, plan, occ, GRID) < plan_cost(plan, plan, occ, GRID)


def test_empty_occupancy_leaves_the_plan_unchanged() -> None:
    plan = _straight()
    out = optimize_plan(plan, np.zeros((TO, *GRID.shape), bool), GRID)
    np.testing.assert_array_equal(out, plan)
    # occupied cells farther than d = 5 m from every waypoint do not count either
    occ = np.zeros((TO, *GRID.shape), bool)
    occ[:, _blob(-15.0, 15.0, 2.0)] = True
    np.testing.assert_array_equal(optimize_plan(plan, occ, GRID), plan)


def test_float_occupancy_is_thresholded() -> None:
    plan = _straight()
    prob = np.zeros((TO, *GRID.shape), np.float32)
    prob[3][_blob(6.2, 0.3, 0.8)] = 0.4  # below 0.5: free
    np.testing.assert_array_equal(optimize_plan(plan, prob, GRID), plan)
    prob[3][_blob(6.2, 0.3, 0.8)] = 0.9
    assert not np.array_equal(optimize_plan(plan, prob, GRID), plan)


def test_bad_inputs_are_named() -> None:
    occ = np.zeros((TO, *GRID.shape), bool)
    with pytest.raises(ValueError, match=r"plan must be \(T_p, 2\)"):
        optimize_plan(np.zeros((TP, 3)), occ, GRID)
    with pytest.raises(ValueError, match="occupancy must be"):
        optimize_plan(_straight(), np.zeros((TO, 10, 10), bool), GRID)
    with pytest.raises(ValueError, match="sigma > 0"):
        optimize_plan(_straight(), occ, GRID, sigma=0.0)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.floats(0.0, 0.3),
    speed=st.floats(0.0, 8.0),
    lateral=st.floats(-3.0, 3.0),
)
def test_never_increases_the_cost(seed: int, density: float, speed: float, lateral: float) -> None:
    rng = np.random.default_rng(seed)
    occ = rng.random((TO, *GRID.shape)) < density
    plan = _straight(speed)
    plan[:, 1] += np.linspace(0, lateral, TP, dtype=np.float32)
    plan += rng.normal(0, 0.3, plan.shape).astype(np.float32)
    out = optimize_plan(plan, occ, GRID)
    assert np.all(np.isfinite(out))
    assert plan_cost(out, plan, occ, GRID) <= plan_cost(plan, plan, occ, GRID) + 1e-9

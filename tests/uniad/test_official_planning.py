"""The official collision optimizer (uniad/official_planning.py): the obstacle points as the
official code selects them, the cost's minimum against a closed form and a brute-force search,
IPOPT's inertia correction, and recorded IPOPT solutions of the official cost."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.official_planning import (
    ALPHA_COLLISION,
    NORMALIZER_DENOMINATOR,
    OCC_GRID,
    SIGMA,
    _next_delta,
    _Problem,
    collision_optimize,
    ipopt_unconstrained,
    obstacle_points,
    occupancy_step_for_plan_step,
)

WEIGHT = ALPHA_COLLISION / (NORMALIZER_DENOMINATOR * SIGMA)  # ~1.994


def _empty() -> np.ndarray:
    return np.zeros((1, 5, 1, 200, 200), np.int64)


def _far_plan() -> np.ndarray:
    """Six waypoints far from everything the tests occupy (and from each other's points)."""
    return np.array([[40.0, 40.0 - 3 * t] for t in range(6)], np.float32)


def test_the_official_constants() -> None:
    assert OCC_GRID.shape == (200, 200) and OCC_GRID.res_x == 0.5 and OCC_GRID.x_min == -50.0
    assert WEIGHT == pytest.approx(5.0 / 2.507)
    assert [occupancy_step_for_plan_step(t, 5) for t in range(6)] == [1, 2, 3, 4, 4, 4]


def test_obstacles_are_cell_centres_truncated_toward_zero() -> None:
    occ = _empty()
    # (row iy, column ix) -> centre (x, y) = (-50 + (ix + 0.5) / 2, -50 + (iy + 0.5) / 2)
    cells = [(100, 101), (99, 98), (97, 102), (103, 96), (100, 100)]
    for iy, ix in cells:
        occ[0, 1, 0, iy, ix] = 1
    plan = _far_plan()
    plan[0] = (0.0, 0.0)
    pts = obstacle_points(plan, occ)
    want = []
    for iy, ix in sorted(cells):  # row-major order, as torch.nonzero
        cx, cy = -50 + (ix + 0.5) * 0.5, -50 + (iy + 0.5) * 0.5
        want.append((np.trunc(cx), np.trunc(cy)))
    np.testing.assert_array_equal(pts[0], np.array(want))
    # (0.75, 0.25) and (-0.75, -0.25) and (0.25, 0.25) all land on the origin
    assert sum((p == (0.0, 0.0)).all() for p in pts[0]) == 3
    assert all(len(p) == 0 for p in pts[1:])


def test_each_plan_step_uses_its_occupancy_step_and_the_strict_radius() -> None:
    occ = _empty()
    for s in range(5):
        occ[0, s, 0, 100 + 2 * s, 100] = 1  # y = 0.25 + s m -> truncated s
    plan = np.zeros((6, 2), np.float32)
    pts = obstacle_points(plan[None], occ)
    for t in range(6):
        s = occupancy_step_for_plan_step(t, 5)
        np.testing.assert_array_equal(pts[t], [[0.0, float(s)]])
    occ = _empty()
    occ[0, 1, 0, 100, 110] = 1  # x 5.25 -> 5: squared distance exactly 25, excluded
    occ[0, 1, 0, 106, 108] = 1  # (4.25, 3.25) -> (4, 3): 25, excluded
    occ[0, 1, 0, 104, 108] = 1  # (4.25, 2.25) -> (4, 2): 20, kept
    np.testing.assert_array_equal(obstacle_points(plan, occ)[0], [[4.0, 2.0]])


def test_no_obstacle_returns_the_raw_plan() -> None:
    occ = _empty()
    occ[0, :, 0, 0:5, 0:5] = 1  # far corner
    plan = _far_plan()
    out, ran = collision_optimize(plan[None], occ)
    assert not ran and out.dtype == np.float32
    np.testing.assert_array_equal(out, plan)


def test_one_obstacle_against_the_closed_form() -> None:
    """With one point the cost is convex (2 - w > 0): the minimum lies on the line from the
    point through the raw waypoint, at u > 0 from the waypoint with 2u = w (d + u) e^-(d+u)^2/2."""
    occ = _empty()
    occ[0, 2, 0, 104, 102] = 1  # centre (1.25, 2.25) -> obstacle (1, 2); plan step 1 sees it
    plan = _far_plan()
    plan[1] = (1.6, 2.3)
    out, ran = collision_optimize(plan, occ)
    assert ran
    np.testing.assert_array_equal(np.delete(out, 1, 0), np.delete(plan, 1, 0))
    b, r = np.array([1.0, 2.0]), plan[1].astype(np.float64)
    d = float(np.linalg.norm(r - b))

    def fprime(u: float) -> float:
        return 2 * u - WEIGHT * (d + u) * np.exp(-((d + u) ** 2) / 2)

    lo, hi = 0.0, 3.0
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if fprime(mid) < 0 else (lo, mid)
    want = r + lo * (r - b) / d
    np.testing.assert_allclose(out[1], want, atol=2e-6)


def test_a_few_obstacles_against_a_brute_force_search() -> None:
    """Obstacles on one side of the waypoint: one basin; the solution is the grid minimum."""
    occ = _empty()
    for iy, ix in [
        (104, 102),
        (106, 98),
        (102, 100),
        (106, 102),
    ]:  # (1, 2), (-1, 3), (0, 1), (1, 3)
        occ[0, 3, 0, iy, ix] = 1
    plan = _far_plan()
    plan[2] = (0.4, 0.2)
    out, ran = collision_optimize(plan, occ)
    pts = obstacle_points(plan, occ)[2]
    prob = _Problem(plan[2:3].astype(np.float64), [pts], WEIGHT, SIGMA)
    g = np.arange(-4.0, 4.0, 0.005)
    gx, gy = np.meshgrid(g + 0.4, g + 0.2)
    cand = np.stack([gx.ravel(), gy.ravel()], -1)
    cost = ((cand - plan[2]) ** 2).sum(-1)
    for p in pts:
        cost = cost + WEIGHT * np.exp(-((cand - p) ** 2).sum(-1) / 2)
    best = cand[np.argmin(cost)]
    assert ran and np.abs(out[2] - best).max() <= 0.005
    assert prob.value(out[2:3].astype(np.float64)) <= cost.min() + 1e-9


def test_solutions_are_local_minima_and_never_cost_more() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        occ = _empty()
        occ[0, :, 0] = rng.random((5, 200, 200)) < 0.2
        plan = np.cumsum(rng.normal([0, 1.5], [0.5, 1.0], (6, 2)), 0).astype(np.float32)
        out, ran = collision_optimize(plan, occ)
        assert ran
        prob = _Problem(plan.astype(np.float64), obstacle_points(plan, occ), WEIGHT, SIGMA)
        x = out.astype(np.float64)
        g, h = prob.gradient_hessian(x)
        assert np.abs(g).max() < 1e-4  # float32 rounding of the output
        assert (np.linalg.eigvalsh(h) > 0).all()
        assert prob.value(x) <= prob.value(plan.astype(np.float64))


def test_gradient_and_hessian_are_the_derivatives_of_the_cost() -> None:
    rng = np.random.default_rng(1)
    pts = [rng.normal(0, 1.5, (7, 2)) for _ in range(3)]
    prob = _Problem(rng.normal(0, 1, (3, 2)), pts, WEIGHT, SIGMA)
    x = rng.normal(0, 1, (3, 2))
    g, h = prob.gradient_hessian(x)
    eps = 1e-6
    for t in range(3):
        for i in range(2):
            e = np.zeros((3, 2))
            e[t, i] = eps
            num = (prob.value(x + e) - prob.value(x - e)) / (2 * eps)
            assert num == pytest.approx(g[t, i], abs=1e-6)
            gp, _ = prob.gradient_hessian(x + e)
            gm, _ = prob.gradient_hessian(x - e)
            np.testing.assert_allclose((gp[t] - gm[t]) / (2 * eps), h[t, :, i], atol=1e-5)


def test_inertia_correction_follows_ipopt() -> None:
    """First perturbation 1e-4, x100 until one is found; then last / 3 and x8."""
    seq, d = [], 0.0
    for _ in range(4):
        d = _next_delta(d, 0.0)
        seq.append(d)
    np.testing.assert_allclose(seq, [1e-4, 1e-2, 1.0, 100.0])
    d = _next_delta(0.0, 100.0)
    assert d == pytest.approx(100.0 / 3)
    assert _next_delta(d, 100.0) == pytest.approx(800.0 / 3)
    assert _next_delta(1e-20, 1e-26) == pytest.approx(1e-18)  # far above the last: x100 again


def test_full_occupancy_against_recorded_ipopt_solutions() -> None:
    """Every cell occupied around a raw plan near the origin: a field that is symmetric up to the
    small offsets of the plan, where the local minimum reached (left, right or ahead) depends on
    the solver's steps. The values are the official optimizer's (casadi Opti + IPOPT 3.14) on
    these inputs; ``collision_optimize`` takes the same steps."""
    plan = np.array(
        [[0.05, 0.15], [-0.03, 0.13], [-0.06, 0.16], [-0.08, 0.14], [-0.01, 0.11], [0.02, 0.16]],
        np.float32,
    )
    ipopt = np.array(
        [
            [5.6021857, 2.1875663],
            [-5.600924, 2.1818771],
            [-5.6028137, 2.1904275],
            [-2.860564, 5.4699297],
            [-5.5996566, 2.1762314],
            [5.595768, 2.194969],
        ]
    )
    out, ran = collision_optimize(plan, np.ones((1, 5, 1, 200, 200), np.int64))
    assert ran
    np.testing.assert_allclose(out, ipopt, atol=1e-5)


def test_a_block_ahead_against_recorded_ipopt_solutions() -> None:
    plan = np.stack([np.full(6, 0.3), np.arange(1, 7) * 2.0], -1).astype(np.float32)
    occ = _empty()
    occ[0, :, 0, 116:126, 98:102] = 1  # y 8 .. 13 m, x -1 .. 1 m
    ipopt = np.array(
        [
            [0.3, 2.0],
            [0.3007395, 3.9901404],
            [0.393628, 5.36243],
            [1.9352447, 6.9280133],
            [2.495785, 10.0],
            [1.9352447, 13.071987],
        ]
    )
    out, ran = collision_optimize(plan, occ)
    assert ran
    np.testing.assert_allclose(out, ipopt, atol=1e-5)


def test_ipopt_unconstrained_scales_a_steep_start() -> None:
    """A start whose gradient is above 100 is solved as IPOPT solves it (the objective scaled
    down to a largest gradient of 100): still a local minimum."""
    pts = [np.repeat([[0.6, 0.0]], 120, axis=0)]
    x, it = ipopt_unconstrained(np.zeros((1, 2)), pts, WEIGHT, SIGMA)
    prob = _Problem(np.zeros((1, 2)), pts, WEIGHT, SIGMA)
    g, h = prob.gradient_hessian(x)
    assert it > 0 and np.abs(g).max() < 1e-6 and (np.linalg.eigvalsh(h) > 0).all()
    assert x[0, 0] < -2.0  # pushed away from the heap of points


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="occupancy"):
        collision_optimize(np.zeros((6, 2)), np.zeros((5, 50, 50)))
    with pytest.raises(ValueError, match="plan"):
        collision_optimize(np.zeros((6, 3)), _empty())
    with pytest.raises(ValueError, match="NaN"):
        collision_optimize(np.full((6, 2), np.nan), _empty())

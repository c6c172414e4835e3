"""The Planner's inference-only collision optimizer (paper Eq. 9), numpy only.

    tau* = argmin_tau  lambda_coord * sum_t ||tau_t - tau_hat_t||^2
                     + lambda_obs * sum_t sum_{b in S_t} exp(-||tau_t - b||^2 / (2 sigma^2))

``tau_hat`` is the raw plan of the network, ``S_t`` the centres of the occupied BEV cells within
``radius_m`` (the paper's d = 5 m) of the raw waypoint ``tau_hat_t``, fixed for the whole
optimisation (as the official ``collision_optimization``). The official code solves this with
casadi/IPOPT; here it is a damped Newton method: the cost has no term coupling two waypoints, so
every waypoint is a 2-D problem, solved with the exact Hessian shifted to be positive definite,
a negative-curvature step when the gradient vanishes on top of an obstacle, and a backtracking
line search that only accepts strict decreases, so the cost never increases.

Which occupancy step is used for which plan step: the occupancy covers t, t+0.5, ..., t+2 s
(T_o = 5) and the plan t+0.5, ..., t+3 s (T_p = 6). Plan step i (0-based, at (i+1) * 0.5 s) uses
occupancy step min(i + 1, T_o - 1): the matching future step up to 2 s, then the last predicted
one (official behaviour).

The runtime (``runtime/orchestrator.py``) and the metrics import this module; it never imports torch.
"""

from __future__ import annotations

import numpy as np

from uniad.conventions import BEVGrid

#: Armijo constant and backtracking factor of the line search.
_ARMIJO = 1e-4
_BACKTRACK = 0.5
_MAX_BACKTRACKS = 30


def occupancy_step_for_plan_step(plan_step: int, occ_steps: int) -> int:
    """Index of the occupancy step used for 0-based plan step ``plan_step``."""
    return min(plan_step + 1, occ_steps - 1)


def _validate(
    plan: np.ndarray, occupancy: np.ndarray, grid: BEVGrid
) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(plan, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"plan must be (T_p, 2) waypoints, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("plan contains NaN or inf")
    occ = np.asarray(occupancy)
    if occ.ndim != 3 or occ.shape[1:] != grid.shape:
        raise ValueError(
            f"occupancy must be (T_o, H, W) with (H, W) = {grid.shape} of the grid, got {occ.shape}"
        )
    if occ.dtype != np.bool_:
        occ = occ.astype(np.float64) > 0.5  # probabilities / 0-1 floats / instance ids
    return p, occ


def obstacle_points(
    reference: np.ndarray, occupancy: np.ndarray, grid: BEVGrid, radius_m: float = 5.0
) -> list[np.ndarray]:
    """S_t for every plan step: (N_t, 2) ego-frame centres of the occupied cells of the matching
    occupancy step that lie within ``radius_m`` of the reference waypoint ``reference[t]``.

    Args:
        reference: (T_p, 2) raw plan (metres, ego frame).
        occupancy: (T_o, H, W) bool (float: occupied where > 0.5).
        grid: the occupancy's BEV grid.
    """
    ref, occ = _validate(reference, occupancy, grid)
    xs, ys = grid.cell_centers()
    out = []
    for t in range(ref.shape[0]):
        m = occ[occupancy_step_for_plan_step(t, occ.shape[0])]
        pts = np.stack([xs[m], ys[m]], axis=-1)
        keep = ((pts - ref[t]) ** 2).sum(-1) < radius_m**2
        out.append(pts[keep])
    return out


def _waypoint_cost(
    p: np.ndarray, ref: np.ndarray, pts: np.ndarray, lc: float, lo: float, sigma: float
) -> float:
    c = lc * float(((p - ref) ** 2).sum())
    if len(pts):
        c += lo * float(np.exp(-((p - pts) ** 2).sum(-1) / (2.0 * sigma**2)).sum())
    return c


def _grad_hess(
    p: np.ndarray, ref: np.ndarray, pts: np.ndarray, lc: float, lo: float, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    g = 2.0 * lc * (p - ref)
    h = 2.0 * lc * np.eye(2)
    if len(pts):
        d = p - pts  # (N, 2)
        e = lo * np.exp(-(d**2).sum(-1) / (2.0 * sigma**2))  # (N,)
        s2 = sigma**2
        g = g - (e[:, None] * d).sum(0) / s2
        h = h + (e[:, None, None] * (d[:, :, None] * d[:, None, :])).sum(0) / s2**2
        h = h - e.sum() / s2 * np.eye(2)
    return g, h


def _optimize_waypoint(
    ref: np.ndarray, pts: np.ndarray, lc: float, lo: float, sigma: float, iterations: int
) -> np.ndarray:
    """Damped Newton with a monotone line search on one waypoint's cost."""
    p = ref.copy()
    cost = _waypoint_cost(p, ref, pts, lc, lo, sigma)
    floor = max(lc, 1e-6)  # smallest eigenvalue kept in the shifted Hessian
    for _ in range(iterations):
        g, h = _grad_hess(p, ref, pts, lc, lo, sigma)
        evals, evecs = np.linalg.eigh(h)
        if np.linalg.norm(g) < 1e-9:
            if evals[0] >= 0.0:
                break  # a minimum (or flat): nothing to gain
            # on a maximum / saddle (e.g. exactly on an obstacle): follow negative curvature,
            # a deterministic side (+y first, then +x) and a step of one sigma
            v = evecs[:, 0]
            if v[1] < 0 or (v[1] == 0 and v[0] < 0):
                v = -v
            direction, slope = v * sigma, 0.0
        else:
            shifted = evecs @ np.diag(np.maximum(np.abs(evals), floor)) @ evecs.T
            direction = -np.linalg.solve(shifted, g)
            slope = float(g @ direction)  # < 0: a descent direction
        alpha, accepted = 1.0, False
        for _ in range(_MAX_BACKTRACKS):
            cand = p + alpha * direction
            c = _waypoint_cost(cand, ref, pts, lc, lo, sigma)
            if c < cost + _ARMIJO * alpha * slope and c < cost:
                accepted = True
                break
            alpha *= _BACKTRACK
        if not accepted:
            break
        step = np.linalg.norm(cand - p)
        p, cost = cand, c
        if step < 1e-7:
            break
    return p


def plan_cost(
    plan: np.ndarray,
    reference: np.ndarray,
    occupancy: np.ndarray,
    grid: BEVGrid,
    lambda_coord: float = 1.0,
    lambda_obs: float = 5.0,
    sigma: float = 1.0,
    radius_m: float = 5.0,
) -> float:
    """The objective of Eq. 9 at ``plan`` (T_p, 2) for raw plan ``reference`` (T_p, 2) (which
    also selects the obstacle cells S_t, see ``obstacle_points``)."""
    p = np.asarray(plan, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    if p.shape != ref.shape:
        raise ValueError(f"plan {p.shape} and reference {ref.shape} must have the same shape")
    pts = obstacle_points(ref, occupancy, grid, radius_m)
    return float(
        sum(
            _waypoint_cost(p[t], ref[t], pts[t], lambda_coord, lambda_obs, sigma)
            for t in range(p.shape[0])
        )
    )


def optimize_plan(
    plan: np.ndarray,
    occupancy: np.ndarray,
    grid: BEVGrid,
    lambda_coord: float = 1.0,
    lambda_obs: float = 5.0,
    sigma: float = 1.0,
    radius_m: float = 5.0,
    iterations: int = 20,
) -> np.ndarray:
    """The collision-optimised plan.

    Args:
        plan: (T_p, 2) raw plan tau_hat, ego frame, metres.
        occupancy: (T_o, H, W) predicted occupancy at t .. t + (T_o-1)*0.5 s on ``grid``, bool
            (float: occupied where > 0.5), all agents merged.
        grid: the occupancy's BEV grid.
        lambda_coord, lambda_obs, sigma, radius_m: the paper's 1, 5, 1, 5 m.
        iterations: Newton iterations per waypoint.

    Returns:
        (T_p, 2) in ``plan``'s dtype (float32 for other inputs). Unchanged when no occupied cell
        is within ``radius_m`` of any raw waypoint; ``plan_cost`` of the result is never above
        that of the raw plan.
    """
    if lambda_coord <= 0 or lambda_obs < 0 or sigma <= 0 or radius_m < 0 or iterations < 0:
        raise ValueError(
            "optimize_plan needs lambda_coord > 0, lambda_obs >= 0, sigma > 0, radius_m >= 0 "
            f"and iterations >= 0; got {lambda_coord}, {lambda_obs}, {sigma}, {radius_m}, "
            f"{iterations}"
        )
    ref, _ = _validate(plan, occupancy, grid)
    pts = obstacle_points(ref, occupancy, grid, radius_m)
    dtype = plan.dtype if isinstance(plan, np.ndarray) and plan.dtype.kind == "f" else np.float32
    out = ref.astype(dtype)
    for t in range(ref.shape[0]):
        if not len(pts[t]) or lambda_obs == 0:
            continue
        p = _optimize_waypoint(ref[t], pts[t], lambda_coord, lambda_obs, sigma, iterations)
        p = p.astype(dtype)
        # keep the guarantee after rounding to the output dtype
        args = (ref[t], pts[t], lambda_coord, lambda_obs, sigma)
        if _waypoint_cost(p.astype(np.float64), *args) <= _waypoint_cost(ref[t], *args):
            out[t] = p
    return out

"""The official planner's collision optimizer, numpy only (``PlanningHeadSingleMode``'s
``collision_optimization`` with the ``CollisionNonlinearOptimizer`` of the official code).

The raw plan ``tau_hat`` (T_p = 6 waypoints, LiDAR frame, metres) is moved away from the
predicted occupancy by minimising

    f(tau) = sum_t ||tau_t - tau_hat_t||^2
             + alpha / (2.507 sigma) * sum_t sum_{b in S_t} exp(-||tau_t - b||^2 / (2 sigma^2))

with the official ``alpha_collision`` 5 and ``sigma`` 1 (so the obstacle weight is about 2,
not the paper's 5). ``S_t`` (``obstacle_points``) holds one point per occupied cell of
occupancy step ``min(t + 1, T_o - 1)`` of the official ``seg_out``, at the cell centre
truncated toward zero to whole metres (the official code writes the centres into an integer
tensor: cells 0.25 m and 0.75 m from an axis both become 0; duplicates stay), kept where it is
closer than 5 m to the raw waypoint ``tau_hat_t`` (the float32 distance, as the official
torch code). Without any such point the raw plan is returned unchanged.

The official code solves this with casadi / IPOPT from ``tau_hat``. The cost has many local
minima where the occupancy is dense, and which one IPOPT reaches depends on its steps, so
``ipopt_unconstrained`` takes the steps IPOPT takes on a problem with neither constraints nor
bounds: Newton steps on the exact Hessian, with IPOPT's inertia correction (``delta``
times the identity added until the Hessian is positive definite, starting from the last
``delta`` / 3, growing by 8, or by 100 while no ``delta`` was needed before), its
backtracking line search (halving from a full step until the Armijo condition with
``eta`` = 1e-8 holds; the filter has no say without constraints), its gradient-based
objective scaling (to a largest initial gradient of 100) and its stopping test (scaled
gradient max-norm <= 1e-8).

``uniad.planning`` is the project-conventions optimizer (the paper's Eq. 9 in the ego frame);
this module serves models with the official conventions. It never imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uniad.conventions import BEVGrid

#: Half extent (m) of the official occupancy grid (``occflow_grid_conf``).
OCC_RANGE_M = 50.0


def official_occ_grid(nx: int = 200, ny: int = 200) -> BEVGrid:
    """The official occupancy grid: +-50 m of the LiDAR frame, rows y, columns x, with as many
    cells as the BEV (the official 200 x 200 BEV: 0.5 m cells, ``occflow_grid_conf``; a smaller
    BEV, as in the project's small official-conventions test models, keeps the extent)."""
    return BEVGrid(-OCC_RANGE_M, OCC_RANGE_M, -OCC_RANGE_M, OCC_RANGE_M, int(nx), int(ny))


#: The official occupancy grid of the official model: 200 x 200 cells of 0.5 m.
OCC_GRID = official_occ_grid(200, 200)

#: ``PlanningHeadSingleMode`` ``col_optim_args`` and ``CollisionNonlinearOptimizer`` constants.
SIGMA = 1.0
ALPHA_COLLISION = 5.0
NORMALIZER_DENOMINATOR = 2.507  # normaliser 1 / (2.507 sigma)
OCC_FILTER_RANGE_M = 5.0

# IPOPT defaults (Ipopt 3.14, as casadi 3.x ships it) that matter without constraints.
_TOL = 1e-8  # tol: scaled NLP error
_MAX_ITER = 3000
_SCALING_MAX_GRADIENT = 100.0  # nlp_scaling_max_gradient
_ETA_PHI = 1e-8  # Armijo constant
_ALPHA_RED = 0.5  # alpha_red_factor
_DELTA_INIT = 1e-4  # first_hessian_perturbation
_DELTA_MIN = 1e-20  # min_hessian_perturbation
_DELTA_MAX = 1e20  # max_hessian_perturbation
_DELTA_DEC = 1.0 / 3.0  # perturb_dec_fact
_DELTA_INC = 8.0  # perturb_inc_fact
_DELTA_INC_FIRST = 100.0  # perturb_inc_fact_first
_EPS = float(np.finfo(np.float64).eps)


def occupancy_step_for_plan_step(plan_step: int, occ_steps: int) -> int:
    """The occupancy step the official optimizer uses for 0-based plan step ``plan_step``."""
    return min(plan_step + 1, occ_steps - 1)


def _occupancy(occupancy: np.ndarray, grid: BEVGrid) -> np.ndarray:
    occ = np.asarray(occupancy)
    if occ.ndim == 5:  # the official seg_out (1, T_o, 1, H, W)
        occ = occ[0, :, 0]
    if occ.ndim != 3 or occ.shape[1:] != grid.shape:
        raise ValueError(
            f"occupancy must be (T_o, H, W) or the official seg_out (1, T_o, 1, H, W) with "
            f"(H, W) = {grid.shape}; got shape {np.asarray(occupancy).shape}"
        )
    return occ != 0


def _plan(plan: np.ndarray) -> np.ndarray:
    p = np.asarray(plan, dtype=np.float32)
    if p.ndim == 3 and p.shape[0] == 1:
        p = p[0]
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"plan must be (T_p, 2) or (1, T_p, 2) waypoints, got {np.shape(plan)}")
    if not np.all(np.isfinite(p)):
        raise ValueError("plan contains NaN or inf")
    return p


def obstacle_points(
    plan: np.ndarray,
    occupancy: np.ndarray,
    grid: BEVGrid = OCC_GRID,
    radius_m: float = OCC_FILTER_RANGE_M,
) -> list[np.ndarray]:
    """``S_t`` for every plan step, as the official ``collision_optimization`` selects it.

    Args:
        plan: (T_p, 2) or (1, T_p, 2) raw plan (LiDAR frame, metres).
        occupancy: (T_o, H, W) or the official ``seg_out`` (1, T_o, 1, H, W); nonzero =
            occupied; (H, W) = ``grid.shape``.
        grid: the occupancy grid (the official one by default).
        radius_m: the official ``occ_filter_range``.

    Returns:
        T_p arrays (N_t, 2) float64 (x, y): for every occupied cell of occupancy step
        ``occupancy_step_for_plan_step(t)``, in row-major cell order, its centre truncated
        toward zero, where it is within ``radius_m`` of waypoint t (float32 squared distance
        strictly below ``radius_m ** 2``).
    """
    p = _plan(plan)
    occ = _occupancy(occupancy, grid)
    xs = grid.x_min + (np.arange(grid.nx) + 0.5) * grid.res_x
    ys = grid.y_min + (np.arange(grid.ny) + 0.5) * grid.res_y
    r2 = np.float32(radius_m) ** 2
    out = []
    for t in range(p.shape[0]):
        rows, cols = np.nonzero(occ[occupancy_step_for_plan_step(t, occ.shape[0])])
        pts = np.stack([np.trunc(xs[cols]), np.trunc(ys[rows])], axis=-1)
        d = p[t][None, :] - pts.astype(np.float32)
        keep = (d * d).sum(-1, dtype=np.float32) < r2
        out.append(pts[keep].astype(np.float64))
    return out


@dataclass
class _Problem:
    """f(x) = sum_t ||x_t - ref_t||^2 + w sum_t sum_i exp(-||x_t - p_ti||^2 / (2 s^2))."""

    ref: np.ndarray  # (T, 2)
    points: list[np.ndarray]  # T arrays (N_t, 2)
    weight: float
    sigma: float

    def value(self, x: np.ndarray) -> float:
        f = float(((x - self.ref) ** 2).sum())
        for t, pts in enumerate(self.points):
            if len(pts):
                d2 = ((x[t] - pts) ** 2).sum(-1)
                f += self.weight * float(np.exp(-d2 / (2.0 * self.sigma**2)).sum())
        return f

    def gradient_hessian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 2) gradient and (T, 2, 2) Hessian blocks (the Hessian is block diagonal)."""
        s2 = self.sigma**2
        g = 2.0 * (x - self.ref)
        h = np.broadcast_to(2.0 * np.eye(2), (x.shape[0], 2, 2)).copy()
        for t, pts in enumerate(self.points):
            if len(pts):
                d = x[t] - pts  # (N, 2)
                e = self.weight * np.exp(-(d**2).sum(-1) / (2.0 * s2))  # (N,)
                g[t] -= (e[:, None] * d).sum(0) / s2
                h[t] += np.einsum("n,ni,nj->ij", e, d, d) / s2**2 - e.sum() / s2 * np.eye(2)
        return g, h


def _positive_definite(blocks: np.ndarray) -> bool:
    return bool(np.all(np.linalg.eigvalsh(blocks) > 0.0))


def _next_delta(delta: float, delta_last: float) -> float:
    """IPOPT's next trial Hessian perturbation after ``delta`` gave the wrong inertia."""
    if delta == 0.0:
        return _DELTA_INIT if delta_last == 0.0 else max(_DELTA_MIN, delta_last * _DELTA_DEC)
    if delta_last == 0.0 or 1e5 * delta_last < delta:
        return _DELTA_INC_FIRST * delta
    return _DELTA_INC * delta


def ipopt_unconstrained(
    ref: np.ndarray, points: list[np.ndarray], weight: float, sigma: float
) -> tuple[np.ndarray, int]:
    """Minimise the collision cost from ``ref`` with IPOPT's steps (module docstring).

    Args:
        ref: (T, 2) reference (and starting) waypoints.
        points: T arrays (N_t, 2) of obstacle points.
        weight: the obstacle weight alpha / (2.507 sigma).
        sigma: the Gaussian width (m).

    Returns:
        (T, 2) float64 solution and the number of iterations.
    """
    x = np.asarray(ref, dtype=np.float64).copy()
    prob = _Problem(x.copy(), [np.asarray(p, dtype=np.float64) for p in points], weight, sigma)
    g, h = prob.gradient_hessian(x)
    gmax = float(np.abs(g).max())
    scale = _SCALING_MAX_GRADIENT / gmax if gmax > _SCALING_MAX_GRADIENT else 1.0
    eye = np.eye(2)
    delta_last = 0.0
    it = 0
    for it in range(_MAX_ITER):  # noqa: B007 (the count is returned)
        gs = scale * g
        if float(np.abs(gs).max()) <= _TOL:
            break
        hs = scale * h
        delta = 0.0
        while not _positive_definite(hs + delta * eye):
            delta = _next_delta(delta, delta_last)
            if delta > _DELTA_MAX:
                raise RuntimeError("collision optimizer: Hessian perturbation became too large")
        if delta > 0.0:
            delta_last = delta
        step = -np.linalg.solve(hs + delta * eye, gs[..., None])[..., 0]  # (T, 2)
        phi = scale * prob.value(x)
        slope = float((gs * step).sum())
        alpha = 1.0
        while True:
            trial = x + alpha * step
            phi_trial = scale * prob.value(trial)
            if phi_trial - phi - _ETA_PHI * alpha * slope <= 10.0 * _EPS * abs(phi):
                break
            alpha *= _ALPHA_RED
            if alpha * float(np.abs(step).max()) < _EPS * (1.0 + float(np.abs(x).max())):
                trial = x + alpha * step  # no progress possible: IPOPT's tiny step
                break
        x = trial
        g, h = prob.gradient_hessian(x)
    return x, it


def collision_optimize(
    plan: np.ndarray,
    occupancy: np.ndarray,
    grid: BEVGrid = OCC_GRID,
    sigma: float = SIGMA,
    alpha_collision: float = ALPHA_COLLISION,
    radius_m: float = OCC_FILTER_RANGE_M,
) -> tuple[np.ndarray, bool]:
    """The official collision-optimised plan.

    Args:
        plan: (T_p, 2) or (1, T_p, 2) raw plan ``sdc_traj_raw`` (LiDAR frame, metres).
        occupancy: the official ``seg_out`` (1, T_o, 1, H, W) or (T_o, H, W); nonzero =
            occupied, on ``grid``.
        grid, sigma, alpha_collision, radius_m: the official grid and constants.

    Returns:
        ((T_p, 2) float32 plan, whether the optimizer ran): the raw plan itself when no
        occupied cell is within ``radius_m`` of any raw waypoint.
    """
    p = _plan(plan)
    pts = obstacle_points(p, occupancy, grid, radius_m)
    if not any(len(q) for q in pts):
        return p.copy(), False
    weight = alpha_collision / (NORMALIZER_DENOMINATOR * sigma)
    x, _ = ipopt_unconstrained(p.astype(np.float64), pts, weight, sigma)
    return x.astype(np.float32), True

"""Known answers for the motion metrics (minADE / minFDE / miss rate / EPA)."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.metrics.motion import (
    MotionAccumulator,
    constant_position_forecast,
    constant_velocity_forecast,
    displacement_errors,
    match_centers,
    motion_group,
)

T = 12


def _line(x0: float, y0: float, vx: float = 2.0) -> np.ndarray:
    """(T, 2) future of an agent starting at (x0, y0) moving at vx m/s along +x."""
    return np.array([[x0 + vx * 0.5 * k, y0] for k in range(1, T + 1)])


def _single(acc: MotionAccumulator, pred_traj: np.ndarray, gt_traj: np.ndarray) -> None:
    acc.update(
        np.array([[0.0, 0.0]]), ["car"], [pred_traj[None]],
        np.array([[0.0, 0.0]]), ["car"], gt_traj[None], np.ones((1, T), bool),
    )  # fmt: skip


def test_groups_follow_the_paper() -> None:
    assert motion_group("truck") == motion_group("bicycle") == "vehicle"
    assert motion_group("pedestrian") == "pedestrian"
    assert motion_group("traffic_cone") is None


def test_perfect_forecast() -> None:
    acc = MotionAccumulator()
    _single(acc, _line(0, 0), _line(0, 0))
    m = acc.compute()
    assert (m["min_ade"], m["min_fde"], m["miss_rate"], m["epa"]) == (0.0, 0.0, 0.0, 1.0)


def test_shifted_forecast_gives_exact_error() -> None:
    acc = MotionAccumulator()
    _single(acc, _line(0, 0) + np.array([0.0, 1.0]), _line(0, 0))
    m = acc.compute()
    assert m["min_ade"] == pytest.approx(1.0)
    assert m["min_fde"] == pytest.approx(1.0)
    assert m["ade_per_step"] == pytest.approx([1.0] * T)
    assert m["miss_rate"] == 0.0


def test_min_over_modes_taken_separately_for_ade_and_fde() -> None:
    gt = _line(0, 0)
    mode_a = gt + np.array([0.0, 0.5])  # ADE 0.5, FDE 0.5
    mode_b = gt.copy()
    mode_b[:-1] += np.array([0.0, 3.0])  # ADE 2.75, FDE 0
    ade, fde, _ = displacement_errors(np.stack([mode_a, mode_b]), gt, np.ones(T, bool))
    assert ade == pytest.approx([0.5, 2.75])
    assert fde == pytest.approx([0.5, 0.0])
    acc = MotionAccumulator()
    acc.update(
        np.zeros((1, 2)), ["bus"], [np.stack([mode_a, mode_b])],
        np.zeros((1, 2)), ["car"], gt[None], np.ones((1, T), bool),
    )  # fmt: skip
    m = acc.compute()
    assert (m["min_ade"], m["min_fde"]) == pytest.approx((0.5, 0.0))


def test_partially_valid_future() -> None:
    gt = _line(0, 0)
    valid = np.zeros(T, bool)
    valid[:4] = True
    pred = gt + np.array([[0.0, 0.1 * k] for k in range(1, T + 1)])
    ade, fde, per_step = displacement_errors(pred[None], gt, valid)
    assert ade[0] == pytest.approx(0.25)  # mean of 0.1 .. 0.4
    assert fde[0] == pytest.approx(0.4)  # the last valid step
    assert np.isnan(per_step[0, 4:]).all()


@pytest.mark.parametrize(("final_error", "miss"), [(2.0, False), (2.0 + 1e-6, True)])
def test_miss_rate_threshold_edge(final_error: float, miss: bool) -> None:
    gt = _line(0, 0)
    pred = gt.copy()
    pred[-1, 1] += final_error
    acc = MotionAccumulator()
    _single(acc, pred, gt)
    m = acc.compute()
    assert m["miss_rate"] == (1.0 if miss else 0.0)
    assert m["epa"] == (0.0 if miss else 1.0)


def test_matching_threshold_is_one_metre_inclusive() -> None:
    gt_xy = np.array([[10.0, 0.0]])
    assert match_centers(np.array([[11.0, 0.0]]), ["vehicle"], gt_xy, ["vehicle"]) == [(0, 0)]
    assert match_centers(np.array([[11.01, 0.0]]), ["vehicle"], gt_xy, ["vehicle"]) == []
    assert match_centers(np.array([[10.0, 0.0]]), ["pedestrian"], gt_xy, ["vehicle"]) == []


def test_matching_is_globally_optimal() -> None:
    # greedy on the first prediction would take GT 0 (0.5 m) and leave prediction 1 unmatched
    pred = np.array([[0.5, 0.0], [-0.6, 0.0]])
    gt = np.array([[0.0, 0.0], [1.2, 0.0]])
    assert sorted(match_centers(pred, ["v", "v"], gt, ["v", "v"])) == [(0, 1), (1, 0)]


def test_epa_hand_case() -> None:
    """4 GT vehicles; 3 matched predictions (2 hits, 1 miss); 1 unmatched vehicle; 1 pedestrian
    prediction on a vehicle (wrong group: a pedestrian FP)."""
    gts = [_line(0, 0), _line(0, 10), _line(0, 20), _line(0, 30)]
    gt_xy = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 20.0], [0.0, 30.0]])
    pred_xy = np.array([[0.2, 0.0], [0.0, 10.3], [0.0, 20.0], [50.0, 50.0], [0.0, 30.0]])
    pred_trajs = [
        gts[0][None],  # hit
        (gts[1] + np.array([0.0, 1.5]))[None],  # hit (FDE 1.5)
        (gts[2] + np.array([0.0, 3.0]))[None],  # miss (FDE 3)
        _line(50, 50)[None],  # FP vehicle
        gts[3][None],  # pedestrian label on a vehicle: no match, pedestrian FP
    ]
    acc = MotionAccumulator()
    acc.update(
        pred_xy, ["car", "truck", "car", "car", "pedestrian"], pred_trajs,
        gt_xy, ["car", "car", "bus", "car"], np.stack(gts), np.ones((4, T), bool),
    )  # fmt: skip
    m = acc.compute()
    assert (m["num_tp"], m["num_fp"], m["num_gt"], m["num_hit"]) == (3, 1, 4, 2)
    assert m["epa"] == pytest.approx((2 - 0.5 * 1) / 4)
    assert m["miss_rate"] == pytest.approx(1 / 3)
    assert m["min_ade"] == pytest.approx((0 + 1.5 + 3.0) / 3)
    ped = m["groups"]["pedestrian"]
    assert ped["num_fp"] == 1 and ped["num_gt"] == 0 and np.isnan(ped["epa"])
    assert m["groups"]["all"]["epa"] == pytest.approx((2 - 0.5 * 2) / 4)


def test_gt_without_future_is_ignored() -> None:
    acc = MotionAccumulator()
    acc.update(
        np.zeros((1, 2)), ["car"], [_line(0, 0)[None]],
        np.zeros((1, 2)), ["car"], _line(0, 0)[None], np.zeros((1, T), bool),
    )  # fmt: skip
    m = acc.compute()
    assert (m["num_tp"], m["num_fp"], m["num_gt"]) == (0, 0, 0)
    assert np.isnan(m["min_ade"])


def test_baseline_forecasts() -> None:
    cp = constant_position_forecast(np.array([3.0, 4.0]))
    assert cp.shape == (1, T, 2) and (cp == np.array([3.0, 4.0])).all()
    cv = constant_velocity_forecast(np.array([3.0, 4.0]), np.array([2.0, -1.0]))
    assert cv.shape == (1, T, 2)
    assert cv[0, 0] == pytest.approx([4.0, 3.5])
    assert cv[0, -1] == pytest.approx([3.0 + 12.0, 4.0 - 6.0])

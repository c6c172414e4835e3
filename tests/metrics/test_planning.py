"""Known answers for the planning metrics (L2 and collision rate, both conventions)."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.metrics.planning import (
    PlanningAccumulator,
    box_polygon,
    collisions,
    constant_velocity_plan,
    convex_polygons_overlap,
    ego_boxes_along,
    trajectory_headings,
)

EGO = (2.0, 4.0, 1.5)  # w, l, h
STRAIGHT = np.array([[2.5 * k, 0.0] for k in range(1, 7)])  # 5 m/s along +x
NO_AGENTS = [np.zeros((0, 5))] * 6
VALID = np.ones(6, dtype=bool)


def _far_agents() -> list[np.ndarray]:
    return [np.array([[0.0, 30.0, 2.0, 4.0, 0.0]]) for _ in range(6)]


def test_perfect_plan_has_zero_l2_and_no_collision() -> None:
    acc = PlanningAccumulator()
    assert acc.update(STRAIGHT, STRAIGHT, VALID, EGO, _far_agents())
    m = acc.compute()
    assert m["l2"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    assert m["l2_stp3"]["avg"] == 0.0
    assert m["collision"] == {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0}
    assert m["num_samples"] == 1


def test_constant_shift_gives_exact_l2() -> None:
    acc = PlanningAccumulator()
    acc.update(STRAIGHT + np.array([0.0, 1.0]), STRAIGHT, VALID, EGO, NO_AGENTS)
    m = acc.compute()
    for key in ("1s", "2s", "3s", "avg"):
        assert m["l2"][key] == pytest.approx(1.0)
        assert m["l2_stp3"][key] == pytest.approx(1.0)


def test_growing_error_separates_the_two_conventions() -> None:
    err = np.array([[0.0, 0.1 * k] for k in range(1, 7)])  # 0.1 m more per step
    acc = PlanningAccumulator()
    acc.update(STRAIGHT + err, STRAIGHT, VALID, EGO, NO_AGENTS)
    m = acc.compute()
    # UniAD: the error at t; ST-P3: the mean error over 0.5 s .. t
    assert [m["l2"][k] for k in ("1s", "2s", "3s")] == pytest.approx([0.2, 0.4, 0.6])
    assert m["l2"]["avg"] == pytest.approx(0.4)
    assert [m["l2_stp3"][k] for k in ("1s", "2s", "3s")] == pytest.approx([0.15, 0.25, 0.35])
    assert m["l2_per_step"] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])


def test_known_collision_at_two_seconds() -> None:
    # an agent stands on the ego's path at the 2 s waypoint (10, 0), only at step 4 (t = 2 s)
    agents = _far_agents()
    agents[3] = np.array([[10.0, 0.5, 2.0, 4.0, 0.3]])
    acc = PlanningAccumulator()
    acc.update(STRAIGHT, STRAIGHT, VALID, EGO, agents)  # colliding keyframe
    acc.update(STRAIGHT, STRAIGHT, VALID, EGO, _far_agents())  # clean keyframe
    m = acc.compute()
    assert m["collision_per_step"] == pytest.approx([0, 0, 0, 50.0, 0, 0])
    # "at t": only the 2 s step collides
    assert m["collision"]["1s"] == 0.0
    assert m["collision"]["2s"] == pytest.approx(50.0)
    assert m["collision"]["3s"] == 0.0
    assert m["collision"]["avg"] == pytest.approx(50.0 / 3)
    # ST-P3: mean of the per-step rates up to t
    assert m["collision_stp3"]["1s"] == 0.0
    assert m["collision_stp3"]["2s"] == pytest.approx(50.0 / 4)
    assert m["collision_stp3"]["3s"] == pytest.approx(50.0 / 6)


def test_incomplete_future_is_skipped() -> None:
    acc = PlanningAccumulator()
    valid = VALID.copy()
    valid[-1] = False
    assert not acc.update(STRAIGHT, STRAIGHT, valid, EGO, NO_AGENTS)
    assert len(acc) == 0
    assert np.isnan(acc.compute()["l2"]["1s"])


def test_touching_boxes_do_not_collide_overlapping_do() -> None:
    ego = np.array([[0.0, 0.0, 2.0, 4.0, 0.0]])  # x in [-2, 2]
    assert not collisions(ego, [np.array([[4.0, 0.0, 2.0, 4.0, 0.0]])])[0]  # touches at x = 2
    assert collisions(ego, [np.array([[3.9, 0.0, 2.0, 4.0, 0.0]])])[0]


def test_rotated_boxes_use_exact_geometry_not_bounding_boxes() -> None:
    diag = np.array([0.0, 0.0, 1.0, 10.0, np.pi / 4])  # thin box along the diagonal
    small = np.array([3.0, -3.0, 1.0, 1.0, 0.0])  # inside its axis-aligned bounding box
    assert not convex_polygons_overlap(box_polygon(diag), box_polygon(small))
    on_it = np.array([3.0, 3.0, 1.0, 1.0, 0.0])
    assert convex_polygons_overlap(box_polygon(diag), box_polygon(on_it))


def test_ego_heading_follows_the_plan() -> None:
    traj = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])  # forward, stand, then left
    assert trajectory_headings(traj) == pytest.approx([0.0, 0.0, np.pi / 2])
    boxes = ego_boxes_along(traj, EGO)
    assert boxes[:, 2:4] == pytest.approx(np.array([[2.0, 4.0]] * 3))


def test_heading_matters_for_collision() -> None:
    # the ego turns left 90 degrees: its box at (0, 5) is along y, so an agent at (2.5, 5) misses
    traj = np.array([[0.0, 2.5], [0.0, 5.0]])
    boxes = ego_boxes_along(traj, EGO)
    assert boxes[1, 4] == pytest.approx(np.pi / 2)
    agent = np.array([[2.5, 5.0, 2.0, 2.0, 0.0]])  # x in [1.5, 3.5]; the ego spans x in [-1, 1]
    assert not collisions(boxes, [np.zeros((0, 5)), agent])[1]


def test_constant_velocity_plan() -> None:
    plan = constant_velocity_plan(np.array([-2.5, 0.5]), 0.5)
    assert plan == pytest.approx(np.array([[5.0 * 0.5 * k, -1.0 * 0.5 * k] for k in range(1, 7)]))
    with pytest.raises(ValueError, match="dt_s"):
        constant_velocity_plan(np.zeros(2), 0.0)

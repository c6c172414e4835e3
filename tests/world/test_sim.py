"""Town and traffic: lanes, no collisions, pedestrians on sidewalks and crossings, stops."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from uniad.geometry import box_footprint
from uniad.world.sim import EGO_SIZE, Recording, simulate
from uniad.world.town import Town, build_town

VEHICLES = ("car", "truck", "bus", "bicycle")


@pytest.fixture(scope="module")
def scenes() -> list[tuple[Town, Recording]]:
    out = []
    for i in range(2):
        rng = np.random.default_rng([21, i])
        town = build_town(rng, f"t{i}")
        out.append((town, simulate(town, rng, 24)))
    return out


def test_town_variety_and_lane_graph() -> None:
    shapes = set()
    for i in range(4):
        town = build_town(np.random.default_rng([1, i]), "t")
        shapes.add((len(town.nodes), len(town.edges)))
        degrees = np.bincount(np.ravel(town.edges), minlength=len(town.nodes))
        assert degrees.min() >= 2  # no dead ends
        assert all(ln.successors for ln in town.lanes.values())
        assert all(s in town.lanes for ln in town.lanes.values() for s in ln.successors)
        turns = {ln.turn for ln in town.lanes.values() if ln.kind == "connector"}
        assert turns == {"left", "right", "straight"}
    assert len(shapes) > 1


def test_vehicles_do_not_overlap(scenes: list[tuple[Town, Recording]]) -> None:
    for _town, rec in scenes:
        veh = [k for k, a in enumerate(rec.agents) if a.cls in VEHICLES]
        reach = np.array([rec.agents[k].size[1] for k in veh] + [EGO_SIZE[1]]) / 2 + 0.5
        for f in range(len(rec.ego)):
            boxes = [
                np.array([*rec.states[f, k, :2], 0, *rec.agents[k].size, rec.states[f, k, 2]])
                for k in veh
            ]
            e = rec.ego[f]
            boxes.append(np.array([e[0], e[1], 0, *EGO_SIZE, e[2]]))
            xy = np.array([b[:2] for b in boxes])
            close = (
                np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
                < reach[:, None] + reach[None]
            )
            for i, j in zip(*np.nonzero(np.triu(close, 1)), strict=True):
                pi, pj = Polygon(box_footprint(boxes[i])), Polygon(box_footprint(boxes[j]))
                assert pi.intersection(pj).area < 0.2, f"collision at keyframe {f}"


def test_moving_vehicles_follow_lane_centrelines(scenes: list[tuple[Town, Recording]]) -> None:
    for town, rec in scenes:
        lanes = np.concatenate(
            [
                np.concatenate(
                    [
                        a + np.linspace(0, 1, 10)[:, None] * (b - a)
                        for a, b in zip(c[:-1], c[1:], strict=True)
                    ]
                )
                for c in (ln.centerline for ln in town.lanes.values())
            ]
        )
        for k, a in enumerate(rec.agents):
            if a.mode != "vehicle":
                continue
            xy = rec.states[:, k, :2]
            d = np.min(np.hypot(*(xy[:, None] - lanes[None]).transpose(2, 0, 1)), axis=1)
            assert d.max() < 1.5, f"{a.cls} {k} leaves its lane by {d.max():.1f} m"


def test_pedestrians_walk_on_sidewalks_and_crossings(scenes: list[tuple[Town, Recording]]) -> None:
    for town, rec in scenes:
        allowed = unary_union(
            [town.sidewalk.buffer(0.6)] + [Polygon(p).buffer(1.0) for p in town.ped_crossings]
        )
        peds = [k for k, a in enumerate(rec.agents) if a.cls == "pedestrian"]
        assert peds
        for k in peds:
            for f in range(0, len(rec.ego), 4):
                x, y = rec.states[f, k, :2]
                assert allowed.contains(Point(x, y)), (
                    f"pedestrian {k} at ({x:.1f}, {y:.1f}) is on the road"
                )
        moving = [k for k in peds if rec.agents[k].mode == "ped"]
        moved = [np.hypot(*(rec.states[-1, k, :2] - rec.states[0, k, :2])) for k in moving]
        assert np.median(moved) > 3.0


def test_vehicles_keep_speed_limits_and_sometimes_stop(
    scenes: list[tuple[Town, Recording]],
) -> None:
    stopped = 0
    for _town, rec in scenes:
        for k, a in enumerate(rec.agents):
            v = rec.states[:, k, 3]
            if a.mode == "vehicle":
                assert v.max() <= a.v0 + 0.5
                stopped += int((v < 0.3).any())
            elif a.mode == "static":
                assert np.ptp(rec.states[:, k, :2], axis=0).max() == 0.0
    assert stopped > 0

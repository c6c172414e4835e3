"""uniad.map_raster: hand-made lines and polygons land on the expected BEV cells."""

import json
import math

import numpy as np
import pytest

from uniad.conventions import MAP_CLASSES, BEVGrid
from uniad.geometry import transform, yaw_to_quat
from uniad.map_raster import (
    DRIVABLE_AREA,
    LANE_DIVIDER,
    PED_CROSSING,
    ROAD_BOUNDARY,
    SEGMENT_MAX_M,
    MapFormatError,
    VectorMap,
    clip_polyline,
    load_nuscenes_expansion,
    load_vector_map,
    parse_vector_map,
    rasterize,
    split_polyline,
    vector_map_from_nuscenes_expansion,
)

# 10 x 10 cells of 1 m over [-5, 5]^2: cell (iy, ix) has its centre at (ix - 4.5, iy - 4.5)
GRID = BEVGrid(-5.0, 5.0, -5.0, 5.0, 10, 10)


def vmap(**kw) -> VectorMap:
    m = VectorMap.empty("test")
    for k, v in kw.items():
        setattr(m, k, [np.asarray(g, dtype=np.float64) for g in v])
    return m


def ego(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return transform([x, y, 0.0], yaw_to_quat(yaw))


def test_line_along_x_fills_one_row():
    masks, things = rasterize(vmap(lane_dividers=[[[-20.0, 0.5], [20.0, 0.5]]]), ego(), GRID)
    assert masks.shape == (len(MAP_CLASSES), 10, 10) and masks.dtype == bool
    expected = np.zeros((10, 10), bool)
    expected[5, :] = True  # y = 0.5 is the centre row iy = 5
    np.testing.assert_array_equal(masks[LANE_DIVIDER], expected)
    assert not masks[[ROAD_BOUNDARY, PED_CROSSING, DRIVABLE_AREA]].any()
    assert all(label == LANE_DIVIDER for label, _ in things)
    np.testing.assert_array_equal(np.any([m for _, m in things], axis=0), expected)


def test_line_moves_with_the_ego_pose():
    line = vmap(road_boundaries=[[[-20.0, 0.5], [20.0, 0.5]]])
    masks, _ = rasterize(line, ego(y=2.0), GRID)  # line at ego y = -1.5 -> row 3
    assert masks[ROAD_BOUNDARY][3].all() and masks[ROAD_BOUNDARY].sum() == 10
    # ego facing global +y: the global line y = 0.5 is the ego line x = 0.5 -> column 5
    masks, _ = rasterize(line, ego(yaw=math.pi / 2), GRID)
    assert masks[ROAD_BOUNDARY][:, 5].all() and masks[ROAD_BOUNDARY].sum() == 10


def test_line_width_follows_map_line_width_on_a_fine_grid():
    fine = BEVGrid(-5.0, 5.0, -5.0, 5.0, 40, 40)  # 0.25 m cells: a 1 m wide line is 4 cells
    masks, _ = rasterize(vmap(lane_dividers=[[[-20.0, 0.0], [20.0, 0.0]]]), ego(), fine)
    rows = np.nonzero(masks[LANE_DIVIDER][:, 20])[0]
    assert 3 <= len(rows) <= 5
    centres = fine.y_min + (rows + 0.5) * fine.res_y
    assert np.abs(centres).max() <= 0.625


def test_polygon_fills_the_cells_inside():
    square = [[1.2, -1.8], [2.8, -1.8], [2.8, -0.2], [1.2, -0.2]]
    masks, things = rasterize(vmap(ped_crossings=[square]), ego(), GRID)
    expected = np.zeros((10, 10), bool)
    expected[3:5, 6:8] = True  # x centres 1.5, 2.5 -> ix 6, 7; y centres -1.5, -0.5 -> iy 3, 4
    np.testing.assert_array_equal(masks[PED_CROSSING], expected)
    assert len(things) == 1 and things[0][0] == PED_CROSSING
    np.testing.assert_array_equal(things[0][1], expected)


def test_drivable_area_larger_than_the_grid_covers_it_and_far_geometry_is_dropped():
    big = [[-100.0, -100.0], [100.0, -100.0], [100.0, 100.0], [-100.0, 100.0]]
    far = [[500.0, 500.0], [510.0, 500.0], [510.0, 510.0]]
    masks, things = rasterize(
        vmap(drivable_area=[big], ped_crossings=[far], lane_dividers=[[[600, 0], [700, 0]]]),
        ego(),
        GRID,
    )
    assert masks[DRIVABLE_AREA].all()
    assert not masks[:DRIVABLE_AREA].any() and things == []


def test_long_polylines_split_into_bounded_local_instances():
    grid = BEVGrid()  # 200 x 200 cells over [-51.2, 51.2]^2
    masks, things = rasterize(vmap(lane_dividers=[[[-300.0, 0.0], [300.0, 0.0]]]), ego(), grid)
    # clipped to the grid (plus a margin of a few cells) first, then cut into <= 30 m pieces
    assert len(things) == math.ceil((102.4 + 2 * (2 * 0.512 + 1.0)) / SEGMENT_MAX_M)
    for _, m in things:
        cols = np.nonzero(m.any(axis=0))[0]
        assert (cols.max() - cols.min() + 1) * grid.res_x <= SEGMENT_MAX_M + 2 * grid.res_x
    np.testing.assert_array_equal(np.any([m for _, m in things], axis=0), masks[LANE_DIVIDER])


def test_clip_and_split_helpers():
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    # in, out, back in: two pieces
    pts = np.array([[-2.0, 0.0], [0.0, 0.0], [0.0, 5.0], [0.5, 5.0], [0.5, 0.0]])
    pieces = clip_polyline(pts, lo, hi)
    assert len(pieces) == 2
    np.testing.assert_allclose(pieces[0], [[-1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(pieces[1], [[0.5, 1.0], [0.5, 0.0]])
    assert clip_polyline(np.array([[5.0, 5.0], [6.0, 6.0]]), lo, hi) == []
    parts = split_polyline(np.array([[0.0, 0.0], [70.0, 0.0]]), 30.0)
    assert len(parts) == 3
    for p in parts:
        assert np.linalg.norm(np.diff(p, axis=0), axis=1).sum() == pytest.approx(70.0 / 3)


def test_vector_map_file_round_trip_and_format_errors(tmp_path):
    m = vmap(lane_dividers=[[[0, 0], [1, 0]]], drivable_area=[[[0, 0], [1, 0], [1, 1]]])
    path = tmp_path / "town.json"
    path.write_text(json.dumps(m.to_json()))
    back = load_vector_map(path)
    np.testing.assert_array_equal(back.lane_dividers[0], m.lane_dividers[0])
    assert back.location == "test" and back.road_boundaries == []
    with pytest.raises(MapFormatError, match="expected 'uniad-vector-map'"):
        parse_vector_map({"format": "other", "version": 1})
    with pytest.raises(MapFormatError, match=r"ped_crossings\[0\]"):
        parse_vector_map({"format": "uniad-vector-map", "version": 1, "ped_crossings": [[[0, 0]]]})
    with pytest.raises(MapFormatError, match="does not exist"):
        load_vector_map(tmp_path / "missing.json")


def nuscenes_expansion() -> dict:
    """A minimal nuScenes map-expansion dict: a 10 x 4 m drivable rectangle with a hole, one
    lane divider, one road divider and one crossing."""
    xy = {
        "a": (-5, -2), "b": (5, -2), "c": (5, 2), "d": (-5, 2),  # drivable exterior
        "h1": (1, -1), "h2": (2, -1), "h3": (2, 1),  # a hole
        "l1": (-5, 0.5), "l2": (5, 0.5), "r1": (-5, -1.5), "r2": (5, -1.5),
        "p1": (-3, -2), "p2": (-2, -2), "p3": (-2, 2), "p4": (-3, 2),
    }  # fmt: skip
    return {
        "node": [{"token": k, "x": x, "y": y} for k, (x, y) in xy.items()],
        "line": [
            {"token": "ld", "node_tokens": ["l1", "l2"]},
            {"token": "rd", "node_tokens": ["r1", "r2"]},
        ],
        "polygon": [
            {
                "token": "da",
                "exterior_node_tokens": ["a", "b", "c", "d"],
                "holes": [{"node_tokens": ["h1", "h2", "h3"]}],
            },
            {"token": "pc", "exterior_node_tokens": ["p1", "p2", "p3", "p4"], "holes": []},
        ],
        "drivable_area": [{"token": "dr", "polygon_tokens": ["da"]}],
        "lane_divider": [{"token": "x", "line_token": "ld", "lane_divider_segments": []}],
        "road_divider": [{"token": "y", "line_token": "rd", "road_segment_token": ""}],
        "ped_crossing": [{"token": "z", "polygon_token": "pc", "road_segment_token": ""}],
    }


def test_nuscenes_expansion_conversion(tmp_path):
    path = tmp_path / "boston-seaport.json"
    path.write_text(json.dumps(nuscenes_expansion()))
    m = load_nuscenes_expansion(path)
    assert m.location == "boston-seaport"
    assert len(m.lane_dividers) == 2 and len(m.ped_crossings) == 1 and len(m.drivable_area) == 1
    assert len(m.road_boundaries) == 2  # the exterior ring and the hole, closed
    np.testing.assert_array_equal(m.road_boundaries[0][0], m.road_boundaries[0][-1])
    masks, things = rasterize(m, ego(), GRID)
    assert masks[LANE_DIVIDER][5].all() and masks[LANE_DIVIDER][3].all()  # y = 0.5 and -1.5
    assert masks[DRIVABLE_AREA][3:7].all() and not masks[DRIVABLE_AREA][[0, 1, 8, 9]].any()
    assert masks[PED_CROSSING][3:7, 2].all()  # x in [-3, -2]: column 2
    assert sorted(label for label, _ in things).count(ROAD_BOUNDARY) >= 2
    with pytest.raises(MapFormatError, match="malformed"):
        vector_map_from_nuscenes_expansion({"node": []}, "x")

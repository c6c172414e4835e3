"""The torch-free decode of an official map graph (``uniad.runtime.official_map``) against the
official ``get_bboxes`` rules written out on small hand-made outputs: boxes in cells, the raw
0.5 threshold of the ReLU masks, the merged score and its order, the panoptic merge (quality,
overlap, the class-0 cells left free), the class order and the errors."""

from __future__ import annotations

import numpy as np
import pytest

from uniad.conventions import MAP_THING_CLASSES
from uniad.runtime.official_map import (
    OFFICIAL_MAP_THING_CLASSES,
    decode_official_map,
    motion_map_inputs,
    project_labels,
    thing_boxes,
)

H, W, M, MC = 4, 6, 5, 3


def _outputs(index, scores, masks, stuff=None, boxes=None):
    k = len(index)
    if boxes is None:
        boxes = np.tile(np.float32([0.5, 0.5, 0.2, 0.4]), (M, 1))
    return {
        "map_queries": np.ones((1, M, 8), np.float32),
        "map_query_pos": np.full((1, M, 8), 2.0, np.float32),
        "map_cls_logits": np.zeros((1, M, MC), np.float32),
        "map_boxes": np.asarray(boxes, np.float32)[None],
        "map_thing_index": np.asarray(index, np.int64).reshape(1, k),
        "map_thing_scores": np.asarray(scores, np.float32).reshape(1, k),
        "map_thing_masks": np.asarray(masks, np.float32).reshape(1, k, H, W),
        "map_stuff_masks": (np.zeros((1, 1, H, W), np.float32) if stuff is None else stuff),
    }


def test_boxes_are_cells_of_the_grid_clamped():
    # x scales by the W columns, y by the H rows; the corners are clamped to the grid
    b = thing_boxes(np.float32([[0.5, 0.25, 0.5, 0.5], [0.9, 0.9, 0.4, 0.4]]), (H, W))
    np.testing.assert_allclose(b[0], [1.5, 0.0, 4.5, 2.0])
    np.testing.assert_allclose(b[1], [4.2, 2.8, 6.0, 4.0], rtol=1e-6)


def test_masks_are_relu_scores_thresholded_raw_at_half():
    """A score of 0.3 is off (a sigmoid rule would switch it on: sigmoid(0.3) = 0.57), 0.5
    itself is off, anything above on, also above 1 (ReLU scores are unbounded)."""
    mask = np.zeros((H, W), np.float32)
    mask[0, :4] = [0.3, 0.5, 0.51, 2.0]
    stuff = np.zeros((1, 1, H, W), np.float32)
    stuff[0, 0, 1, :3] = [0.3, 0.5, 0.7]
    r = decode_official_map(_outputs([3], [0.9], [mask], stuff))
    assert r["segm"][0, 0].tolist() == [False, False, True, True, False, False]
    assert r["drivable"][1].tolist() == [False, False, True, False, False, False]
    assert r["drivable"].sum() == 1 and r["segm"].sum() == 2
    # the merged score: 0.9 * (mean score over the mask's cells, sum / (cells + 1)) ** 2
    want = np.float32(0.9) * np.float32((0.51 + 2.0) / 3) ** 2
    np.testing.assert_allclose(r["bbox"][0, 4], want, rtol=1e-6)
    # lane = 1 on the mask's cells of its class (index 3 = query 1, class 0), lane_score the score
    assert r["labels"].tolist() == [0] and r["lane"][0].sum() == 2 and r["lane"][1:].sum() == 0
    np.testing.assert_allclose(r["lane_score"][0, 0, 2:4], [0.51, 2.0])
    assert r["score_list"].shape == (2, H, W)
    np.testing.assert_array_equal(r["score_list"][0], mask)
    np.testing.assert_array_equal(r["score_list"][1], stuff[0, 0])
    assert r["stuff_score_list"].shape == (0,)


def _rect(y0, y1, x0, x1, v=1.0):
    m = np.zeros((H, W), np.float32)
    m[y0:y1, x0:x1] = v
    return m


def test_panoptic_merge_written_out():
    """Five pairs, merged best first: A (class 1) takes its cells; B overlaps A by 1 of 4 cells
    (0.25 <= 0.4) and takes its 3 free cells; C overlaps A and B by 2 of 4 (0.5 > 0.4) and is
    skipped; D has free cells but is below the quality threshold (0.1); E has an empty mask."""
    a = _rect(0, 2, 0, 2, 0.9)  # 4 cells, class 1
    b = _rect(1, 3, 1, 2, 0.9) + _rect(2, 4, 2, 3, 0.9)  # 4 cells, 1 of them in a
    c = _rect(0, 2, 1, 3, 0.8)  # 4 cells, 3 of them taken by a and b
    d = _rect(3, 4, 4, 6, 0.9)  # free cells, but a low class score
    e = np.zeros((H, W), np.float32)  # empty mask: score 0, skipped
    index = [1 * 3 + 1, 2 * 3 + 2, 0 * 3 + 2, 4 * 3 + 0, 3 * 3 + 1]  # classes 1, 2, 2, 0, 1
    scores = [0.9, 0.8, 0.7, 0.2, 0.6]
    r = decode_official_map(_outputs(index, scores, [a, b, c, d, e]))
    # merged: 0.9 * (3.6 / 5) ** 2, 0.8 * (3.6 / 5) ** 2, 0.7 * (3.2 / 5) ** 2, 0.2 * (1.8 / 3) ** 2, 0
    merged = [0.9 * 0.72**2, 0.8 * 0.72**2, 0.7 * 0.64**2, 0.2 * 0.6**2, 0.0]
    np.testing.assert_allclose(r["bbox"][:, 4], merged, rtol=1e-5)
    assert r["labels"].tolist() == [1, 2, 2, 0, 1]
    pan = r["panoptic"]
    assert pan.shape == (H, W, 2) and pan.dtype == np.int64
    want_label = np.zeros((H, W), np.int64)
    want_id = np.zeros((H, W), np.int64)
    want_label[a > 0.5], want_id[a > 0.5] = 1, 1
    free_b = (b > 0.5) & (a <= 0.5)
    want_label[free_b], want_id[free_b] = 2, 2
    np.testing.assert_array_equal(pan[..., 0], want_label)
    np.testing.assert_array_equal(pan[..., 1], want_id)
    np.testing.assert_array_equal(r["lane"][1], (a > 0.5).astype(np.int64))
    np.testing.assert_array_equal(r["lane"][2], free_b.astype(np.int64))
    assert r["lane"][0].sum() == 0  # d: 0.2 * 0.36 = 0.072 < 0.1
    np.testing.assert_allclose(r["lane_score"][2][free_b], 0.9)
    # bbox rows follow the merged order; boxes of the pairs' queries (here all alike) in cells
    np.testing.assert_allclose(r["bbox"][0, :4], [2.4, 1.2, 3.6, 2.8], rtol=1e-6)


def test_class_zero_cells_stay_free():
    """The official merge marks taken cells by ``label > 0``: a divider (class 0) does not
    block a later pair, whose mask then overwrites the divider's label and id (the divider's
    lane cells stay)."""
    div = _rect(0, 2, 0, 3, 0.9)
    cross = _rect(0, 2, 0, 3, 0.8)  # the same cells
    r = decode_official_map(_outputs([0, 4], [0.9, 0.9], [div, cross]))  # classes 0 and 1
    assert r["labels"].tolist() == [0, 1]
    on = div > 0.5
    assert r["lane"][0][on].all() and r["lane"][1][on].all()
    assert (r["panoptic"][..., 0][on] == 1).all() and (r["panoptic"][..., 1][on] == 2).all()
    # with the classes the other way round the second pair overlaps fully and is skipped
    r = decode_official_map(_outputs([1, 3], [0.9, 0.9], [div, cross]))  # classes 1 and 0
    assert r["lane"][0].sum() == 0 and r["lane"][1][on].all()


def test_equal_scores_keep_the_top_k_order():
    masks = [np.zeros((H, W), np.float32)] * 3
    r = decode_official_map(_outputs([2, 0, 1], [0.9, 0.8, 0.7], masks))
    assert r["labels"].tolist() == [2, 0, 1]
    assert (r["bbox"][:, 4] == 0).all() and not r["segm"].any() and not r["lane"].any()


def test_official_class_order_and_project_labels():
    assert OFFICIAL_MAP_THING_CLASSES == ("lane_divider", "ped_crossing", "road_boundary")
    got = project_labels(np.array([0, 1, 2, 1]))
    assert [MAP_THING_CLASSES[i] for i in got] == [
        "lane_divider",
        "ped_crossing",
        "road_boundary",
        "ped_crossing",
    ]
    with pytest.raises(ValueError, match="0..2"):
        project_labels(np.array([3]))


def test_motion_map_inputs_are_all_queries_and_their_positions():
    out = _outputs([0], [0.5], [np.zeros((H, W), np.float32)])
    q, pos = motion_map_inputs(out)
    assert q.shape == pos.shape == (1, M, 8) and (q == 1).all() and (pos == 2).all()


def test_errors_name_what_is_wrong():
    out = _outputs([0, 1], [0.5, 0.4], [np.zeros((H, W), np.float32)] * 2)
    with pytest.raises(KeyError, match="map_thing_index"):
        decode_official_map({k: v for k, v in out.items() if k != "map_thing_index"})
    with pytest.raises(ValueError, match="must match"):
        decode_official_map({**out, "map_thing_scores": np.zeros((1, 3), np.float32)})
    with pytest.raises(ValueError, match="map_thing_index must be in"):
        decode_official_map({**out, "map_thing_index": np.array([[0, M * MC]])})

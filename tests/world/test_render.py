"""Renderer: projection consistency, occlusion, near-plane clipping."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from uniad.conventions import CAMERAS, default_rig
from uniad.geometry import box_corners, ego2img, invert, transform
from uniad.world.generate import SceneWorld
from uniad.world.render import Appearance, Part, Renderer, RenderObject, clip_polygon

SIZE = (224, 128)


def _app() -> Appearance:
    return Appearance.sample(np.random.default_rng(0))


def _cuboid(oid: int, box: list[float]) -> RenderObject:
    return RenderObject(oid, [Part(box_corners(np.asarray(box, float)), (200, 50, 50))])


def _hull_mask(
    box: np.ndarray, p: np.ndarray, size: tuple[int, int], dilate: int = 2
) -> np.ndarray:
    """Mask of the convex hull of a box's projected corners (box fully in front of the camera)."""
    c = box_corners(box)
    q = c @ p[:3, :3].T + p[:3, 3]
    assert (q[:, 2] > 0.1).all()
    uv = (q[:, :2] / q[:, 2:3]).astype(np.float32)
    m = np.zeros((size[1], size[0]), np.uint8)
    cv2.fillConvexPoly(m, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, cv2.LINE_8, 4)
    if dilate:
        m = cv2.dilate(m, np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8))
    return m.astype(bool)


def test_single_box_is_drawn_inside_its_projected_hull() -> None:
    r = Renderer(SIZE)
    box = np.array([12.0, 1.0, 0.8, 1.8, 4.5, 1.6, 0.4])
    images, ids = r.render(np.eye(4), [_cuboid(5, box)], _app(), objects_in_ego_frame=True)
    front = CAMERAS.index("CAM_FRONT")
    cam = default_rig(SIZE)["CAM_FRONT"]
    p = ego2img(cam.intrinsic, transform(cam.translation, cam.rotation))
    hull = _hull_mask(box, p, SIZE, dilate=0)
    drawn = ids[front] == 5
    assert drawn.sum() > 50
    # every drawn pixel lies in the (slightly dilated) hull, and the hull is almost all drawn
    assert not (drawn & ~_hull_mask(box, p, SIZE)).any()
    assert (drawn & hull).sum() >= 0.9 * hull.sum()
    # the colour image shows it too: Part colours are BGR, (200, 50, 50) is blue
    img = images[front].astype(int)
    blueness = img[..., 0] - img[..., 2]
    assert blueness[drawn].mean() > blueness[~drawn].mean() + 30
    # the unoccluded area of the id agrees with the pixels drawn
    assert r.last_areas[5] == pytest.approx(drawn.sum(), rel=0.15)


def test_generated_scene_ids_fall_inside_projected_annotation_boxes() -> None:
    sc = SceneWorld.build(seed=3, index=0, image_size_wh=SIZE, frames=3)
    rig = default_rig(SIZE)
    images, ids, areas = sc.render(2)
    e2l = sc.ego2local(2)
    l2e = invert(e2l)
    checked = 0
    for ci, name in enumerate(CAMERAS):
        cam = rig[name]
        p = ego2img(cam.intrinsic, transform(cam.translation, cam.rotation))
        present = np.unique(ids[ci])
        for oid in present[present > 0]:
            k = int(oid) - 1
            box = sc.box(2, k)
            c = box_corners(box) @ l2e[:3, :3].T + l2e[:3, 3]
            q = c @ p[:3, :3].T + p[:3, 3]
            if (q[:, 2] < 0.5).any():
                continue  # box straddles the camera plane; its hull is not a simple projection
            ego_box = box.copy()
            ego_box[:3] = (l2e @ np.r_[box[:3], 1.0])[:3]
            ego_box[6] = box[6] - np.arctan2(e2l[1, 0], e2l[0, 0])
            hull = _hull_mask(ego_box, p, SIZE)
            drawn = ids[ci] == oid
            assert (drawn & hull).sum() == drawn.sum(), f"agent {k} drawn outside its box in {name}"
            checked += 1
    assert checked >= 10


def test_box_fully_behind_a_nearer_one_is_not_visible() -> None:
    r = Renderer(SIZE)
    near = _cuboid(1, [8.0, 0.0, 1.5, 3.0, 3.0, 3.0, 0.0])  # a tall block in front of CAM_FRONT
    far = _cuboid(2, [20.0, 0.0, 0.75, 1.6, 4.0, 1.5, 0.0])  # a car straight behind it
    side = _cuboid(3, [20.0, 9.0, 0.75, 1.6, 4.0, 1.5, 0.0])  # a car to the side, visible
    for objs in ([far, near, side], [near, side, far]):  # input order must not matter
        _images, ids = r.render(np.eye(4), objs, _app(), objects_in_ego_frame=True)
        counts = sum(np.bincount(b.ravel(), minlength=4) for b in ids)
        assert counts[2] == 0
        assert counts[1] > 0 and counts[3] > 0
    # without the occluder the far car is visible
    _images, ids = r.render(np.eye(4), [far], _app(), objects_in_ego_frame=True)
    assert sum(int((b == 2).sum()) for b in ids) > 0


def test_partial_occlusion_counts_fewer_pixels() -> None:
    r = Renderer(SIZE)
    far = _cuboid(2, [20.0, 0.0, 0.75, 1.8, 4.0, 1.5, 0.0])
    blocker = _cuboid(1, [8.0, -0.6, 0.75, 1.0, 1.0, 1.5, 0.0])  # covers part of it
    _i, ids_alone = r.render(np.eye(4), [far], _app(), objects_in_ego_frame=True)
    alone = sum(int((b == 2).sum()) for b in ids_alone)
    _i, ids = r.render(np.eye(4), [far, blocker], _app(), objects_in_ego_frame=True)
    partly = sum(int((b == 2).sum()) for b in ids)
    assert 0 < partly < alone
    assert r.last_areas[2] == pytest.approx(alone, rel=0.15)


def test_box_across_the_near_plane_is_clipped_not_mirrored() -> None:
    """A truck beside the ego, reaching behind the front camera, must not draw behind it."""
    r = Renderer(SIZE)
    box = [0.0, 3.0, 1.5, 2.5, 12.0, 3.0, 0.0]  # spans x -6..6 on the left side
    _i, ids = r.render(np.eye(4), [_cuboid(7, box)], _app(), objects_in_ego_frame=True)
    front = ids[CAMERAS.index("CAM_FRONT")] == 7
    left = ids[CAMERAS.index("CAM_FRONT_LEFT")] == 7
    right = ids[CAMERAS.index("CAM_FRONT_RIGHT")] == 7
    assert left.sum() > 0
    assert not right.any()  # it is on the left: nothing may wrap around to the right camera
    if front.any():  # the visible part is at the left edge of the front image
        cols = np.nonzero(front.any(0))[0]
        assert cols.min() == 0


def test_clip_polygon_against_near_plane() -> None:
    planes = np.array([[0.0, 0.0, 1.0, -1.0]])  # z >= 1
    square = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 2.0], [1.0, 1.0, 2.0], [0.0, 1.0, 0.0]])
    out = clip_polygon(square, planes)
    assert out is not None
    assert (out[:, 2] >= 1.0 - 1e-9).all()
    assert len(out) == 4
    assert clip_polygon(square - [0, 0, 5], planes) is None


def test_renderer_rejects_tiny_images() -> None:
    with pytest.raises(ValueError, match="too small"):
        Renderer((8, 8))

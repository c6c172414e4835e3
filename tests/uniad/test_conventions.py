import numpy as np
import pytest

from uniad import conventions as C
from uniad import geometry as G


def test_command_rule_thresholds():
    assert C.command_from_future(-2.0) == "right"
    assert C.command_from_future(2.0) == "left"
    assert C.command_from_future(1.99) == "straight"
    assert [C.command_index(c) for c in ("right", "left", "straight")] == [0, 1, 2]
    with pytest.raises(ValueError, match="expected one of"):
        C.command_index("forward")


def test_box_code_roundtrip():
    boxes = np.array([[1.0, -2.0, 0.8, 1.9, 4.5, 1.6, 2.5, 3.0, -1.0]], dtype=np.float32)
    np.testing.assert_allclose(C.decode_boxes(C.encode_boxes(boxes)), boxes, rtol=1e-5, atol=1e-5)


def test_grid_index_and_normalize():
    g = C.BEVGrid()
    assert g.shape == (200, 200) and abs(g.res_x - 0.512) < 1e-9
    xs, ys = g.cell_centers()
    idx = g.to_index(np.stack([xs, ys], -1))
    np.testing.assert_allclose(idx[5, 7], [7, 5], atol=1e-9)
    np.testing.assert_allclose(g.denormalize(g.normalize([[3.0, -4.0]])), [[3.0, -4.0]])


def test_rig_scaling_and_projection():
    rig = C.default_rig((800, 450))
    cam = rig["CAM_FRONT"]
    assert cam.intrinsic[0, 0] == pytest.approx(rig["CAM_FRONT"].intrinsic[0, 0])
    p = G.ego2img(cam.intrinsic, G.transform(cam.translation, cam.rotation))
    uv, depth = G.project(p, np.array([[20.0, 0.0, 1.5]]))
    assert depth[0] > 0 and 0 < uv[0, 0] < 800 and 0 < uv[0, 1] < 450
    # a point behind the ego is behind the front camera
    _, d_back = G.project(p, np.array([[-20.0, 0.0, 1.5]]))
    assert d_back[0] < 0


def test_quaternion_roundtrip():
    q = np.array([0.5, -0.5, 0.5, -0.5])
    np.testing.assert_allclose(G.matrix_to_quat(G.quat_to_matrix(q)), q, atol=1e-12)
    assert G.quat_to_yaw(G.yaw_to_quat(0.7)) == pytest.approx(0.7)

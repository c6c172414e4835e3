"""The official motion head (``MotionHead.forward_official``) against its formulas written out.

- anchors: the official anchors file reaches the head in file order (groups, modes); each
  agent's anchors are its class group's (``group_id_list`` [[0..4], [6, 7], [8],
  [5, 9]]), the ego's from its predicted class; the scene-level anchors are the agent-frame
  anchors rotated by ``yaw - 3.1415953`` (the official ``anchor_coordinate_transform``) and
  moved to the box centre; after a layer the predicted goal goes back to the agent frame by the
  inverse rotation; modes keep the anchor order;
- map keys: all map queries, the key and value ``map_queries + map_query_pos``, no mask;
- outputs: cumulative offsets from the box centre, exp sigmas, tanh rho, log-softmax scores;
- rows of masked agents influence no attended row; the exported graph runs in onnxruntime.
"""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import numpy as np
import onnxruntime as ort
import pytest
import torch

from tests.fixtures.onnx_export import export_checked
from uniad.export.official import read_anchors
from uniad.graph_spec import graph_specs
from uniad.model.config import official
from uniad.model.graphs import OfficialMotionGraph, build_graph
from uniad.model.motion_former import OFFICIAL_ANCHOR_YAW_OFFSET, MotionHead, build_motion_head

#: official base_e2e group_id_list: class index -> anchor group
OFFICIAL_CLS2GROUP = {0: 0, 1: 0, 2: 0, 3: 0, 4: 0, 6: 1, 7: 1, 8: 2, 5: 3, 9: 3}
PC_MIN, PC_SIZE = np.array([-51.2, -51.2]), np.array([102.4, 102.4])


def small_config():
    """``official()`` shrunk: D 32, BEV 20 x 20, 6 track slots, 10 map queries, 2 layers."""
    cfg = official()
    cfg.embed_dims = 32
    cfg.bev.bev_h = cfg.bev.bev_w = 20
    cfg.track.track_capacity = 6
    cfg.motion.max_agents = 0  # the capacity
    cfg.map.num_thing_queries = 10
    cfg.motion.layers, cfg.motion.num_heads, cfg.motion.ffn_dim = 2, 4, 64
    return cfg


CFG = small_config()
NA, M, D, K, T = CFG.max_agents, CFG.map.num_thing_queries, CFG.embed_dims, 6, 12
HW = CFG.bev.bev_h * CFG.bev.bev_w
NUM_VALID = 4

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def head() -> MotionHead:
    torch.manual_seed(0)
    h = build_motion_head(CFG).eval()
    g = torch.Generator().manual_seed(5)
    # distinct anchors per group and mode (agent frame, metres)
    h.set_anchors(torch.randn(4, K, T, 2, generator=g).cumsum(2) * 2.0)
    return h


def _inputs(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(1, NA, 9)
    boxes[..., :2] = torch.randn(1, NA, 2, generator=g) * 15
    boxes[..., 2] = -1.0
    boxes[..., 3:6] = torch.tensor([1.9, 4.5, 1.6])
    boxes[..., 6] = torch.rand(1, NA, generator=g) * 6.28 - 3.14
    mask = torch.zeros(1, NA)
    mask[:, :NUM_VALID] = 1
    return {
        "bev": torch.randn(1, HW, D, generator=g),
        "agent_queries": torch.randn(1, NA, D, generator=g),
        "agent_boxes": boxes,
        "agent_labels": torch.tensor([[5, 7, 8, 0, 3, 9]]),
        "agent_mask": mask,
        "sdc_query": torch.randn(1, 1, D, generator=g),
        "sdc_box": torch.tensor([[[0.4, -0.9, -0.8, 1.9, 4.1, 1.5, 1.2, 0.5, 0.1]]]),
        "sdc_label": torch.tensor([[8]]),
        "map_queries": torch.randn(1, M, D, generator=g),
        "map_query_pos": torch.randn(1, M, D, generator=g),
    }


def _rot(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Counter-clockwise rotation of (..., 2) points by ``angle`` (broadcast over the points'
    leading dims): the official ``rot_2d(angle) @ [x, y]``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def _record_embeds(head: MotionHead, inp: dict[str, torch.Tensor]) -> tuple[dict, list]:
    """forward_official, recording the metre points given to each anchor embedding MLP."""
    calls: list[tuple[str, np.ndarray]] = []
    names = {
        id(head.agent_level_embedding_layer): "agent",
        id(head.scene_level_ego_embedding_layer): "ego",
        id(head.scene_level_offset_embedding_layer): "offset",
        id(head.boxes_query_embedding_layer): "box",
    }
    orig = head._embed

    def spy(layer, xy):
        calls.append((names[id(layer)], xy.detach().numpy().copy()))
        return orig(layer, xy)

    head._embed = spy
    try:
        with torch.no_grad():
            out = head.forward_official(**inp)
    finally:
        del head._embed
    return out, calls


def test_anchors_file_reaches_the_head_in_file_order(tmp_path) -> None:
    rng = np.random.default_rng(4)
    groups = [rng.normal(size=(K, T, 2)).astype(np.float32) for _ in range(4)]
    path = tmp_path / "motion_anchor_infos_mode6.pkl"
    with open(path, "wb") as f:
        pickle.dump({"anchors_all": groups}, f)
    h = build_motion_head(CFG)
    h.set_anchors(read_anchors(path))  # as uniad convert does
    for g in range(4):  # group g = group_id_list[g], mode k = row k of the file's array
        np.testing.assert_array_equal(h.kmeans_anchors[g].numpy(), groups[g])


def test_anchor_convention_and_group_selection(head: MotionHead) -> None:
    inp = _inputs()
    out, calls = _record_embeds(head, inp)
    anchors = head.kmeans_anchors.numpy().astype(np.float64)  # (G, K, T, 2)
    labels = np.concatenate([inp["agent_labels"][0].numpy(), inp["sdc_label"][0].numpy()])
    boxes = np.concatenate([inp["agent_boxes"][0].numpy(), inp["sdc_box"][0].numpy()])
    groups = np.array([OFFICIAL_CLS2GROUP[int(c)] for c in labels])
    assert groups[-1] == 2  # the ego's group is its predicted class's (pedestrian), not a car's
    angle = boxes[:, 6].astype(np.float64) - 3.1415953
    centre = boxes[:, :2].astype(np.float64)
    goal_agent = anchors[groups][:, :, -1]  # (A, K, 2), modes in anchor order
    goal_offset = _rot(goal_agent, angle[:, None])
    by = {}
    for name, xy in calls:
        by.setdefault(name, []).append(xy[0].astype(np.float64))
    np.testing.assert_allclose(by["box"][0], centre, atol=1e-6)
    np.testing.assert_allclose(by["agent"][0], goal_agent, atol=1e-5)
    np.testing.assert_allclose(by["offset"][0], goal_offset, atol=1e-4)
    np.testing.assert_allclose(by["ego"][0], goal_offset + centre[:, None], atol=1e-4)
    # after layer 0: the predicted goal (offset frame) back to the agent frame by -angle
    pred = out["all_traj"][0, 0, :, :, -1, :2].numpy().astype(np.float64)  # (A, K, 2)
    np.testing.assert_allclose(by["offset"][1], pred, atol=1e-5)
    np.testing.assert_allclose(by["ego"][1], pred + centre[:, None], atol=1e-4)
    np.testing.assert_allclose(by["agent"][1], _rot(pred, -angle[:, None]), atol=1e-5)
    assert OFFICIAL_ANCHOR_YAW_OFFSET == 3.1415953


def test_first_layer_samples_the_bev_at_the_rotated_anchor_goal(head: MotionHead) -> None:
    inp = _inputs()
    seen = {}

    def hook(_module, args):
        seen["goal_uv"] = args[3].detach().numpy().copy()

    handle = head.motionformer.bev_interaction_layers[0].register_forward_pre_hook(hook)
    try:
        with torch.no_grad():
            head.forward_official(**inp)
    finally:
        handle.remove()
    labels = np.concatenate([inp["agent_labels"][0].numpy(), inp["sdc_label"][0].numpy()])
    boxes = np.concatenate([inp["agent_boxes"][0].numpy(), inp["sdc_box"][0].numpy()])
    groups = np.array([OFFICIAL_CLS2GROUP[int(c)] for c in labels])
    goal = _rot(
        head.kmeans_anchors.numpy()[groups][:, :, -1].astype(np.float64),
        boxes[:, None, 6].astype(np.float64) - 3.1415953,
    )
    want = (goal + boxes[:, None, :2] - PC_MIN) / PC_SIZE  # normalised on the BEV range
    np.testing.assert_allclose(seen["goal_uv"][0], want, atol=1e-5)


def test_ego_anchor_group_follows_its_predicted_class(head: MotionHead) -> None:
    a = _inputs()
    with torch.no_grad():
        ped = head.forward_official(**a)
        car = head.forward_official(**{**a, "sdc_label": torch.tensor([[0]])})
        truck = head.forward_official(**{**a, "sdc_label": torch.tensor([[1]])})
    # the ego row changes with the group, not within a group (car and truck share group 0)
    assert not torch.allclose(ped["traj"][0, NA], car["traj"][0, NA], atol=1e-4)
    torch.testing.assert_close(car["traj"], truck["traj"])


def test_map_keys_are_all_queries_plus_their_learned_positions_unmasked(head: MotionHead) -> None:
    a = _inputs()
    valid = list(range(NUM_VALID)) + [NA]
    with torch.no_grad():
        base = head.forward_official(**a)
        # key and value are map_queries + map_query_pos: only the sum matters
        delta = torch.randn(1, M, D, generator=torch.Generator().manual_seed(3))
        moved = head.forward_official(
            **{
                **a,
                "map_queries": a["map_queries"] + delta,
                "map_query_pos": a["map_query_pos"] - delta,
            }
        )
        # every map query is attended (no mask, no score filter): the last one counts
        last = a["map_queries"].clone()
        last[:, -1] += 5.0
        changed = head.forward_official(**{**a, "map_queries": last})
    torch.testing.assert_close(moved["traj"], base["traj"], atol=2e-5, rtol=0)
    assert (changed["traj"][0, valid] - base["traj"][0, valid]).abs().max() > 1e-4


def test_outputs_are_the_official_forms(head: MotionHead) -> None:
    with torch.no_grad():
        out = head.forward_official(**_inputs())
        q = out["motion_queries"]  # (1, A, K, D), last layer
        raw = head.traj_reg_branches[-1](q).view(1, NA + 1, K, T, 5)
        logits = head.traj_cls_branches[-1](q).squeeze(-1)
    traj = out["traj"]
    assert tuple(traj.shape) == (1, NA + 1, K, T, 5)
    torch.testing.assert_close(traj[..., :2], raw[..., :2].cumsum(3))  # offsets, not + centre
    torch.testing.assert_close(traj[..., 2:4], raw[..., 2:4].exp())
    torch.testing.assert_close(traj[..., 4], raw[..., 4].tanh())
    torch.testing.assert_close(out["traj_scores"], torch.log_softmax(logits, -1))
    torch.testing.assert_close(out["traj_scores"].exp().sum(-1), torch.ones(1, NA + 1))
    assert tuple(out["all_traj"].shape) == (CFG.motion.layers, *traj.shape)
    torch.testing.assert_close(out["all_traj"][-1], traj)


def test_masked_agents_do_not_influence_attended_rows(head: MotionHead) -> None:
    a = _inputs()
    b = {k: v.clone() for k, v in a.items()}
    g = torch.Generator().manual_seed(9)
    b["agent_queries"][:, NUM_VALID:] = torch.randn(1, NA - NUM_VALID, D, generator=g) * 3
    b["agent_boxes"][:, NUM_VALID:, :2] += 7.0
    b["agent_labels"][:, NUM_VALID:] = 2
    valid = list(range(NUM_VALID)) + [NA]
    with torch.no_grad():
        oa, ob = head.forward_official(**a), head.forward_official(**b)
    torch.testing.assert_close(oa["traj"][0, valid], ob["traj"][0, valid], atol=1e-5, rtol=0)
    torch.testing.assert_close(oa["traj_scores"][0, valid], ob["traj_scores"][0, valid])
    # an attended agent does influence the others
    c = {k: v.clone() for k, v in a.items()}
    c["agent_queries"][:, 0] += 3.0
    with torch.no_grad():
        oc = head.forward_official(**c)
    assert (oc["traj"][0, 1:NUM_VALID] - oa["traj"][0, 1:NUM_VALID]).abs().max() > 1e-5


def test_official_graph_spec_and_wrapper() -> None:
    spec = graph_specs(CFG.to_dict())["motion"]
    names = [n for n, _, _ in spec["inputs"]]
    assert names == list(_inputs())  # the wrapper's argument order
    assert [n for n, _, _ in spec["outputs"]] == ["traj", "traj_scores", "motion_queries"]
    model = SimpleNamespace(motion_head=None, config=CFG, training=False)
    model.motion_head = build_motion_head(CFG)
    model.bev_encoder = SimpleNamespace(temporal="official")
    assert isinstance(build_graph(model, "motion"), OfficialMotionGraph)


def test_exported_official_motion_graph_runs(head: MotionHead) -> None:
    spec = graph_specs(CFG.to_dict())["motion"]
    graph = OfficialMotionGraph(SimpleNamespace(motion_head=head)).eval()
    inp = _inputs(1)
    args = tuple(inp[n] for n, _, _ in spec["inputs"])
    with torch.no_grad():
        want = graph(*args)
        _, data = export_checked(
            graph,
            args,
            [n for n, _, _ in spec["inputs"]],
            [n for n, _, _ in spec["outputs"]],
        )
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    feed = {n: inp[n].numpy() for n, _, _ in spec["inputs"]}
    got = sess.run(None, feed)
    for (name, shape, _), w, o in zip(spec["outputs"], want, got, strict=True):
        assert o.shape == shape, name
        np.testing.assert_allclose(o, w.numpy(), atol=1e-4, err_msg=name)


def test_served_motion_graph_with_the_runtime_feed_and_decode(official_small) -> None:
    """The exported ``motion.onnx`` of a small official model, fed by
    ``runtime.official_motion`` from a tracker state, decoded into the official rows, equals
    torch eager of the same model."""
    from uniad.graph_spec import symbols
    from uniad.runtime.official_motion import (
        decode_official_motion,
        official_agents,
        official_motion_inputs,
    )
    from uniad.runtime.stream_state import StreamState

    out_dir, model = official_small
    cfg = model.config.to_dict()
    sym = symbols(cfg)
    rng = np.random.default_rng(7)
    st = StreamState.empty("m", sym)
    live = rng.permutation(sym["Nt"])[:5]
    st.track_mask[live] = True
    st.track_scores[live] = [0.9, 0.3, 0.6, 0.5, 0.8]  # one below 0.35: not kept
    st.track_labels[live] = [0, 8, 5, 1, 6]
    st.track_boxes[live] = np.c_[rng.uniform(-30, 30, (5, 2)), np.zeros((5, 4)) + 1.5,
                                 rng.uniform(-3, 3, 5), np.zeros((5, 2))]  # fmt: skip
    d, m = sym["D"], sym["M"]
    agents = official_agents(st, rng.normal(size=(sym["Nt"], d)).astype(np.float32), sym["Na"])
    assert agents.slots.tolist() == [live[0], live[4], live[2], live[3]]
    feed = official_motion_inputs(
        bev=rng.normal(size=(1, sym["H"] * sym["W"], d)).astype(np.float32),
        agents=agents,
        sdc_query=rng.normal(size=(1, 1, d)).astype(np.float32),
        sdc_box=np.array([0.5, -1.0, -0.9, 1.9, 4.1, 1.5, 1.0, 2.0, 0.0], np.float32),
        sdc_cls_logits=np.eye(sym["C"], dtype=np.float32)[None, 8:9] * 3,
        map_queries=rng.normal(size=(1, m, d)).astype(np.float32),
        map_query_pos=rng.normal(size=(1, m, d)).astype(np.float32),
    )
    sess = ort.InferenceSession(str(out_dir / "motion.onnx"), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    got = decode_official_motion(dict(zip(names, sess.run(None, feed), strict=True)), agents.n)
    with torch.no_grad():
        want = model.motion_head.forward_official(
            **{k: torch.from_numpy(v) for k, v in feed.items()}
        )
    rows = [0, 1, 2, 3, sym["Na"]]
    np.testing.assert_allclose(got["traj"], want["traj"][0, rows].numpy(), atol=1e-5)
    np.testing.assert_allclose(got["traj_scores"], want["traj_scores"][0, rows].numpy(), atol=1e-5)
    assert got["traj"].shape == (5, K, T, 5)

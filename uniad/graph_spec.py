"""The task graphs' named inputs and outputs, as functions of a config dict (torch-free).

This is the contract between the PyTorch model (``model/graphs.py`` wraps one ``nn.Module``
per graph whose ``forward`` takes the inputs in this order and returns the outputs in this
order), the exporter (uses these names as ONNX ``input_names`` / ``output_names``) and the
runtime (feeds and reads them by name). Shapes are fixed: batch 1, fixed query counts, masks
for empty slots (1.0 = valid). All float tensors are float32; ``int64`` is marked.

Symbols: D embed dims; H, W BEV rows (y) and cols (x); Hi, Wi model input image size;
Nd detection queries; Nt track slots; Nq = Nd + Nt track candidates (detection queries
first, then the track slots in slot order); C detection classes; L memory-bank length;
M map thing queries; S map stuff queries; Hm, Wm map mask size; Na = Nt agents;
K modes; T motion steps; To occupancy steps; Tp plan steps.
Boxes ``*_box_code`` use ``uniad.conventions.BOX_CODE_FIELDS`` (x, y, z in metres in the
current ego frame); ``*_boxes`` use ``BOX_FIELDS``. Reference points are in [0, 1]:
(x - x_min) / (x_max - x_min), likewise y and z (z over ``bev.z_range``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: Graph names in execution order.
GRAPHS: tuple[str, ...] = (
    "bev_encoder",
    "track",
    "track_update",
    "map",
    "motion",
    "occ",
    "planner",
)

Spec = dict[str, list[tuple[str, tuple[int, ...], str]]]


def velocity_update(track: Mapping[str, Any]) -> bool:
    """Whether a model moves its track reference points by the predicted velocity x dt before
    the ego-motion compensation (the official ``velo_update``), from the ``track`` section of a
    config dict. A config written before the option existed has no key: that model was trained
    (and is run) without it. The one place of this rule for the model and the runtime.
    """
    return bool(track.get("velocity_update", False))


def official(cfg: Mapping[str, Any]) -> bool:
    """Whether a config dict uses the official UniAD conventions (``uniad.official``)."""
    return cfg.get("conventions", "project") == "official"


def image_feature_hw(cfg: Mapping[str, Any]) -> list[tuple[int, int]]:
    """(h, w) of each FPN level for the config's input size: stride 2 ** (first out stage + 1)
    doubling per level, every stride-2 step rounding up (as the ResNet convolutions do)."""
    hi, wi = (int(v) for v in cfg["image_size_hw"])
    first = int(cfg["backbone"]["out_stages"][0]) + 1
    out = []
    for k in range(int(cfg["neck"]["num_outs"])):
        st = 2 ** (first + k)
        out.append((-(-hi // st), -(-wi // st)))
    return out


def official_bev_encoder(cfg: Mapping[str, Any], s: Mapping[str, int]) -> dict[str, Any]:
    """The official model's ``bev_encoder`` graph: BGR caffe-normalised, padded images and
    ``lidar2img`` (LiDAR frame); the official can_bus and TSA shift instead of ``prev2curr``;
    the FPN levels as extra outputs (``uniad trace`` reads them; serving does not)."""
    D, HW, f = s["D"], s["H"] * s["W"], "float32"
    feats = [
        (f"img_feat_l{k}", (1, 6, D, h, w), f) for k, (h, w) in enumerate(image_feature_hw(cfg))
    ]
    return {
        "inputs": [
            ("images", (1, 6, 3, s["Hi"], s["Wi"]), f),  # BGR minus the means, padded
            ("lidar2img", (1, 6, 4, 4), f),  # LiDAR -> pixels of the resized image
            ("prev_bev", (1, HW, D), f),
            ("prev_bev_valid", (1,), f),
            ("can_bus", (1, s["CAN"]), f),  # uniad.official: model can_bus (after deltas)
            ("bev_shift", (1, 4), f),  # uniad.official.bev_alignment: shift x, y, cos, sin
        ],
        "outputs": [("bev", (1, HW, D), f), *feats],
    }


def symbols(cfg: dict[str, Any]) -> dict[str, int]:
    """Numeric values of the shape symbols for a config dict (``UniADConfig.to_dict()``)."""
    t, m, mo = cfg["track"], cfg["map"], cfg["motion"]
    nt = int(t["track_capacity"])
    return {
        "D": int(cfg["embed_dims"]),
        "H": int(cfg["bev"]["bev_h"]),
        "W": int(cfg["bev"]["bev_w"]),
        "Hi": int(cfg["image_size_hw"][0]),
        "Wi": int(cfg["image_size_hw"][1]),
        "Nd": int(t["num_det_queries"]),
        "Nt": nt,
        "Nq": int(t["num_det_queries"]) + nt,
        "C": int(t["num_classes"]),
        "L": int(t["memory_bank_len"]),
        "M": int(m["num_thing_queries"]),
        "S": int(m["num_stuff_queries"]),
        "Hm": int(cfg["bev"]["bev_h"]) // int(m["mask_downsample"]),
        "Wm": int(cfg["bev"]["bev_w"]) // int(m["mask_downsample"]),
        "Na": int(mo.get("max_agents") or nt),
        "K": int(mo["num_modes"]),
        "T": int(mo["steps"]),
        "To": int(cfg["occ"]["steps"]),
        "Tp": int(cfg["planner"]["steps"]),
        "CAN": int(cfg["bev"]["can_bus_dim"]),
        "MC": int(m["num_thing_classes"]),
    }


def graph_specs(
    cfg: dict[str, Any],
) -> dict[str, dict[str, list[tuple[str, tuple[int, ...], str]]]]:
    """``{graph: {"inputs": [(name, shape, dtype)], "outputs": [...]}}`` for a config dict."""
    s = symbols(cfg)
    D, H, W = s["D"], s["H"], s["W"]
    HW = H * W
    f, i64 = "float32", "int64"
    bev_encoder = {
        "inputs": [
            ("images", (1, 6, 3, s["Hi"], s["Wi"]), f),  # normalised RGB, CAMERAS order
            ("ego2img", (1, 6, 4, 4), f),  # ego -> pixels of the model input size
            ("prev_bev", (1, HW, D), f),  # previous frame's bev (zeros on a first frame)
            ("prev_bev_valid", (1,), f),  # 1.0 if prev_bev is real, 0.0 on a first frame
            ("prev2curr", (1, 4, 4), f),  # previous ego frame -> current ego frame
            ("can_bus", (1, s["CAN"]), f),  # uniad.ego_motion.can_bus_vector
        ],
        "outputs": [("bev", (1, HW, D), f)],  # B, row-major over (H, W)
    }
    if official(cfg):
        bev_encoder = official_bev_encoder(cfg, s)
    specs = {
        "bev_encoder": bev_encoder,
        "track": {
            "inputs": [
                ("bev", (1, HW, D), f),
                ("track_query", (1, s["Nt"], 2 * D), f),  # [query_pos | query] per slot
                ("track_ref", (1, s["Nt"], 3), f),  # ego-motion compensated reference points
                ("track_mask", (1, s["Nt"]), f),
            ],
            "outputs": [
                ("cls_logits", (1, s["Nq"], s["C"]), f),
                ("box_code", (1, s["Nq"], 10), f),
                ("ref_points", (1, s["Nq"], 3), f),
                ("query_feat", (1, s["Nq"], D), f),
                ("query_pos", (1, s["Nq"], D), f),
                ("sdc_box_code", (1, 1, 10), f),  # the ego vehicle's own box
                ("sdc_query", (1, 1, D), f),  # ego query after the decoder
            ],
        },
        "track_update": {  # memory bank + query interaction module (QIM) over the slots
            "inputs": [
                ("query_feat", (1, s["Nt"], D), f),
                ("query_pos", (1, s["Nt"], D), f),
                ("track_mask", (1, s["Nt"]), f),
                ("memory", (1, s["Nt"], s["L"], D), f),  # past memory entries, newest last
                ("memory_mask", (1, s["Nt"], s["L"]), f),
            ],
            "outputs": [
                ("agent_queries", (1, s["Nt"], D), f),  # Q_A, memory-refined
                ("next_track_query", (1, s["Nt"], 2 * D), f),  # QIM output for the next frame
                ("memory_entry", (1, s["Nt"], D), f),  # what the runtime appends to memory
            ],
        },
        "map": {
            "inputs": [("bev", (1, HW, D), f)],
            "outputs": [
                ("map_queries", (1, s["M"], D), f),  # Q_M: thing queries after location decoder
                ("map_cls_logits", (1, s["M"], s["MC"]), f),
                ("map_boxes", (1, s["M"], 4), f),  # normalised (cx, cy, w, h) on the BEV grid
                ("map_thing_masks", (1, s["M"], s["Hm"], s["Wm"]), f),  # logits
                ("map_stuff_masks", (1, s["S"], s["Hm"], s["Wm"]), f),  # logits (drivable)
            ],
        },
        "motion": {
            "inputs": [
                ("bev", (1, HW, D), f),
                ("agent_queries", (1, s["Na"], D), f),
                ("agent_boxes", (1, s["Na"], 9), f),  # BOX_FIELDS, current ego frame
                ("agent_labels", (1, s["Na"]), i64),
                ("agent_mask", (1, s["Na"]), f),
                ("sdc_query", (1, 1, D), f),
                ("sdc_box", (1, 1, 9), f),
                ("map_queries", (1, s["M"], D), f),
                ("map_boxes", (1, s["M"], 4), f),
                ("map_mask", (1, s["M"]), f),
            ],
            "outputs": [
                # row Na is the ego vehicle; x, y in metres, ego frame, absolute positions
                ("traj", (1, s["Na"] + 1, s["K"], s["T"], 5), f),  # x, y, log sx, log sy, rho
                ("traj_logits", (1, s["Na"] + 1, s["K"]), f),
                ("motion_queries", (1, s["Na"] + 1, s["K"], D), f),
            ],
        },
        "occ": {
            "inputs": [
                ("bev", (1, HW, D), f),
                ("agent_queries", (1, s["Na"], D), f),
                ("motion_queries", (1, s["Na"], s["K"], D), f),
                ("agent_boxes", (1, s["Na"], 9), f),
                ("agent_mask", (1, s["Na"]), f),
            ],
            "outputs": [("occ_logits", (1, s["Na"], s["To"], H, W), f)],  # instance occupancy
        },
        "planner": {
            "inputs": [
                ("bev", (1, HW, D), f),
                ("sdc_query", (1, 1, D), f),
                ("sdc_motion_queries", (1, s["K"], D), f),
                ("command", (1,), i64),  # official index: 0 right, 1 left, 2 straight
            ],
            "outputs": [("plan", (1, s["Tp"], 2), f)],  # waypoints, ego frame, metres
        },
    }
    if official(cfg):
        official_track_graphs(specs, s)
        official_map_graph(specs, s)
        official_motion_graph(specs, s)
    return specs


def official_track_graphs(specs: dict[str, Any], s: Mapping[str, int]) -> None:
    """The official model's ``track`` and ``track_update`` graphs (in place on ``specs``):
    ``track`` also returns each candidate's input content query ``query_content``, which
    ``track_update`` takes as the official QIM's residual base (the official QIM adds the
    content update to the slot's previous query, not to its decoder output); ``track`` also
    returns the ego query's class logits ``sdc_cls_logits`` (the official scores cover it)."""
    D, f = s["D"], "float32"
    specs["track"]["outputs"].insert(5, ("query_content", (1, s["Nq"], D), f))
    specs["track"]["outputs"].append(("sdc_cls_logits", (1, 1, s["C"]), f))
    specs["track_update"]["inputs"].insert(2, ("query_content", (1, s["Nt"], D), f))


#: The official map head's thing count: the top-k (query, class) pairs of its location decoder
#: that get a mask (the official ``PansegformerHead`` ``test_cfg.max_per_img``).
OFFICIAL_MAP_THINGS = 100


def official_map_graph(specs: dict[str, Any], s: Mapping[str, int]) -> None:
    """The official model's ``map`` graph (in place on ``specs``; ``MapFormer.forward_official``):
    masks at the BEV resolution for the K = ``OFFICIAL_MAP_THINGS`` best (query, class) pairs
    only (``map_thing_index`` query * MC + class, best first; ``map_thing_scores`` their sigmoid
    scores), ReLU mask scores (thresholded raw at 0.5, ``uniad.runtime.official_map``), and the
    learned ``map_query_pos`` beside ``map_queries`` (the official motion head's map keys)."""
    D, M, H, W, f = s["D"], s["M"], s["H"], s["W"], "float32"
    k = min(OFFICIAL_MAP_THINGS, M * s["MC"])
    specs["map"]["outputs"] = [
        ("map_queries", (1, M, D), f),  # the last location-decoder layer's queries
        ("map_query_pos", (1, M, D), f),  # their learned positions
        ("map_cls_logits", (1, M, s["MC"]), f),  # official classes: divider, crossing, contour
        ("map_boxes", (1, M, 4), f),  # normalised (cx, cy, w, h) on the BEV grid
        ("map_thing_index", (1, k), "int64"),  # top-k query * MC + class, best first
        ("map_thing_scores", (1, k), f),  # their sigmoid scores
        ("map_thing_masks", (1, k, H, W), f),  # ReLU mask scores of those pairs' queries
        ("map_stuff_masks", (1, s["S"], H, W), f),  # ReLU mask score (drivable)
    ]


def official_motion_graph(specs: dict[str, Any], s: Mapping[str, int]) -> None:
    """The official model's ``motion`` graph (in place on ``specs``;
    ``MotionHead.forward_official``): LiDAR-frame official boxes, the ego's predicted class
    (``sdc_label``, its anchor group), all M map queries with their learned positions as keys
    (no mask), and the official outputs (``uniad.runtime.official_motion`` decodes them)."""
    D, Na, K, T, f, i64 = s["D"], s["Na"], s["K"], s["T"], "float32", "int64"
    specs["motion"] = {
        "inputs": [
            ("bev", (1, s["H"] * s["W"], D), f),
            ("agent_queries", (1, Na, D), f),  # kept tracks' decoder output embeddings
            ("agent_boxes", (1, Na, 9), f),  # official boxes (x, y, z, w, l, h, yaw, vx, vy)
            ("agent_labels", (1, Na), i64),
            ("agent_mask", (1, Na), f),  # 1.0 = a kept track
            ("sdc_query", (1, 1, D), f),
            ("sdc_box", (1, 1, 9), f),
            ("sdc_label", (1, 1), i64),  # argmax of the ego query's class logits
            ("map_queries", (1, s["M"], D), f),  # all thing queries, last location layer
            ("map_query_pos", (1, s["M"], D), f),  # their learned positions
        ],
        "outputs": [
            # row Na is the ego; x, y offsets from the agent's centre (LiDAR axes, metres),
            # sigma x, sigma y, rho: the official ``traj``
            ("traj", (1, Na + 1, K, T, 5), f),
            ("traj_scores", (1, Na + 1, K), f),  # log-softmax over the modes
            ("motion_queries", (1, Na + 1, K, D), f),  # last layer's traj_query
        ],
    }

"""``uniad world show``: six camera images with projected GT boxes and a BEV picture of the GT.

Reads the nuScenes tables (JSON) and the vector map of a dataroot directly, so it works on any
dataroot written by ``uniad world generate`` (and on real nuScenes for the camera part).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uniad.conventions import MOTION_STEPS, PLAN_STEPS, class_from_category
from uniad.geometry import apply, box_corners, ego2img, invert, quat_to_yaw, transform

#: Mosaic layout (nuScenes style): front row then back row.
LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
#: BGR colour per class.
CLASS_COLOURS = {
    "car": (60, 180, 255),
    "truck": (40, 120, 255),
    "bus": (0, 60, 230),
    "bicycle": (255, 80, 200),
    "pedestrian": (255, 160, 0),
    "traffic_cone": (0, 200, 255),
}
_EDGES = (
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
)


class ShowError(ValueError):
    """A dataroot, scene or sample that cannot be shown; the message says what and how to fix it."""


def _load_tables(data: Path) -> tuple[str, dict[str, list[dict[str, Any]]]]:
    if not data.is_dir():
        raise ShowError(
            f"dataroot {data} does not exist; generate one with 'uniad world generate --out {data} ...'"
        )
    versions = sorted(p.name for p in data.iterdir() if p.is_dir() and p.name.startswith("v1.0-"))
    if len(versions) != 1:
        raise ShowError(
            f"expected exactly one v1.0-* table folder in {data}, found {versions or 'none'}"
        )
    tabs = {}
    for name in (
        "scene",
        "sample",
        "sample_data",
        "ego_pose",
        "calibrated_sensor",
        "sensor",
        "sample_annotation",
        "instance",
        "category",
        "log",
    ):
        path = data / versions[0] / f"{name}.json"
        if not path.exists():
            raise ShowError(f"table {path} is missing; the dataroot is incomplete, regenerate it")
        tabs[name] = json.loads(path.read_text())
    return versions[0], tabs


def _box_of(ann: dict[str, Any], g2e: np.ndarray) -> np.ndarray:
    """Annotation -> box [x, y, z, w, l, h, yaw] in the ego frame given global->ego."""
    c = apply(g2e, np.asarray(ann["translation"], float)[None])[0]
    yaw = quat_to_yaw(ann["rotation"]) + float(np.arctan2(g2e[1, 0], g2e[0, 0]))
    w, ln, h = ann["size"]
    return np.array([c[0], c[1], c[2], w, ln, h, yaw])


def _draw_boxes(img: np.ndarray, boxes: list[tuple[np.ndarray, str]], p: np.ndarray) -> None:
    scale = max(1, int(round(img.shape[1] / 800)))
    for box, cls in boxes:
        corners = box_corners(box)
        q = corners @ p[:3, :3].T + p[:3, 3]
        col = CLASS_COLOURS.get(cls, (255, 255, 255))
        for a, b in _EDGES:
            pa, pb = q[a], q[b]
            if pa[2] < 0.1 and pb[2] < 0.1:
                continue
            if pa[2] < 0.1 or pb[2] < 0.1:  # clip the edge at the near plane
                t = (0.1 - pa[2]) / (pb[2] - pa[2])
                pn = pa + t * (pb - pa)
                pa, pb = (pn, pb) if pa[2] < 0.1 else (pa, pn)
            ua = pa[:2] / pa[2]
            ub = pb[:2] / pb[2]
            if np.abs(np.concatenate([ua, ub])).max() > 1e5:
                continue
            cv2.line(
                img, tuple(int(v) for v in ua), tuple(int(v) for v in ub), col, scale, cv2.LINE_AA
            )


def show(
    data: str | Path,
    out: str | Path,
    scene: str | None = None,
    sample: int = 0,
    boxes: bool = True,
    bev_px: int = 512,
    bev_range_m: float = 50.0,
    width: int = 1344,
) -> Path:
    """Write a PNG: the six cameras (with projected GT boxes) and a forward-up BEV of the GT.

    ``width`` is the width (px) of the camera mosaic; the BEV is as tall as the mosaic. The BEV
    shows the vector map (drivable area, crossings, lane dividers, road boundaries), every
    annotated box with its instance number, each agent's future trajectory (up to 12 steps, 6 s)
    and the ego's future (6 steps, 3 s, green). Returns the PNG path.
    """
    data = Path(data)
    _version, t = _load_tables(data)
    scenes = {s["name"]: s for s in t["scene"]}
    if not scenes:
        raise ShowError(f"{data} has no scenes")
    name = scene or sorted(scenes)[0]
    if name not in scenes:
        raise ShowError(
            f"unknown scene {name!r}; the dataroot has {', '.join(sorted(scenes)[:8])} ..."
        )
    samples = {s["token"]: s for s in t["sample"]}
    chain = [scenes[name]["first_sample_token"]]
    while samples[chain[-1]]["next"]:
        chain.append(samples[chain[-1]]["next"])
    if not 0 <= sample < len(chain):
        raise ShowError(
            f"sample index {sample} is out of range; scene {name} has {len(chain)} samples (0..{len(chain) - 1})"
        )
    stok = chain[sample]
    sensors = {s["token"]: s["channel"] for s in t["sensor"]}
    cs = {c["token"]: c for c in t["calibrated_sensor"]}
    poses = {e["token"]: e for e in t["ego_pose"]}
    sd_by_sample: dict[str, dict[str, dict[str, Any]]] = {}
    for sd in t["sample_data"]:
        if sd.get("is_key_frame", True):
            ch = sensors[cs[sd["calibrated_sensor_token"]]["sensor_token"]]
            sd_by_sample.setdefault(sd["sample_token"], {})[ch] = sd
    cats = {c["token"]: c["name"] for c in t["category"]}
    inst = {i["token"]: i for i in t["instance"]}
    inst_num = {tok: n + 1 for n, tok in enumerate(inst)}
    anns = {a["token"]: a for a in t["sample_annotation"]}
    anns_of: dict[str, list[dict[str, Any]]] = {}
    for a in t["sample_annotation"]:
        anns_of.setdefault(a["sample_token"], []).append(a)

    cams = sd_by_sample.get(stok, {})
    front = cams.get("CAM_FRONT") or next(iter(cams.values()), None)
    if front is None:
        raise ShowError(f"sample {stok} has no camera sample_data")
    pose = poses[front["ego_pose_token"]]
    e2g = transform(pose["translation"], pose["rotation"])
    g2e = invert(e2g)
    gt = []
    for a in anns_of.get(stok, []):
        cls = class_from_category(cats[inst[a["instance_token"]]["category_token"]]) or "car"
        gt.append((a, cls, _box_of(a, g2e)))

    # --- camera mosaic ---------------------------------------------------------------------
    rows = []
    for row in LAYOUT:
        tiles = []
        for ch in row:
            sd = cams.get(ch)
            if sd is None:
                raise ShowError(f"sample {stok} has no {ch} image")
            img = cv2.imread(str(data / sd["filename"]))
            if img is None:
                raise ShowError(f"cannot read image {data / sd['filename']}")
            if boxes:
                c = cs[sd["calibrated_sensor_token"]]
                k = np.asarray(c["camera_intrinsic"], float)
                sx, sy = img.shape[1] / sd["width"], img.shape[0] / sd["height"]
                k = np.diag([sx, sy, 1.0]) @ k
                p = ego2img(k, transform(c["translation"], c["rotation"]))
                _draw_boxes(img, [(b, cls) for _, cls, b in gt], p)
            fs = max(0.35, img.shape[1] / 560)
            org = (4, int(14 * fs / 0.4))
            thick = max(1, int(fs))
            cv2.putText(
                img, ch, org, cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), thick, cv2.LINE_AA
            )
            tiles.append(img)
        rows.append(np.hstack(tiles))
    mosaic = np.vstack(rows)
    target_w = int(width)
    mosaic = cv2.resize(
        mosaic,
        (target_w, int(round(mosaic.shape[0] * target_w / mosaic.shape[1]))),
        interpolation=cv2.INTER_AREA if mosaic.shape[1] > target_w else cv2.INTER_LINEAR,
    )

    # --- BEV ---------------------------------------------------------------------------------
    res = 2 * bev_range_m / bev_px
    bev = np.full((bev_px, bev_px, 3), 40, np.uint8)

    def px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float).reshape(-1, 2)
        col = bev_px / 2 - xy[:, 1] / res
        row = bev_px / 2 - xy[:, 0] / res
        return np.round(np.stack([col, row], 1) * 16).astype(np.int32).reshape(-1, 1, 2)

    def to_ego(poly: list[list[float]]) -> np.ndarray:
        p = np.asarray(poly, float)
        return p @ g2e[:2, :2].T + g2e[:2, 3]

    logs = {lg["token"]: lg for lg in t["log"]}
    loc = logs[scenes[name]["log_token"]]["location"]
    vpath = data / "maps" / "vector" / f"{loc}.json"
    if vpath.exists():
        vm = json.loads(vpath.read_text())
        # one fillPoly per polygon: the drivable pieces overlap, and one call would XOR them
        for p in vm["drivable_area"]:
            cv2.fillPoly(bev, [px(to_ego(p))], (85, 85, 85), cv2.LINE_AA, 4)
        for p in vm["ped_crossings"]:
            cv2.fillPoly(bev, [px(to_ego(p))], (140, 140, 170), cv2.LINE_AA, 4)
        cv2.polylines(
            bev,
            [px(to_ego(p)) for p in vm["lane_dividers"]],
            False,
            (230, 230, 230),
            1,
            cv2.LINE_AA,
            4,
        )
        cv2.polylines(
            bev,
            [px(to_ego(p)) for p in vm["road_boundaries"]],
            False,
            (60, 60, 230),
            2,
            cv2.LINE_AA,
            4,
        )
    for a, cls, box in gt:
        col = CLASS_COLOURS.get(cls, (255, 255, 255))
        fut = []
        nxt = a["next"]
        while nxt and len(fut) < MOTION_STEPS:
            fut.append(apply(g2e, np.asarray(anns[nxt]["translation"], float)[None])[0, :2])
            nxt = anns[nxt]["next"]
        if fut:
            cv2.polylines(bev, [px(np.vstack([box[None, :2], fut]))], False, col, 1, cv2.LINE_AA, 4)
        fp = box_corners(box)[:4, :2]
        cv2.fillPoly(bev, [px(fp)], col, cv2.LINE_AA, 4)
        head = (fp[0] + fp[1]) / 2
        cv2.line(
            bev,
            tuple(px(box[:2])[0, 0] // 16),
            tuple(px(head)[0, 0] // 16),
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        c = px(box[:2])[0, 0] // 16
        cv2.putText(
            bev,
            str(inst_num[a["instance_token"]]),
            (int(c[0]) + 3, int(c[1]) - 3),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.3,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    # ego and its future
    ego_f = [np.zeros(2)]
    for k in range(sample + 1, min(sample + 1 + PLAN_STEPS, len(chain))):
        sdf = sd_by_sample[chain[k]].get("CAM_FRONT") or next(iter(sd_by_sample[chain[k]].values()))
        pf = poses[sdf["ego_pose_token"]]
        ego_f.append(apply(g2e, np.asarray(pf["translation"], float)[None])[0, :2])
    if len(ego_f) > 1:
        cv2.polylines(bev, [px(np.asarray(ego_f))], False, (0, 255, 0), 2, cv2.LINE_AA, 4)
    ego_box = np.array([0.0, 0.0, 0.8, 1.73, 4.08, 1.56, 0.0])
    cv2.fillPoly(bev, [px(box_corners(ego_box)[:4, :2])], (0, 255, 0), cv2.LINE_AA, 4)
    cv2.putText(
        bev,
        f"{name} #{sample}  BEV +-{bev_range_m:.0f} m, forward up",
        (6, 16),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    bev = cv2.resize(bev, (mosaic.shape[0], mosaic.shape[0]), interpolation=cv2.INTER_AREA)
    pic = np.hstack([mosaic, bev])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), pic, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise ShowError(f"cannot write {out}; use a .png path in a writable folder")
    return out

"""Generate a synthetic nuScenes-format data set: towns, simulation, rendering, the v1.0 tables.

Public API: ``generate_world(out_dir, scenes, seed, ...) -> Path`` (the dataroot). Every scene is
independent and deterministic for ``(seed, scene index)``: scenes run in parallel worker processes
(``workers``) and the tables are assembled in scene order, so the bytes do not depend on the number
of workers.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uniad.conventions import (
    CAMERAS,
    CATEGORY_OF_CLASS,
    CLASSES,
    STEP_S,
    WORLD_CLASSES,
    default_rig,
)
from uniad.geometry import transform, yaw_to_quat
from uniad.world.render import Appearance, Part, Renderer, RenderObject, object_parts, paint_ground
from uniad.world.sim import EGO_SIZE, simulate
from uniad.world.town import build_town

#: Agents within this distance (m) of the ego are annotated (contiguously over the scene).
ANNOTATION_RANGE_M = 60.0
#: Agents within this distance are drawn.
RENDER_RANGE_M = 90.0
#: ``num_lidar_pts`` is > 0 only for visible annotations within this distance.
LIDAR_RANGE_M = 50.0
JPEG_QUALITY = 90
BASE_TIMESTAMP_US = 1_600_000_000_000_000

VISIBILITY = [
    {
        "token": "1",
        "level": "v0-40",
        "description": "visibility of whole object is between 0 and 40%",
    },
    {
        "token": "2",
        "level": "v40-60",
        "description": "visibility of whole object is between 40 and 60%",
    },
    {
        "token": "3",
        "level": "v60-80",
        "description": "visibility of whole object is between 60 and 80%",
    },
    {
        "token": "4",
        "level": "v80-100",
        "description": "visibility of whole object is between 80 and 100%",
    },
]
ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
)


def token(*parts: object) -> str:
    """A deterministic 32-hex-digit token for a tuple of parts."""
    return hashlib.md5("|".join(str(p) for p in parts).encode()).hexdigest()


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bin of a visible fraction in [0, 1]: '1' (<40%) .. '4' (>=80%)."""
    if fraction >= 0.8:
        return "4"
    if fraction >= 0.6:
        return "3"
    if fraction >= 0.4:
        return "2"
    return "1"


def parse_image_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H); raises ValueError with the expected form otherwise."""
    try:
        w_s, h_s = text.lower().split("x")
        w, h = int(w_s), int(h_s)
    except ValueError:
        raise ValueError(
            f"bad image size {text!r}; expected WIDTHxHEIGHT, e.g. 224x128 or 1600x900"
        ) from None
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise ValueError(f"bad image size {text!r}; width and height must be between 16 and 8192")
    return w, h


#: The nuScenes tables written per scene (and merged over scenes), in writing order.
SCENE_TABLES = (
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "log",
    "instance",
    "sample_annotation",
)


def _empty_tables() -> dict[str, list[dict[str, Any]]]:
    """``{table: []}`` for every name of ``SCENE_TABLES``, in that order."""
    return {k: [] for k in SCENE_TABLES}


_RENDERERS: dict[tuple[int, int], Renderer] = {}


def _renderer(size: tuple[int, int]) -> Renderer:
    if size not in _RENDERERS:
        _RENDERERS[size] = Renderer(size)
    return _RENDERERS[size]


def _attr(agent: Any, speed: float) -> str:
    if agent.cls == "traffic_cone":
        return ""
    if agent.cls == "pedestrian":
        return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
    if agent.cls == "bicycle":
        return "cycle.with_rider"
    if agent.attr == "vehicle.parked":
        return "vehicle.parked"
    return "vehicle.moving" if speed > 0.3 else "vehicle.stopped"


@dataclass
class SceneWorld:
    """One scene's town, recorded simulation, appearance, ground texture and renderer.

    Built deterministically from ``(seed, index)``; ``render(f)`` draws keyframe ``f`` exactly as
    the generator does (agent ``k`` of ``rec.agents`` has instance id ``k + 1`` in the id buffers).
    """

    seed: int
    index: int
    town: Any
    rec: Any
    app: Appearance
    ground: Any
    renderer: Renderer
    dists: np.ndarray  # (T, A) distance of every agent to the ego
    _templates: dict[int, list[Part]] = field(default_factory=dict)

    @classmethod
    def build(
        cls, seed: int, index: int, image_size_wh: tuple[int, int], frames: int
    ) -> SceneWorld:
        rng = np.random.default_rng([int(seed), int(index)])
        town = build_town(rng, f"synth-town-{seed}-{index:04d}")
        rec = simulate(town, rng, frames)
        app = Appearance.sample(rng)
        res = 0.1 if image_size_wh[0] >= 800 else 0.2
        ground = paint_ground(town, rng, res)
        ego_xy = rec.ego[:, :2]
        dists = np.hypot(
            rec.states[..., 0] - ego_xy[:, None, 0], rec.states[..., 1] - ego_xy[:, None, 1]
        )
        return cls(
            int(seed), int(index), town, rec, app, ground, _renderer(tuple(image_size_wh)), dists
        )

    def ego2local(self, f: int) -> np.ndarray:
        """(4, 4) ego pose of keyframe ``f`` in the town's local frame."""
        ex, ey, eyaw, _ = self.rec.ego[f]
        return transform([ex, ey, 0.0], yaw_to_quat(eyaw))

    def box(self, f: int, k: int) -> np.ndarray:
        """Box [x, y, z, w, l, h, yaw] of agent ``k`` at keyframe ``f`` (local frame, z = centre)."""
        x, y, yaw, _v = self.rec.states[f, k]
        w, ln, h = self.rec.agents[k].size
        return np.array([x, y, h / 2, w, ln, h, yaw])

    def render(self, f: int) -> tuple[list[np.ndarray], list[np.ndarray], dict[int, float]]:
        """Keyframe ``f``: six BGR images, six int32 id buffers and the unoccluded areas per id."""
        objs = []
        for k, a in enumerate(self.rec.agents):
            if self.dists[f, k] > RENDER_RANGE_M:
                continue
            if k not in self._templates:  # the parts in the agent's own frame, built once
                w, ln, h = a.size
                origin = np.array([0.0, 0.0, h / 2, w, ln, h, 0.0])
                self._templates[k] = object_parts(
                    a.cls, origin, a.colour, seed=a.id * 7919 + self.index
                )
            x, y, yaw, _v = self.rec.states[f, k]
            c, s = math.cos(yaw), math.sin(yaw)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            parts = [
                Part(p.corners @ rot.T + [x, y, 0.0], p.colour, p.face_colours, p.layer)
                for p in self._templates[k]
            ]
            objs.append(RenderObject(k + 1, parts))
        frng = np.random.default_rng([self.seed, self.index, f, 7])
        images, ids = self.renderer.render(self.ego2local(f), objs, self.app, self.ground, frng)
        return images, ids, dict(self.renderer.last_areas)


def generate_scene(job: dict[str, Any]) -> dict[str, Any]:
    """Simulate, render and write the JPEGs of one scene; return its table rows.

    ``job``: index, seed, image_size_wh, frames, dataroot. Returns {"tables": {name: [rows]},
    "vector_map": dict, "location": str, "mask": np.ndarray, "map_token": str}.
    """
    i, seed = int(job["index"]), int(job["seed"])
    size = tuple(job["image_size_wh"])
    frames = int(job["frames"])
    root = Path(job["dataroot"])
    name = f"scene-{i:04d}"
    location = f"synth-town-{seed}-{i:04d}"
    sc = SceneWorld.build(seed, i, size, frames)  # type: ignore[arg-type]
    town, rec = sc.town, sc.rec
    l2g = town.local2global
    theta = math.atan2(l2g[1, 0], l2g[0, 0])
    tabs = _empty_tables()
    scene_tok = token(seed, name, "scene")
    log_tok = token(seed, name, "log")
    map_tok = token(seed, location, "map")
    rig = default_rig(size)  # type: ignore[arg-type]
    cs_tok = {}
    for cam in CAMERAS:
        c = rig[cam]
        cs_tok[cam] = token(seed, name, cam, "calibrated_sensor")
        tabs["calibrated_sensor"].append(
            {
                "token": cs_tok[cam],
                "sensor_token": token("sensor", cam),
                "translation": [float(v) for v in c.translation],
                "rotation": [float(v) for v in c.rotation],
                "camera_intrinsic": [[float(v) for v in row] for row in c.intrinsic],
            }
        )
    tabs["log"].append(
        {
            "token": log_tok,
            "logfile": f"{location}-{name}",
            "vehicle": "synth-ego",
            "date_captured": "2026-01-01",
            "location": location,
        }
    )
    # which agents are annotated: contiguous range of frames where they come within range
    dists = sc.dists
    in_range = dists < ANNOTATION_RANGE_M
    first = np.where(in_range.any(0), in_range.argmax(0), -1)
    last = np.where(in_range.any(0), frames - 1 - in_range[::-1].argmax(0), -1)
    annotated = [k for k in range(len(rec.agents)) if first[k] >= 0]
    ann_tok = {
        (k, f): token(seed, name, "ann", k, f)
        for k in annotated
        for f in range(first[k], last[k] + 1)
    }
    sample_toks = [token(seed, name, "sample", f) for f in range(frames)]
    t0 = BASE_TIMESTAMP_US + i * 100_000_000
    prev_sd = {cam: "" for cam in CAMERAS}
    sd_toks = {(cam, f): token(seed, name, cam, "sd", f) for cam in CAMERAS for f in range(frames)}
    ann_rows: dict[tuple[int, int], dict[str, Any]] = {}
    for f in range(frames):
        ts = t0 + int(round(f * STEP_S * 1e6))
        eyaw = rec.ego[f, 2]
        ego2local = sc.ego2local(f)
        images, ids, areas = sc.render(f)
        counts = np.zeros(len(rec.agents) + 1, np.int64)
        for idb in ids:
            counts += np.bincount(idb.ravel(), minlength=len(rec.agents) + 1)
        ego_global = l2g @ ego2local
        ego_tok = {}
        for cam, img in zip(CAMERAS, images, strict=True):
            fname = f"samples/{cam}/{name}__{cam}__{ts}.jpg"
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for {fname}")
            (root / fname).write_bytes(buf.tobytes())
            ep = token(seed, name, cam, "ego_pose", f)
            ego_tok[cam] = ep
            tabs["ego_pose"].append(
                {
                    "token": ep,
                    "timestamp": ts,
                    "translation": [float(ego_global[0, 3]), float(ego_global[1, 3]), 0.0],
                    "rotation": [float(v) for v in yaw_to_quat(eyaw + theta)],
                }
            )
            tok = sd_toks[(cam, f)]
            tabs["sample_data"].append(
                {
                    "token": tok,
                    "sample_token": sample_toks[f],
                    "ego_pose_token": ep,
                    "calibrated_sensor_token": cs_tok[cam],
                    "timestamp": ts,
                    "fileformat": "jpg",
                    "is_key_frame": True,
                    "height": int(size[1]),
                    "width": int(size[0]),
                    "filename": fname,
                    "prev": prev_sd[cam],
                    "next": sd_toks[(cam, f + 1)] if f + 1 < frames else "",
                }
            )
            prev_sd[cam] = tok
        tabs["sample"].append(
            {
                "token": sample_toks[f],
                "timestamp": ts,
                "prev": sample_toks[f - 1] if f > 0 else "",
                "next": sample_toks[f + 1] if f + 1 < frames else "",
                "scene_token": scene_tok,
            }
        )
        for k in annotated:
            if not first[k] <= f <= last[k]:
                continue
            a = rec.agents[k]
            x, y, yaw, v = rec.states[f, k]
            w, ln, h = a.size
            vis_px = int(counts[k + 1])
            area = areas.get(k + 1, 0.0)
            frac = min(1.0, vis_px / area) if area > 0 else 0.0
            d = float(dists[f, k])
            lidar = 0
            if vis_px > 0 and d < LIDAR_RANGE_M:
                lidar = max(1, int(round(frac * (ln * h + w * h) * 2000.0 / max(d, 2.0) ** 2)))
            radar = lidar // 20 if a.cls not in ("pedestrian", "traffic_cone") else 0
            g = l2g @ np.array([x, y, h / 2, 1.0])
            attr = _attr(a, float(v))
            ann_rows[(k, f)] = {
                "token": ann_tok[(k, f)],
                "sample_token": sample_toks[f],
                "instance_token": token(seed, name, "instance", k),
                "visibility_token": visibility_token(frac),
                "attribute_tokens": [token("attribute", attr)] if attr else [],
                "translation": [float(g[0]), float(g[1]), float(g[2])],
                "size": [float(w), float(ln), float(h)],
                "rotation": [float(q) for q in yaw_to_quat(yaw + theta)],
                "prev": ann_tok[(k, f - 1)] if f > first[k] else "",
                "next": ann_tok[(k, f + 1)] if f < last[k] else "",
                "num_lidar_pts": lidar,
                "num_radar_pts": radar,
            }
    for k in annotated:
        for f in range(first[k], last[k] + 1):
            tabs["sample_annotation"].append(ann_rows[(k, f)])
        a = rec.agents[k]
        tabs["instance"].append(
            {
                "token": token(seed, name, "instance", k),
                "category_token": token("category", CATEGORY_OF_CLASS[a.cls]),
                "nbr_annotations": int(last[k] - first[k] + 1),
                "first_annotation_token": ann_tok[(k, first[k])],
                "last_annotation_token": ann_tok[(k, last[k])],
            }
        )
    turns = ", ".join(rec.ego_turns) or "none"
    tabs["scene"].append(
        {
            "token": scene_tok,
            "log_token": log_tok,
            "nbr_samples": frames,
            "first_sample_token": sample_toks[0],
            "last_sample_token": sample_toks[-1],
            "name": name,
            "description": f"synthetic town {location}; {len(annotated)} annotated agents; ego turns: {turns}",
        }
    )
    # a small drivable-area mask (1 m / px, town-local frame) for the devkit's map table
    x0, y0, x1, y1 = town.bounds
    mask = np.zeros((int(y1 - y0) + 1, int(x1 - x0) + 1), np.uint8)
    for piece in town.drivable_pieces:
        cv2.fillPoly(mask, [np.round(piece - [x0, y0]).astype(np.int32).reshape(-1, 1, 2)], 255)
    return {
        "tables": tabs,
        "vector_map": town.vector_map(),
        "location": location,
        "mask": mask[::-1].copy(),
        "map_token": map_tok,
        "log_token": log_tok,
        "name": name,
    }


def _init_worker() -> None:
    cv2.setNumThreads(1)


def generate_world(
    out_dir: str | os.PathLike[str],
    scenes: int,
    seed: int,
    image_size_wh: tuple[int, int] = (1600, 900),
    frames: int = 40,
    workers: int = 2,
    version: str = "v1.0-synth",
    val_fraction: float = 0.2,
    progress: bool = True,
) -> Path:
    """Generate ``scenes`` scenes of ``frames`` keyframes (2 Hz) into the dataroot ``out_dir``.

    Writes ``out_dir/<version>/*.json`` (the nuScenes v1.0 tables), ``out_dir/samples/CAM_*/*.jpg``
    (six (H, W) = image_size_wh[::-1] JPEGs per keyframe), ``out_dir/maps/<token>.png`` and
    ``out_dir/maps/vector/<location>.json`` (the vector map, docs/DESIGN.md), and
    ``out_dir/splits.json`` ({"train": [scene names], "val": [scene names]}). Deterministic for
    ``seed``. Returns the dataroot path.
    """
    if int(scenes) < 1:
        raise ValueError(f"scenes must be >= 1 (got {scenes}); pass e.g. --scenes 10")
    if int(frames) < 2:
        raise ValueError(
            f"frames must be >= 2 (got {frames}); nuScenes scenes have about 40 keyframes"
        )
    w, h = (int(v) for v in image_size_wh)
    if w < 16 or h < 16 or w > 8192 or h > 8192:
        raise ValueError(f"bad image size {w}x{h}; width and height must be between 16 and 8192")
    if not version.startswith("v1.0-") or "/" in version:
        raise ValueError(f"bad version {version!r}; expected a name like 'v1.0-synth'")
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1) (got {val_fraction})")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1 (got {workers})")
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    for cam in CAMERAS:
        (root / "samples" / cam).mkdir(parents=True, exist_ok=True)
    (root / "maps" / "vector").mkdir(parents=True, exist_ok=True)
    (root / version).mkdir(parents=True, exist_ok=True)
    jobs = [
        {
            "index": i,
            "seed": int(seed),
            "image_size_wh": (w, h),
            "frames": int(frames),
            "dataroot": str(root),
        }
        for i in range(int(scenes))
    ]
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="world scenes", unit="scene", disable=not progress)
    results: list[dict[str, Any]] = []
    if workers == 1 or len(jobs) == 1:
        for job in jobs:
            results.append(generate_scene(job))
            bar.update(1)
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(int(workers), len(jobs)), initializer=_init_worker) as pool:
            for r in pool.imap_unordered(generate_scene, jobs):
                results.append(r)
                bar.update(1)
    bar.close()
    results.sort(key=lambda r: r["name"])
    tables = _empty_tables()
    maps = []
    for r in results:
        for k, rows in r["tables"].items():
            tables[k].extend(rows)
        fname = f"maps/{r['map_token']}.png"
        cv2.imwrite(str(root / fname), r["mask"])
        maps.append(
            {
                "token": r["map_token"],
                "log_tokens": [r["log_token"]],
                "category": "semantic_prior",
                "filename": fname,
            }
        )
        (root / "maps" / "vector" / f"{r['location']}.json").write_text(json.dumps(r["vector_map"]))
    tables["map"] = maps
    tables["sensor"] = [
        {"token": token("sensor", cam), "channel": cam, "modality": "camera"} for cam in CAMERAS
    ]
    tables["category"] = [
        {
            "token": token("category", CATEGORY_OF_CLASS[c]),
            "name": CATEGORY_OF_CLASS[c],
            "description": f"{c} (synthetic world)",
        }
        for c in CLASSES
    ]
    tables["attribute"] = [
        {"token": token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES
    ]
    tables["visibility"] = VISIBILITY
    for k, rows in tables.items():
        (root / version / f"{k}.json").write_text(json.dumps(rows, indent=0))
    names = [r["name"] for r in results]
    order = np.random.default_rng([int(seed), 99]).permutation(len(names))
    n_val = int(round(len(names) * float(val_fraction)))
    if val_fraction > 0 and len(names) >= 2:
        n_val = min(max(n_val, 1), len(names) - 1)
    val = sorted(names[int(j)] for j in order[:n_val])
    train = [n for n in names if n not in val]
    (root / "splits.json").write_text(json.dumps({"train": train, "val": val}, indent=1))
    info = {
        "generator": "uniad world generate",
        "seed": int(seed),
        "scenes": int(scenes),
        "frames": int(frames),
        "image_size_wh": [w, h],
        "version": version,
        "classes": list(WORLD_CLASSES),
        # the ego vehicle (w, l, h) m; the ego pose is its box centre on the ground (z = 0)
        "ego_size_wlh": [float(v) for v in EGO_SIZE],
        "ego_origin": "box centre on the ground",
    }
    (root / "world_info.json").write_text(json.dumps(info, indent=1))
    return root


def open_scene(
    data: str | None, scene: str | None, n: int, size_wh: tuple[int, int], seed: int, tmp: Path
):
    """(dataroot, scene name) with at least ``n`` keyframes; generates one if none is given."""
    from uniad.dataset import NuScenesDataset

    if data is None:
        from uniad.world.generate import generate_world

        root = generate_world(
            tmp / f"scene_{size_wh[0]}x{size_wh[1]}",
            scenes=1,
            seed=seed,
            image_size_wh=size_wh,
            frames=max(n, 4),
            workers=1,
            val_fraction=0.0,
            progress=False,
        )
        data = str(root)
    ds = NuScenesDataset(data)
    names = ds.scene_names()
    name = scene or names[0]
    if name not in names:
        raise SystemExit(f"scene {name!r} not in {data}; scenes: {', '.join(names)}")
    return ds, name

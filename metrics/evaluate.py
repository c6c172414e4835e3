"""``uniad eval``: replay every scene of a split through the served runtime and score it.

What is served is what is measured: each keyframe goes through ``uniad.runtime.orchestrator.Runtime.step``
(the ONNX graphs, the tracker, the collision optimizer) exactly as a client's frame would, and
the metrics read the **result dict** (docs/ARCHITECTURE.md schema). Per keyframe,
:class:`Evaluator` feeds every accumulator of ``metrics.*`` from the result and the dataset's
``Sample`` (ground truth in the same ego frame); per scene it scores the plans (they need the
scene's future keyframes); at the end the devkit scores the tracking submission.

Ground truth used (docs/METRICS.md has the full conventions):

- motion: GT agents whose centre lies on the runtime's BEV grid;
- planning: keyframes with a previous keyframe (the constant-velocity baseline needs it) and a
  valid 3 s ego future; the other agents are the vehicles and pedestrians annotated in the
  future keyframes, moved into the current ego frame;
- occupancy: the dataset's instance occupancy on the result's occupancy grid; the result's
  occupancy instances (per track) come from the ``occ`` graph's per-agent logits of the same
  step (the merged mask of the result is their union), see ``occupancy_instances``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniad.conventions import CLASSES, PLAN_STEPS, STATIC_CLASSES, BEVGrid
from uniad.frame import sample_calibration, sample_frame
from uniad.geometry import apply_2d, invert, yaw_of
from uniad.metrics.map_iou import MapAccumulator, decode_map
from uniad.metrics.motion import (
    MotionAccumulator,
    constant_position_forecast,
    constant_velocity_forecast,
)
from uniad.metrics.occupancy import (
    OccupancyAccumulator,
    constant_velocity_occupancy,
    decode_occupancy,
    grid_of,
)
from uniad.metrics.planning import PlanningAccumulator, constant_velocity_plan
from uniad.metrics.tracking import TrackingSubmission
from uniad.wire import rle_decode, rle_encode

#: Classes whose future boxes are obstacles for the planning collision rate and whose boxes
#: form the occupancy (vehicles and pedestrians, as UniAD's occupancy / planning targets).
AGENT_CLASSES: tuple[str, ...] = tuple(c for c in CLASSES if c not in STATIC_CLASSES)
MOTION_KEYS = ("min_ade", "min_fde", "miss_rate", "epa")
OCC_KEYS = ("iou_near", "iou_far", "vpq_near", "vpq_far")


def _label_name(label: Any) -> str:
    return label if isinstance(label, str) else CLASSES[int(label)]


def result_tracks(result: dict[str, Any]) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(ids (N,) int64, class names (N,), boxes (N, 9) BOX_FIELDS) of a result's tracks."""
    tracks = result.get("tracks") or []
    ids = np.array([int(t["id"]) for t in tracks], dtype=np.int64)
    labels = [_label_name(t["label"]) for t in tracks]
    boxes = np.zeros((len(tracks), 9))
    for i, t in enumerate(tracks):
        boxes[i, 0:3] = t["center"]
        boxes[i, 3:6] = t["size"]
        boxes[i, 6] = t["yaw"]
        boxes[i, 7:9] = t.get("velocity", [0.0, 0.0])[:2]
    return ids, labels, boxes


def result_forecasts(result: dict[str, Any]) -> dict[int, np.ndarray]:
    """``{track_id: (K, T, 2)}`` ego-frame forecast modes of a result, most probable first."""
    out = {}
    for f in result.get("forecasts") or []:
        modes = sorted(f["modes"], key=lambda m: -float(m["probability"]))
        out[int(f["track_id"])] = np.array([m["trajectory"] for m in modes], dtype=np.float64)
    return out


@dataclass
class _Record:
    """What the scene-level planning scores keep of one keyframe."""

    index: int
    timestamp_us: int
    ego2global: np.ndarray  # (4, 4)
    agent_boxes: np.ndarray  # (M, 5) x, y, w, l, yaw in this keyframe's ego frame
    ego_future: np.ndarray  # (6, 2)
    ego_future_valid: np.ndarray  # (6,)
    ego_size: np.ndarray  # (3,)
    plan: np.ndarray  # (6, 2)
    plan_raw: np.ndarray  # (6, 2)


class Evaluator:
    """Accumulates every metric and baseline from (Sample, result) pairs, scene by scene.

    ``grid``: the runtime's BEV grid; GT agents outside it are not motion targets. Call
    :meth:`add` for each keyframe of a scene in time order, then :meth:`end_scene`.
    """

    def __init__(self, grid: BEVGrid) -> None:
        self.grid = grid
        self.tracking = TrackingSubmission()
        self.map = MapAccumulator()
        self.motion = {k: MotionAccumulator() for k in ("model", "cv", "cp")}
        self.occupancy = {k: OccupancyAccumulator() for k in ("model", "cv")}
        self.planning = {k: PlanningAccumulator() for k in ("model", "raw", "cv")}
        self._scene: list[_Record] = []
        self.num_frames = 0

    # --- per keyframe ------------------------------------------------------------------------
    def add(self, sample: Any, result: dict[str, Any], map_gt: np.ndarray | None = None) -> None:
        """Score one keyframe's ``result`` against ``sample`` (a ``uniad.dataset.Sample``).

        ``map_gt`` (4, H, W): GT map masks on the grid of the result's map when it differs from
        the sample's grid (default: ``sample.map_masks``).
        """
        ids, labels, boxes = result_tracks(result)
        self.tracking.add(sample.sample_token, result.get("tracks") or [], sample.ego2global)
        self._add_motion(sample, result, ids, labels, boxes)
        if result.get("occupancy"):
            pred_ids, occ_grid = decode_occupancy(result["occupancy"])
            self._check_grid(occ_grid, sample, "occupancy")
            gt = sample.occupancy
            valid = sample.occupancy_valid
            self.occupancy["model"].update(pred_ids, gt, occ_grid, valid)
            agents = np.array([lab in AGENT_CLASSES for lab in labels], dtype=bool)
            cv = constant_velocity_occupancy(boxes[agents], ids[agents], occ_grid)
            self.occupancy["cv"].update(cv, gt, occ_grid, valid)
        if result.get("map") and sample.has_map:
            pred_map, map_grid = decode_map(result["map"])
            if map_gt is None:
                self._check_grid(map_grid, sample, "map")
                map_gt = sample.map_masks
            self.map.update(pred_map, map_gt)
        keep = np.array([_label_name(lab) in AGENT_CLASSES for lab in sample.gt_labels], bool)
        gb = np.asarray(sample.gt_boxes, dtype=np.float64)[keep]
        plan = result["plan"]
        self._scene.append(
            _Record(
                index=int(sample.index_in_scene),
                timestamp_us=int(sample.timestamp_us),
                ego2global=np.asarray(sample.ego2global, dtype=np.float64),
                agent_boxes=np.column_stack([gb[:, 0:2], gb[:, 3:5], gb[:, 6]]),
                ego_future=np.asarray(sample.ego_future_traj, dtype=np.float64),
                ego_future_valid=np.asarray(sample.ego_future_valid, dtype=bool),
                ego_size=np.asarray(sample.ego_size, dtype=np.float64),
                plan=np.asarray(plan["trajectory"], dtype=np.float64),
                plan_raw=np.asarray(plan["trajectory_raw"], dtype=np.float64),
            )
        )
        self.num_frames += 1

    @staticmethod
    def _check_grid(grid: BEVGrid, sample: Any, what: str) -> None:
        if sample.grid != grid:
            raise ValueError(
                f"the result's {what} grid {grid} differs from the GT grid {sample.grid}; load "
                "the sample with grid=<the result's grid> (or pass map_gt for the map)"
            )

    def _on_grid(self, boxes: np.ndarray) -> np.ndarray:
        """(N,) bool: box centres (N, >=2) inside the BEV grid's extent."""
        g = self.grid
        x, y = boxes[:, 0], boxes[:, 1]
        return (x >= g.x_min) & (x <= g.x_max) & (y >= g.y_min) & (y <= g.y_max)

    def _add_motion(
        self,
        sample: Any,
        result: dict[str, Any],
        ids: np.ndarray,
        labels: list[str],
        boxes: np.ndarray,
    ) -> None:
        fc = result_forecasts(result)
        pred_on_grid = self._on_grid(boxes)
        # the predicted agents: tracks on the grid with a forecast
        sel = [i for i, tid in enumerate(ids) if int(tid) in fc and pred_on_grid[i]]
        pred_xy = boxes[sel, 0:2]
        pred_labels = [labels[i] for i in sel]
        gt_boxes = np.asarray(sample.gt_boxes, dtype=np.float64)
        on_grid = self._on_grid(gt_boxes)
        gt = (
            gt_boxes[on_grid, 0:2],
            [_label_name(lab) for lab, k in zip(sample.gt_labels, on_grid, strict=True) if k],
            np.asarray(sample.gt_future_traj)[on_grid],
            np.asarray(sample.gt_future_valid)[on_grid],
        )
        model = [fc[int(ids[i])] for i in sel]
        cv = [constant_velocity_forecast(boxes[i, 0:2], boxes[i, 7:9]) for i in sel]
        cp = [constant_position_forecast(boxes[i, 0:2]) for i in sel]
        for key, trajs in (("model", model), ("cv", cv), ("cp", cp)):
            self.motion[key].update(pred_xy, pred_labels, trajs, *gt)

    # --- per scene ---------------------------------------------------------------------------
    def end_scene(self) -> None:
        """Score the plans of the scene just added (needs its future keyframes) and reset."""
        recs = self._scene
        for i, r in enumerate(recs):
            if i == 0 or not r.ego_future_valid.all() or i + PLAN_STEPS >= len(recs):
                continue
            prev = recs[i - 1]
            if prev.index != r.index - 1 or any(
                recs[i + k].index != r.index + k for k in range(1, PLAN_STEPS + 1)
            ):
                continue  # a gap in the keyframes: no reliable past / future
            g2e = invert(r.ego2global)
            agents = []
            for k in range(1, PLAN_STEPS + 1):
                f = recs[i + k]
                fut2cur = g2e @ f.ego2global
                b = f.agent_boxes.copy()
                if len(b):
                    b[:, 0:2] = apply_2d(fut2cur, b[:, 0:2])
                    b[:, 4] = b[:, 4] + yaw_of(fut2cur)
                agents.append(b)
            prev_xy = apply_2d(g2e @ prev.ego2global, np.zeros(2))
            dt = 1e-6 * (r.timestamp_us - prev.timestamp_us)
            plans = {"model": r.plan, "raw": r.plan_raw, "cv": constant_velocity_plan(prev_xy, dt)}
            for key, plan in plans.items():
                self.planning[key].update(
                    plan, r.ego_future, r.ego_future_valid, r.ego_size, agents
                )
        self._scene = []

    # --- final -------------------------------------------------------------------------------
    def compute(self, tracking: dict[str, Any]) -> dict[str, Any]:
        """The metrics.json dict (docs/ARCHITECTURE.md keys plus details) with ``tracking`` given."""
        if self._scene:
            self.end_scene()
        motion = {k: acc.compute() for k, acc in self.motion.items()}
        occ = {k: acc.compute() for k, acc in self.occupancy.items()}
        plan = {k: acc.compute() for k, acc in self.planning.items()}

        def motion_block(m: dict[str, Any]) -> dict[str, Any]:
            out = {k: m[k] for k in MOTION_KEYS}
            out["ade_per_step"] = m["ade_per_step"]
            out["groups"] = {
                g: {k: v[k] for k in (*MOTION_KEYS, "num_tp", "num_fp", "num_gt")}
                for g, v in m["groups"].items()
            }
            return out

        def plan_block(p: dict[str, Any]) -> dict[str, Any]:
            keys = ("l2", "collision", "l2_stp3", "collision_stp3", "l2_per_step")
            return {k: p[k] for k in (*keys, "collision_per_step", "num_samples")}

        def occ_block(o: dict[str, Any]) -> dict[str, Any]:
            keys = (*OCC_KEYS, "iou_per_step_near", "iou_per_step_far", "num_samples")
            return {k: o[k] for k in keys}

        return {
            "tracking": tracking,
            "map": self.map.compute(),
            "motion": motion_block(motion["model"]),
            "occupancy": occ_block(occ["model"]),
            "planning": plan_block(plan["model"]),
            "baselines": {
                "motion_constant_velocity": motion_block(motion["cv"]),
                "motion_constant_position": motion_block(motion["cp"]),
                "planning_constant_velocity": plan_block(plan["cv"]),
                "planning_raw": plan_block(plan["raw"]),
                "occupancy_constant_velocity": occ_block(occ["cv"]),
            },
        }


# --- the runtime replay ------------------------------------------------------------------------
def occupancy_instances(
    trace: dict[str, Any], result: dict[str, Any], logit_threshold: float
) -> list[dict[str, Any]]:
    """Per-track occupancy of one step from its ``occ`` graph trace: ``[{"track_id", "data"}]``.

    Each cell goes to the agent with the largest logit among those above ``logit_threshold``
    (the runtime's merged occupancy is exactly the union). Agents are the rows with
    ``agent_mask``; each is identified with the reported track of the same box.
    """
    occ_in, occ_out = trace["occ"]["inputs"], trace["occ"]["outputs"]
    n = int(np.asarray(occ_in["agent_mask"])[0].sum())
    if n == 0:
        return []
    logits = np.asarray(occ_out["occ_logits"])[0][:n]  # (n, To, H, W)
    agent_xy = np.asarray(occ_in["agent_boxes"])[0][:n, 0:2].astype(np.float64)
    ids, _, boxes = result_tracks(result)
    if len(ids) == 0:
        return []
    d = np.linalg.norm(agent_xy[:, None] - boxes[None, :, 0:2], axis=-1)  # (n, N)
    agent_ids = ids[np.argmin(d, axis=1)]
    best = logits.argmax(axis=0)  # (To, H, W)
    occupied = logits.max(axis=0) > logit_threshold
    out = []
    for a in range(n):
        mask = occupied & (best == a)
        if mask.any():
            out.append({"track_id": int(agent_ids[a]), "data": rle_encode(mask)})
    return out


def _check_instances(occ: dict[str, Any]) -> None:
    """The per-track instances must cover exactly the result's merged occupancy."""
    shape = [int(v) for v in occ["shape"]]
    union = np.zeros(shape, dtype=bool)
    for inst in occ["instances"]:
        union |= rle_decode(inst["data"], shape)
    if not np.array_equal(union, rle_decode(occ["data"], shape)):
        raise RuntimeError(
            "the occupancy instances rebuilt from the occ graph's logits differ from the result's "
            "merged occupancy: the runtime's merge rule changed; update "
            "metrics.evaluate.occupancy_instances to match uniad.runtime.orchestrator"
        )


def noisy_images(images: Any, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """uint8 images (..., H, W, 3) plus Gaussian noise of ``sigma`` grey levels, rounded and
    clipped to uint8 (``uniad eval --image-noise``)."""
    x = np.asarray(images, dtype=np.float32)
    x = x + rng.normal(0.0, sigma, x.shape).astype(np.float32)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def evaluate_split(
    data: str | os.PathLike[str],
    split: str,
    out_dir: str | os.PathLike[str],
    models: str | os.PathLike[str] | None = None,
    max_scenes: int | None = None,
    threads: int | None = None,
    progress: bool = True,
    provider: str | None = None,
    precision: str = "fp32",
    image_noise: float = 0.0,
    noise_seed: int = 0,
) -> dict[str, Any]:
    """Replay ``split`` of the dataroot ``data`` through ``Runtime(models)``; returns metrics.

    ``image_noise`` > 0 adds Gaussian noise of that many grey levels to every camera image
    (``noisy_images``, seeded by ``noise_seed``) before the runtime sees it.

    Writes ``out_dir/tracking_submission.json`` and the devkit's output under
    ``out_dir/tracking/``; the caller writes metrics.json / metrics.md (``uniad.metrics.report``).
    """
    from tqdm import tqdm

    from uniad.dataset import NuScenesDataset
    from uniad.metrics.tracking import evaluate_tracking
    from uniad.runtime.orchestrator import Runtime

    out_dir = Path(out_dir)
    ds = NuScenesDataset(Path(data), split=split)
    scenes = ds.scene_names()
    if max_scenes is not None:
        if max_scenes < 1:
            raise ValueError(f"--max-scenes must be >= 1 (got {max_scenes})")
        scenes = scenes[:max_scenes]
    if not scenes:
        raise ValueError(f"split {split!r} of {data} has no scenes; pick another split or 'all'")
    if not image_noise >= 0.0:
        raise ValueError(f"--image-noise must be >= 0 grey levels (got {image_noise})")
    rng = np.random.default_rng(noise_seed)
    rt = Runtime(
        Path(models) if models is not None else None,
        threads=threads,
        provider=provider,
        precision=precision,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    ev = Evaluator(rt.grid)
    total = sum(len(ds.scene_samples(s)) for s in scenes)
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc="eval", unit="frame", disable=not progress)
    for scene in scenes:
        tokens = ds.scene_samples(scene)
        state = None
        occ_grid: BEVGrid | None = None
        for tok in tokens:
            sample = ds.load(tok, grid=occ_grid or rt.grid)
            if state is None:
                state = rt.new_state(sample_calibration(sample))
            trace: dict[str, Any] = {}
            images = noisy_images(sample.images, image_noise, rng) if image_noise > 0 else None
            frame = sample_frame(sample, images)
            state, result = rt.step(state, frame, include_map=True, trace=trace)
            occ = result.get("occupancy")
            if occ is not None:
                if not occ.get("instances"):
                    occ["instances"] = occupancy_instances(
                        trace, result, rt.settings.occ_logit_threshold
                    )
                    _check_instances(occ)
                g = grid_of(occ)
                if g != sample.grid:  # the result's occupancy grid is not the runtime grid
                    occ_grid = g
                    sample = ds.load(tok, grid=g)
            map_gt = None
            if result.get("map"):
                mg = grid_of(result["map"])
                if mg != sample.grid:
                    map_gt = ds.map_for(tok, mg)[0]
            ev.add(sample, result, map_gt=map_gt)
            bar.update(1)
        ev.end_scene()
    bar.close()
    replay_s = time.perf_counter() - t0

    sub_path = ev.tracking.write(out_dir / "tracking_submission.json")
    tracking = evaluate_tracking(data, sub_path, scenes, out_dir / "tracking")
    metrics = ev.compute(tracking)
    metrics["meta"] = {
        "data": str(Path(data).resolve()),
        "split": split,
        "scenes": scenes,
        "frames": ev.num_frames,
        "models": str(rt.models_dir),
        "model": {"name": rt.model_name, "version": rt.model_version},
        "config": rt.config.get("name"),
        "provider": getattr(rt.backend, "provider", None),
        "precision": getattr(rt.backend, "precision", None),
        "graph_precision": getattr(rt.backend, "graph_precision", None),
        "image_noise": {"sigma": float(image_noise), "seed": int(noise_seed)}
        if image_noise > 0
        else None,
        "replay_s": round(replay_s, 3),
        "frames_per_s": round(ev.num_frames / replay_s, 3) if replay_s > 0 else None,
    }
    return metrics


def write_json(metrics: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """metrics.json with NaN written as null (strict JSON)."""

    def clean(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        if isinstance(x, float | np.floating):
            return float(x) if np.isfinite(x) else None
        if isinstance(x, np.integer):
            return int(x)
        return x

    path = Path(path)
    path.write_text(json.dumps(clean(metrics), indent=1))
    return path

"""Tracking metrics through the official nuScenes devkit (``TrackingEval``), not a rewrite.

The runtime's tracks (ego frame) are written in the nuScenes tracking submission format: per
sample token a list of boxes with ``translation`` / ``rotation`` / ``velocity`` in the **global**
frame (converted with the keyframe's ego pose), ``size`` (w, l, h), ``tracking_id``,
``tracking_name`` and ``tracking_score``, plus the ``meta`` block. ``evaluate_tracking`` then runs
``nuscenes.eval.tracking.evaluate.TrackingEval`` with the ``tracking_nips_2019`` configuration.

Two adaptations, both confined to ``devkit_split`` (a context manager that undoes them):

- **Splits.** The devkit maps the names ``train`` / ``val`` to the *official* nuScenes scene
  lists and reads custom splits from ``<dataroot>/<version>/splits.json``. We evaluate an explicit
  scene list under a split name the devkit does not predefine (``EVAL_SET``) and point the
  devkit's custom-split file lookup (``nuscenes.utils.splits._get_custom_splits_file_path``, the
  hook the devkit keeps for this) at a temporary ``splits.json`` holding that list. The dataroot
  is never written to.
- **No LiDAR.** ``add_center_dist`` takes the ego pose of each sample's ``LIDAR_TOP`` record.
  A dataroot without LiDAR (the synthetic world) gets the same computation with the ego pose of
  ``CAM_FRONT`` (all sensors of a synthetic keyframe share one ego pose); datasets with LiDAR
  keep the devkit's function.

Classes: the configuration's classes restricted to those with ground truth in the evaluated
scenes (a class without GT would make AMOTA NaN); ``classes`` in the output says which.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uniad.conventions import CLASSES
from uniad.geometry import matrix_to_quat

#: The devkit tracking configuration used.
TRACKING_CONFIG = "tracking_nips_2019"
#: A split name that the devkit does not predefine (so it looks up our splits file).
EVAL_SET = "uniad_eval"
#: The detection classes the devkit tracks (its TRACKING_NAMES).
TRACKING_NAMES: tuple[str, ...] = (
    "bicycle",
    "bus",
    "car",
    "motorcycle",
    "pedestrian",
    "trailer",
    "truck",
)
SUBMISSION_META = {
    "use_camera": True,
    "use_lidar": False,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def submission_box(track: dict[str, Any], sample_token: str, ego2global: np.ndarray) -> dict | None:
    """One result track (ego frame, docs/ARCHITECTURE.md schema) -> a submission box (global frame).

    Returns None for classes the devkit does not track (barrier, traffic cone, construction
    vehicle). ``ego2global`` (4, 4) is the keyframe's ego pose.
    """
    label = track["label"]
    if not isinstance(label, str):
        label = CLASSES[int(label)]
    if label not in TRACKING_NAMES:
        return None
    e2g = np.asarray(ego2global, dtype=np.float64)
    center = e2g[:3, :3] @ np.asarray(track["center"], dtype=np.float64) + e2g[:3, 3]
    rotation = matrix_to_quat(e2g[:3, :3] @ _rot_z(float(track["yaw"])))
    vel = np.zeros(3)
    vel[:2] = np.asarray(track.get("velocity", [0.0, 0.0]), dtype=np.float64)[:2]
    vel_g = e2g[:3, :3] @ vel
    return {
        "sample_token": sample_token,
        "translation": [float(v) for v in center],
        "size": [float(v) for v in track["size"]],
        "rotation": [float(v) for v in rotation],
        "velocity": [float(vel_g[0]), float(vel_g[1])],
        "tracking_id": str(track["id"]),
        "tracking_name": label,
        "tracking_score": float(track["score"]),
    }


class TrackingSubmission:
    """Collects per-keyframe tracks into a nuScenes tracking submission (``results`` + ``meta``).

    Every keyframe of the evaluated scenes must be added (with an empty list when nothing is
    tracked): the devkit requires predictions for exactly the samples of the split.
    """

    def __init__(self, max_boxes_per_sample: int = 500) -> None:
        self.results: dict[str, list[dict[str, Any]]] = {}
        self.max_boxes = max_boxes_per_sample

    def add(
        self, sample_token: str, tracks: Sequence[dict[str, Any]], ego2global: np.ndarray
    ) -> None:
        """Add a keyframe's result tracks (ego frame) with its ego pose ``ego2global`` (4, 4)."""
        boxes = [b for t in tracks if (b := submission_box(t, sample_token, ego2global))]
        # the devkit rejects samples with more than max_boxes boxes: keep the best scored
        boxes.sort(key=lambda b: -b["tracking_score"])
        self.results[sample_token] = boxes[: self.max_boxes]

    def to_json(self) -> dict[str, Any]:
        return {"meta": dict(SUBMISSION_META), "results": self.results}

    def write(self, path: str | os.PathLike[str]) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json()))
        return path


def find_version(dataroot: str | os.PathLike[str]) -> str:
    """The single ``v1.0-*`` table folder of a dataroot; raises naming what was found otherwise."""
    found = sorted(p.name for p in Path(dataroot).glob("v1.0-*") if p.is_dir())
    if len(found) != 1:
        raise ValueError(
            f"expected exactly one v1.0-* table folder in {dataroot}, found {found or 'none'}; "
            "pass the nuScenes dataroot (the folder holding v1.0-*/, samples/, maps/)"
        )
    return found[0]


def _center_dist_with_camera_pose(nusc: Any, eval_boxes: Any) -> Any:
    """The devkit's ``add_center_dist`` with the ``CAM_FRONT`` ego pose where there is no LiDAR."""
    for sample_token in eval_boxes.sample_tokens:
        data = nusc.get("sample", sample_token)["data"]
        channel = "LIDAR_TOP" if "LIDAR_TOP" in data else "CAM_FRONT"
        sd = nusc.get("sample_data", data[channel])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        for box in eval_boxes[sample_token]:
            box.ego_translation = tuple(
                float(box.translation[i] - pose["translation"][i]) for i in range(3)
            )
    return eval_boxes


@contextlib.contextmanager
def devkit_split(scene_names: Sequence[str]) -> Iterator[str]:
    """Within the block, the devkit's split ``EVAL_SET`` is exactly ``scene_names``.

    Yields the split name to pass as ``eval_set``. Also swaps in the camera-pose centre distance
    for dataroots without LiDAR (see the module docstring). Everything is restored on exit.
    """
    import nuscenes.eval.tracking.evaluate as devkit_eval
    import nuscenes.utils.splits as devkit_splits

    with tempfile.TemporaryDirectory(prefix="uniad_splits_") as tmp:
        path = Path(tmp) / "splits.json"
        path.write_text(json.dumps({EVAL_SET: list(scene_names)}))
        saved_path_fn = devkit_splits._get_custom_splits_file_path
        saved_dist_fn = devkit_eval.add_center_dist
        devkit_splits._get_custom_splits_file_path = lambda nusc: str(path)
        devkit_eval.add_center_dist = _center_dist_with_camera_pose
        try:
            yield EVAL_SET
        finally:
            devkit_splits._get_custom_splits_file_path = saved_path_fn
            devkit_eval.add_center_dist = saved_dist_fn


def evaluate_tracking(
    dataroot: str | os.PathLike[str],
    result_path: str | os.PathLike[str],
    scene_names: Sequence[str],
    out_dir: str | os.PathLike[str],
    version: str | None = None,
    verbose: bool = False,
) -> dict[str, Any]:
    """Run the devkit's ``TrackingEval`` on a submission file for ``scene_names``.

    Returns ``{"amota", "amotp", "recall", "ids", "motar", "mota", "motp", "classes",
    "per_class": {CLASS: {"amota", "amotp", "recall", "ids"}}}`` (NaN where the devkit gives NaN;
    ``classes`` empty and everything NaN when the scenes have no trackable GT; the devkit's
    worst values and ``no_predictions: True`` when the submission has no box at all).
    """
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    version = version or find_version(dataroot)
    cfg = config_factory(TRACKING_CONFIG)
    submitted = json.loads(Path(result_path).read_text()).get("results", {})
    if not any(submitted.values()):
        # the devkit cannot run without a single box; every metric takes the value the devkit
        # gives an undefined metric of a class with GT (its ``metric_worst``), IDS is 0
        worst = cfg.metric_worst
        keys = ("amota", "amotp", "recall", "motar", "mota", "motp")
        return {
            **{k: float(worst[k]) for k in keys},
            "ids": 0.0,
            "classes": [],
            "per_class": {},
            "no_predictions": True,
        }
    with contextlib.ExitStack() as stack:
        eval_set = stack.enter_context(devkit_split(scene_names))
        if not verbose:  # the devkit prints its progress with print()
            devnull = stack.enter_context(open(os.devnull, "w"))  # noqa: SIM115
            stack.enter_context(contextlib.redirect_stdout(devnull))
        ev = TrackingEval(
            config=cfg,
            result_path=str(result_path),
            eval_set=eval_set,
            output_dir=str(out_dir),
            nusc_version=version,
            nusc_dataroot=str(dataroot),
            verbose=verbose,
        )
        present = sorted(
            {
                box.tracking_name
                for scene in ev.tracks_gt.values()
                for boxes in scene.values()
                for box in boxes
            }
        )
        nan = float("nan")
        if not present:
            empty = {k: nan for k in ("amota", "amotp", "recall", "ids", "motar", "mota", "motp")}
            return {**empty, "classes": [], "per_class": {}}
        ev.cfg.class_names = present
        metrics, _ = ev.evaluate()
    s = metrics.serialize()
    per_class = {
        c: {k: float(s["label_metrics"][k][c]) for k in ("amota", "amotp", "recall", "ids")}
        for c in present
    }
    out: dict[str, Any] = {
        k: float(s[k]) for k in ("amota", "amotp", "recall", "ids", "motar", "mota", "motp")
    }
    out["classes"] = present
    out["per_class"] = per_class
    return out

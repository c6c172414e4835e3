"""``uniad trace``: a scene of a dataroot through the served runtime, stage by stage, as an npz.

For a model with the official conventions (``uniad convert``) the frames are built as the
official pipeline builds them from a nuScenes-format dataroot (``uniad.official``): the
reference pose and the LiDAR extrinsic of the keyframe's LIDAR_TOP record (else the CAM_FRONT
pose and the model's extrinsic), each camera's own ego pose folded into its extrinsic, the
command from the route (``get_sdc_planning_label``). Each keyframe k of the run is written
under ``f{k}/`` with the official model's key names, shapes and frame (the LiDAR frame, BEV row
= y * W + x), so that a run of the official code on the same weights and frames can be held
against it key by key:

- ``in/lidar2img`` (6, 4, 4) float64, ``in/can_bus_model`` (18,) float64, ``in/command`` ()
  int64, ``in/timestamp`` () float64 s, ``in/sample_token``;
- ``img_feat_l{k}`` (6, D, h, w) and ``img_feat_l{k}_mean`` / ``_std`` (6, D), float32 (per
  camera and channel over the map; the standard deviation unbiased; full tensors stay float32,
  so a reference that stores float16 differs from the trace by its own rounding only);
- ``bev_embed`` (H * W, D) and ``bev_embed_mean`` / ``_std`` (D,), float32;
- ``track/scores_all`` (Nd + 1 + active,) float32: the max-sigmoid score of every query the
  decoder saw (detections, the ego query, the active tracks fed in); ``track/kept_boxes_3d``
  (N, 9) (x, y, z, w, l, h, yaw, vx, vy) LiDAR frame, ``kept_scores_3d``, ``kept_labels_3d``,
  ``kept_track_scores``, ``kept_track_ids`` (the ids the service reports) of the tracks the
  official tracker reports, highest score first; ``track/sdc_boxes_3d`` (1, 9),
  ``sdc_scores_3d`` (1,).

- the heads (``uniad.runtime.official_heads.OfficialHeads.trace``): ``seg/drivable`` (H, W)
  bool, ``seg/lane`` (3, H, W) and ``seg/lane_score`` in the official class order, the thing
  results (``seg/thing_bbox``, ``thing_labels``, ``thing_masks``, ``thing_mask_area``,
  ``score_list_sum``, ``panoptic``); ``motion/traj`` (n + 1, K, T, 5) (offsets from the box
  centre, sigmas, rho) and ``motion/traj_scores`` (n + 1, K) log-probabilities, rows the kept
  tracks in kept order then the ego; ``occ/seg_out`` (1, T_o, 1, H, W), ``occ/ins_occ_logits``
  (Q, T_o, H, W) of the vehicle tracks, ``occ/ins_kept_index``, ``occ/ins_occ_sigmoid_max``;
  ``plan/sdc_traj_raw`` and ``plan/sdc_traj`` (1, T_p, 2) (before and after the collision
  optimizer), ``plan/optimizer_ran``.

Everything is in the model's LiDAR frame; the service reports the same results in the ego
frame (``uniad.runtime.official_frame``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from uniad.conventions import CAMERAS, COMMANDS
from uniad.dataset import NuScenesDataset
from uniad.frame import Frame, pose_json
from uniad.geometry import invert, matrix_to_quat, transform
from uniad.official import planning_command


def lidar_reference(ds: NuScenesDataset, token: str) -> np.ndarray | None:
    """(4, 4) LiDAR -> ego of a keyframe's LIDAR_TOP record, or None without one."""
    data = ds._sd.get(token, {})  # noqa: SLF001 - the reader's keyframe index
    sd = data.get("LIDAR_TOP")
    if sd is None:
        return None
    cs = ds._get("calibrated_sensor", sd["calibrated_sensor_token"])  # noqa: SLF001
    return transform(cs["translation"], cs["rotation"])


def official_frames(
    ds: NuScenesDataset,
    scene: str,
    start: int,
    frames: int,
    lidar2ego_default: np.ndarray,
) -> list[tuple[str, Frame, dict[str, Any], np.ndarray]]:
    """``[(sample token, frame, calibration, lidar2ego)]`` of ``frames`` keyframes of ``scene``
    from keyframe ``start``, built as the official pipeline builds its inputs."""
    tokens = ds.scene_samples(scene)
    if not 0 <= start < len(tokens):
        raise ValueError(f"--start {start}: scene {scene} has keyframes 0..{len(tokens) - 1}")
    chosen = tokens[start : start + frames]
    l2e = [lidar_reference(ds, t) for t in tokens]
    l2e = [m if m is not None else lidar2ego_default for m in l2e]
    lidar2global = [ds.ego_pose(t) @ l2e[i] for i, t in enumerate(tokens)]
    out = []
    for j, tok in enumerate(chosen):
        i = start + j
        s = ds.load(tok, with_rasters=False)
        e2g_ref = np.asarray(s.ego2global, np.float64)
        calib = {}
        for c, cam in enumerate(CAMERAS):
            e2g_cam = ds._pose_of(ds.keyframe_data(tok, cam))  # noqa: SLF001
            # lidar2img = K inv(cam2ego) inv(e2g_cam) e2g_ref lidar2ego: fold the camera's
            # own pose into its extrinsic, since a frame carries one pose
            cam2ego = invert(e2g_ref) @ e2g_cam @ np.asarray(s.sensor2ego[c], np.float64)
            calib[cam] = {
                "intrinsic": np.asarray(s.intrinsics[c], np.float64).tolist(),
                **pose_json(cam2ego),
            }
        cmd = planning_command(lidar2global[i], lidar2global[i + 1 : i + 7])
        frame = Frame(
            images={cam: np.ascontiguousarray(s.images[c]) for c, cam in enumerate(CAMERAS)},
            timestamp_us=int(s.timestamp_us),
            command=COMMANDS[cmd],
            ego_translation=e2g_ref[:3, 3].copy(),
            ego_rotation=ds.ego_rotation(tok),  # as stored: the official can_bus carries it
            scene=scene,
            calibration=calib,
        )
        out.append((tok, frame, calib, l2e[i]))
    return out


def _feature_stats(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(6, D, h, w) -> per camera and channel mean and unbiased std, float32."""
    x = f.astype(np.float64).reshape(f.shape[0], f.shape[1], -1)
    return x.mean(-1).astype(np.float32), x.std(-1, ddof=1).astype(np.float32)


def trace(
    models_dir: str | Path,
    data: str | Path,
    scene: str,
    frames: int,
    out: str | Path,
    start: int = 0,
    precision: str = "fp32",
    provider: str | None = "cpu",
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the frames and write the npz; returns ``{"frames", "keys", "path"}``."""
    from uniad.runtime.orchestrator import Runtime

    rt = Runtime(models_dir, threads=threads, provider=provider, precision=precision)
    if not rt.official:
        raise ValueError(
            f"{models_dir} holds a model with the project's own conventions; uniad trace writes "
            "the official model's keys: convert an official checkpoint with uniad convert"
        )
    ds = NuScenesDataset(data)
    if scene not in ds.scene_names():
        raise ValueError(f"--scene {scene!r} is not in {data}; its scenes: {ds.scene_names()[:8]}")
    built = official_frames(ds, scene, start, frames, rt.lidar2ego)
    arrays: dict[str, np.ndarray] = {
        "meta/scene_name": np.array(scene),
        "meta/image_hw": np.array(rt.resize_hw, np.int64),
        "meta/model": np.array(rt.model_name),
    }
    state = None
    for k, (tok, frame, calib, l2e) in enumerate(tqdm(built, desc="trace", disable=not progress)):
        if state is None:
            state = rt.new_state(calib)
        # the keyframe's own LIDAR_TOP calibration, as the stream's
        state.lidar_extrinsic[:3] = l2e[:3, 3]
        state.lidar_extrinsic[3:] = matrix_to_quat(l2e[:3, :3])
        tr: dict[str, Any] = {}
        state, result = rt.step(state, frame, trace=tr)
        p = f"f{k}/"
        prep = tr["prepare"]["outputs"]
        arrays[p + "in/sample_token"] = np.array(tok)
        arrays[p + "in/lidar2img"] = prep["lidar2img"].astype(np.float64)
        arrays[p + "in/can_bus_model"] = prep["can_bus"].astype(np.float64)
        arrays[p + "in/command"] = np.array(prep["command"], np.int64)
        arrays[p + "in/timestamp"] = np.array(frame.timestamp_us / 1e6)
        bev_out = tr["bev_encoder"]["outputs"]
        lvl = 0
        while f"img_feat_l{lvl}" in bev_out:
            f = bev_out[f"img_feat_l{lvl}"][0]
            arrays[p + f"img_feat_l{lvl}"] = f.astype(np.float32)
            m, s = _feature_stats(f)
            arrays[p + f"img_feat_l{lvl}_mean"], arrays[p + f"img_feat_l{lvl}_std"] = m, s
            lvl += 1
        bev = bev_out["bev"][0]
        arrays[p + "bev_embed"] = bev.astype(np.float32)
        arrays[p + "bev_embed_mean"] = bev.astype(np.float64).mean(0).astype(np.float32)
        arrays[p + "bev_embed_std"] = bev.astype(np.float64).std(0, ddof=1).astype(np.float32)
        for key, v in tr.get("tracker", {}).get("outputs", {}).items():  # official lifecycle
            if key != "kept_slots":
                arrays[p + "track/" + key] = np.asarray(v)
        for key, v in tr["official_heads"]["outputs"].items():  # seg/, motion/, occ/, plan/
            arrays[p + key] = np.asarray(v)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    return {"frames": len(built), "keys": len(arrays), "path": str(out)}

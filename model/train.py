"""The trainer: the paper's two stages on temporal clips, resumable exactly.

Stage 1 trains tracking + mapping (image encoder, BEV encoder, TrackFormer, MapFormer);
stage 2 trains all five tasks end to end with the image encoder and the BEV encoder frozen,
as the paper does. Clips of ``queue_len`` consecutive keyframes (3, the official queue length)
carry track ids from frame to frame inside ``uniad.model.clip.ClipLoop``, which returns the losses of
``uniad.model.criterion``.

Everything needed to continue exactly is in the checkpoint: model, optimizer, scheduler, the
torch / numpy / python RNG states and the data position (stage, epoch, index in the epoch's
clip order). Checkpoints are written every ``ckpt_minutes`` and on SIGINT / SIGTERM.
Outputs in ``--out``: ``latest.pt`` (resume point), ``final.pt`` (end of training),
``log.jsonl`` (one line per step), ``loss_curves.png``, ``train_info.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uniad.model.config import UniADConfig, get_config

#: Parameter-name prefixes that get the backbone learning rate (x backbone_lr_mult).
BACKBONE_PREFIXES = ("img_backbone.", "image_encoder.backbone.", "backbone.")


@dataclass
class TrainSettings:
    config: str = "nano"
    data: str = ""
    out: str = ""
    stage: str = "both"  # "1", "2" or "both"
    steps1: int = 2000  # optimisation steps of stage 1 (one clip per step)
    steps2: int = 2000  # optimisation steps of stage 2
    lr: float = 2e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 1e-2
    grad_clip: float = 35.0
    warmup_steps: int = 100
    queue_len: int = 3
    seed: int = 0
    threads: int = 2
    minutes: float = 0.0  # wall-clock cap for this invocation (0 = none); checkpoints and stops
    ckpt_minutes: float = 5.0
    log_every: int = 1
    stop_after: int = 0  # stop (with a resumable checkpoint) after this many steps of this run
    init: str = ""  # warm start: a checkpoint whose same-name, same-shape tensors are loaded
    plan_only: bool = False  # the planning-only ablation: stage 2 trains a BEV-only planner
    birth_score: float = 0.0  # a matched detection becomes a training track at this score (0: all)
    active_dist: float = 0.0  # a training track ends this far (m) off its instance (0: never)
    background_dist: float = 0.0  # ... and is background in the loss this far off (0: never)
    false_births: float = 0.0  # unmatched detections at this score become false tracks (0: never)
    stream: bool = False  # back-to-back clips of a scene, the track slots carried between them
    freeze_track: bool = False  # stage 2 leaves TrackFormer, memory bank, QIM and MapFormer as is


class _Stop(Exception):
    pass


def _settings_from_args(args: argparse.Namespace) -> TrainSettings:
    s = TrainSettings()
    for k in asdict(s):
        v = getattr(args, k, None)
        if v is not None:
            setattr(s, k, type(getattr(s, k))(v))
    if not s.data or not s.out:
        raise SystemExit("uniad train: --data DIR and --out DIR are required")
    if s.stage not in ("1", "2", "both"):
        raise SystemExit(f"uniad train: --stage must be 1, 2 or both, got {s.stage!r}")
    return s


def _stages(s: TrainSettings) -> list[tuple[int, int]]:
    """[(stage, steps)] in the order they run."""
    plan = {"1": [(1, s.steps1)], "2": [(2, s.steps2)], "both": [(1, s.steps1), (2, s.steps2)]}
    return [(st, n) for st, n in plan[s.stage] if n > 0]


def _param_groups(model: torch.nn.Module, s: TrainSettings) -> list[dict[str, Any]]:
    backbone, rest = [], []
    for name, p in model.named_parameters():
        (backbone if name.startswith(BACKBONE_PREFIXES) else rest).append(p)
    return [
        {"params": backbone, "lr": s.lr * s.backbone_lr_mult, "name": "backbone"},
        {"params": rest, "lr": s.lr, "name": "rest"},
    ]


def _lr_lambda(total: int, warmup: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        t = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, t))) * 0.95 + 0.05

    return f


def _rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])


def collect_agent_trajectories(
    dataset: Any, scene_names: list[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Fully valid 12-step future trajectories of moving-class agents in their own frame.

    Returns (trajectories (N, T, 2) with x along the agent's heading, labels (N,)), the input
    of the k-means motion anchors.
    """
    from uniad.conventions import STATIC_CLASSES, class_index

    static = {class_index(c) for c in STATIC_CLASSES}
    trajs, labels = [], []
    for name in scene_names:
        for token in dataset.scene_samples(name):
            s = dataset.load_annotations(token) if hasattr(dataset, "load_annotations") else None
            if s is None:
                s = dataset.load(token, image_size_wh=(32, 18))
            for box, lab, fut, val in zip(
                s.gt_boxes, s.gt_labels, s.gt_future_traj, s.gt_future_valid, strict=True
            ):
                if int(lab) in static or not bool(np.all(val)):
                    continue
                c, sn = math.cos(-float(box[6])), math.sin(-float(box[6]))
                d = fut - box[None, :2]
                local = np.stack([c * d[:, 0] - sn * d[:, 1], sn * d[:, 0] + c * d[:, 1]], -1)
                trajs.append(local)
                labels.append(int(lab))
    if not trajs:
        raise ValueError("no fully valid agent future trajectories in the training split")
    return np.asarray(trajs, np.float32), np.asarray(labels, np.int64)


def _plot_curves(log_path: Path, png_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
    if not rows:
        return
    # one curve per task: the sum of its loss terms (track_*, map_*, motion_*, occ_*, plan_*)
    skip = {"stage", "step", "epoch", "lr", "grad_norm", "step_s", "time_s", "loss"}
    for r in rows:
        groups: dict[str, float] = {}
        for k, v in r.items():
            if k not in skip and isinstance(v, (int, float)):
                g = k.split("_", 1)[0]
                groups[g] = groups.get(g, 0.0) + float(v)
        r.update({f"task:{g}": v for g, v in groups.items()})
    keys = ["loss"] + sorted({k for r in rows for k in r if k.startswith("task:")})
    stages = sorted({int(r["stage"]) for r in rows})  # a panel per stage the log has
    fig, axes = plt.subplots(1, len(stages), figsize=(6.5 * len(stages), 4.5), squeeze=False)
    for ax, stage in zip(axes[0], stages, strict=True):
        rs = [r for r in rows if r["stage"] == stage]
        ax.set_title(f"stage {stage}")
        ax.set_xlabel("step")
        ax.set_yscale("log")
        for k in keys:
            pts = [(r["step"], r[k]) for r in rs if k in r and r[k] > 0]
            if len(pts) < 2:
                continue
            x, y = np.array(pts).T
            w = max(1, len(y) // 50)  # moving average so trends are visible
            ys = np.convolve(y, np.ones(w) / w, mode="valid")
            ax.plot(x[w - 1 :], ys, label=k.replace("task:", ""), lw=1.8 if k == "loss" else 1.0)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


def _warm_start(model: torch.nn.Module, path: Path) -> dict[str, list[str]]:
    """Load the tensors of checkpoint ``path`` whose name and shape match ``model``.

    A tensor that differs only in its first dimension (a query embedding of a config with more
    or fewer queries) gets the rows both have; the rest of it keeps its initialisation. Prints
    what was loaded, resized and left at its initialisation; returns ``{"loaded": [...],
    "resized": [...], "skipped": [...]}``.
    """
    if not path.exists():
        raise SystemExit(f"uniad train: --init {path} does not exist (give a checkpoint .pt)")
    blob = torch.load(path, map_location="cpu", weights_only=False)
    state = blob.get("model", blob) if isinstance(blob, dict) else blob
    own = model.state_dict()
    loaded = [k for k, v in state.items() if k in own and own[k].shape == v.shape]
    resized = [
        k
        for k, v in state.items()
        if k in own
        and k not in loaded
        and v.dim() == own[k].dim() >= 1
        and v.shape[1:] == own[k].shape[1:]
    ]
    merged = {k: state[k] for k in loaded}
    for k in resized:
        t = own[k].clone()
        n = min(t.shape[0], state[k].shape[0])
        t[:n] = state[k][:n]
        merged[k] = t
    skipped = sorted(set(own) - set(loaded) - set(resized))
    model.load_state_dict(merged, strict=False)
    rs = ", ".join(f"{k} {tuple(state[k].shape)} -> {tuple(own[k].shape)}" for k in resized)
    print(
        f"--init {path}: loaded {len(loaded)}/{len(own)} tensors"
        + (f"; the common rows of {len(resized)}: {rs}" if resized else "")
        + f"; kept the initialisation of {len(skipped)}: "
        f"{', '.join(skipped[:12])}{' ...' if len(skipped) > 12 else ''}"
    )
    return {"loaded": loaded, "resized": resized, "skipped": skipped}


def run_training(args: argparse.Namespace) -> int:
    """Entry point of ``uniad train`` (flags: see model/cli.py)."""
    from tqdm import tqdm

    from uniad.dataset import NuScenesDataset
    from uniad.model.checkpoint import load_checkpoint, save_checkpoint
    from uniad.model.clip import ClipLoop, StreamCarry, TrainLifecycle
    from uniad.model.dataset import ClipDataset, clip_indices, stream_indices
    from uniad.model.uniad import build_uniad

    s = _settings_from_args(args)
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, s.threads))
    latest = out / "latest.pt"
    resume = bool(getattr(args, "resume", False)) and latest.exists()
    if getattr(args, "resume", False) and not latest.exists():
        print(f"--resume: no {latest} yet, starting from scratch")
    ckpt = torch.load(latest, map_location="cpu", weights_only=False) if resume else None
    if ckpt is not None:  # the variant is part of the model: the checkpoint's wins
        s.plan_only = bool(ckpt.get("train_settings", {}).get("plan_only", False))
    cfg: UniADConfig = get_config(s.config)
    cfg.planner.plan_only = s.plan_only

    random.seed(s.seed)
    np.random.seed(s.seed)
    torch.manual_seed(s.seed)

    base = NuScenesDataset(s.data, split="train")
    cache = Path(getattr(args, "cache_dir", None) or out / "frame_cache")
    clips = ClipDataset(base, cfg, split="train", clip_len=s.queue_len, cache_dir=cache)
    clips.precache(show_progress=True)
    model = build_uniad(cfg)

    stages = _stages(s)
    progress = {"stage_idx": 0, "step": 0, "epoch": 0, "pos": 0, "elapsed_s": 0.0}
    if ckpt is not None:
        saved = ckpt.get("train_settings", {})
        explicit = {k for k in ("steps1", "steps2") if getattr(args, k, None) is not None}
        for k in explicit:  # a longer (or shorter) schedule may be asked for on resume
            if k in saved and saved[k] != getattr(s, k):
                print(f"--resume: {k} {saved[k]} -> {getattr(s, k)} (schedule re-planned)")
        for k in (
            "steps1",
            "steps2",
            "stage",
            "seed",
            "queue_len",
            "birth_score",
            "active_dist",
            "background_dist",
            "false_births",
            "stream",
            "freeze_track",
        ):
            if k in explicit:
                continue
            if k in saved and saved[k] != getattr(s, k):
                print(
                    f"--resume: keeping the checkpoint's {k}={saved[k]!r} (flag said {getattr(s, k)!r})"
                )
                setattr(s, k, saved[k])
        stages = _stages(s)
        model.load_state_dict(ckpt["model"])
        progress = ckpt["progress"]
    else:
        warm = _warm_start(model, Path(s.init)) if s.init else {"loaded": []}
        if "motion_head.kmeans_anchors" in warm["loaded"]:
            # the init's motion head was trained with these anchors; a new k-means (another
            # seed, another cluster order) would hand it other modes (stage 1 does not retrain it)
            print(f"--init {s.init}: keeping its motion anchors")
        else:
            traj, labels = collect_agent_trajectories(base, base.scene_names())
            model.set_motion_anchors(traj, labels, seed=s.seed)
    loop = ClipLoop(
        model,
        lifecycle=TrainLifecycle(
            birth_score=s.birth_score,
            active_dist=s.active_dist,
            background_dist=s.background_dist,
            false_births=s.false_births,
        ),
    )

    info = {
        "config": cfg.name,
        "data": str(Path(s.data).resolve()),
        "train_scenes": len(base.scene_names()),
        "train_clips": len(clips),
        "settings": asdict(s),
        "torch": torch.__version__,
        "threads": s.threads,
        "machine": os.uname().machine,
        "cpu_count": os.cpu_count(),
    }
    (out / "train_info.json").write_text(json.dumps(info, indent=2))
    log_f = (out / "log.jsonl").open("a")

    stop = {"flag": False}

    def _on_signal(signum, frame):  # noqa: ARG001 - signal handler signature
        stop["flag"] = True

    old_int = signal.signal(signal.SIGINT, _on_signal)
    old_term = signal.signal(signal.SIGTERM, _on_signal)
    t_start = time.time()
    elapsed0 = float(progress.get("elapsed_s", 0.0))
    last_ckpt = time.time()
    steps_done = [0]
    # streaming training: what the last clip hands to the next one of its scene (None: none)
    carry: list[StreamCarry | None] = [None]
    if ckpt is not None and ckpt.get("stream_carry") is not None:
        carry[0] = StreamCarry.from_state_dict(ckpt["stream_carry"], torch.device("cpu"))

    def _order(epoch: int) -> tuple[list[int], list[bool]]:
        if s.stream:
            return stream_indices(clips.clip_starts, s.queue_len, epoch, s.seed)
        idx = clip_indices(len(clips), epoch, s.seed)
        return idx, [False] * len(idx)

    def _save(path: Path, optimizer, scheduler) -> None:
        progress["elapsed_s"] = elapsed0 + time.time() - t_start
        save_checkpoint(
            path,
            model,
            cfg,
            extra={
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "rng": _rng_state(),
                "progress": dict(progress),
                "train_settings": asdict(s),
                "train_info": info,
                "stream_carry": None if carry[0] is None else carry[0].state_dict(),
            },
        )

    try:
        while progress["stage_idx"] < len(stages):
            stage, total = stages[progress["stage_idx"]]
            model.freeze_for_stage(stage, freeze_track=s.freeze_track)
            model.train()
            optimizer = torch.optim.AdamW(
                [g for g in _param_groups(model, s) if g["params"]], weight_decay=s.weight_decay
            )
            scheduler = torch.optim.lr_scheduler.LambdaLR(
                optimizer, _lr_lambda(total, s.warmup_steps)
            )
            if ckpt is not None and ckpt["progress"]["stage_idx"] == progress["stage_idx"]:
                optimizer.load_state_dict(ckpt["optimizer"])
                scheduler.load_state_dict(ckpt["scheduler"])
                _set_rng_state(ckpt["rng"])
            ckpt = None
            order, continues = _order(progress["epoch"])
            bar = tqdm(total=total, initial=progress["step"], desc=f"stage {stage}", unit="step")
            while progress["step"] < total:
                if progress["pos"] >= len(order):
                    progress["epoch"] += 1
                    progress["pos"] = 0
                    order, continues = _order(progress["epoch"])
                clip = clips[order[progress["pos"]]]
                t0 = time.time()
                if s.stream:
                    prev = carry[0] if continues[progress["pos"]] else None
                    losses, carry[0] = loop.forward_stream(clip, stage, prev)
                else:
                    losses = loop.forward_train(clip, stage=stage)
                loss = losses["loss"]
                optimizer.zero_grad(set_to_none=True)
                if torch.isfinite(loss):
                    loss.backward()
                    trainable = [p for p in model.parameters() if p.requires_grad]
                    gnorm = float(torch.nn.utils.clip_grad_norm_(trainable, s.grad_clip))
                    optimizer.step()
                else:
                    gnorm = float("nan")
                scheduler.step()
                progress["pos"] += 1
                progress["step"] += 1
                row = {
                    "stage": stage,
                    "step": progress["step"],
                    "epoch": progress["epoch"],
                    "lr": optimizer.param_groups[-1]["lr"],
                    "grad_norm": gnorm,
                    "step_s": round(time.time() - t0, 3),
                    "time_s": round(elapsed0 + time.time() - t_start, 1),
                }
                row.update({k: float(v.detach()) for k, v in losses.items()})
                if progress["step"] % s.log_every == 0:
                    log_f.write(json.dumps(row) + "\n")
                    log_f.flush()
                bar.set_postfix(loss=f"{row['loss']:.3f}", refresh=False)
                bar.update(1)
                now = time.time()
                if now - last_ckpt > s.ckpt_minutes * 60:
                    _save(latest, optimizer, scheduler)
                    _plot_curves(out / "log.jsonl", out / "loss_curves.png")
                    last_ckpt = now
                steps_this_run = steps_done[0] = steps_done[0] + 1
                if (
                    stop["flag"]
                    or (s.minutes and now - t_start > s.minutes * 60)
                    or (s.stop_after and steps_this_run >= s.stop_after)
                ):
                    raise _Stop
            bar.close()
            progress["stage_idx"] += 1
            progress["step"] = progress["epoch"] = progress["pos"] = 0
            carry[0] = None
            _save(out / f"stage{stage}.pt", optimizer, scheduler)
            _save(latest, optimizer, scheduler)
    except _Stop:
        _save(latest, optimizer, scheduler)
        _plot_curves(out / "log.jsonl", out / "loss_curves.png")
        print(f"stopped; resume with --resume (checkpoint {latest})")
        return 0
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        log_f.close()

    final = out / "final.pt"
    _save(final, optimizer, scheduler)
    _plot_curves(out / "log.jsonl", out / "loss_curves.png")
    # sanity: the final checkpoint loads
    load_checkpoint(final)
    print(f"training done: {final}")
    return 0

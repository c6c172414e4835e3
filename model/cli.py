"""``uniad info`` and ``uniad train``; torch and the model are imported inside the commands."""

from __future__ import annotations

import argparse
import json
import sys


def _info(args: argparse.Namespace) -> int:
    from uniad.model.config import CONFIGS
    from uniad.model.flops import model_info

    if args.config not in CONFIGS:
        print(
            f"uniad info: error: unknown config {args.config!r}; expected one of {', '.join(CONFIGS)}",
            file=sys.stderr,
        )
        return 2
    info = model_info(args.config)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"config {info['config']}: {info['total_params'] / 1e6:.2f} M parameters")
    print(f"{'module':<12} {'params (M)':>11} {'GFLOPs':>10}")
    for name, m in info["modules"].items():
        print(f"{name:<12} {m['params'] / 1e6:>11.3f} {m['gflops']:>10.2f}")
    print("GFLOPs: one frame, matrix products and convolutions only (model/flops.py)")
    return 0


def _train(args: argparse.Namespace) -> int:
    from uniad.model.train import run_training

    if args.steps is not None:  # --steps N sets both stages unless given separately
        args.steps1 = args.steps if args.steps1 is None else args.steps1
        args.steps2 = args.steps if args.steps2 is None else args.steps2
    return run_training(args)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``info`` and ``train`` to the ``uniad`` command line."""
    p = subparsers.add_parser(
        "info",
        help="parameters and FLOPs per module of a config",
        description="Parameters and GFLOPs (one frame) per module; the model is built on the "
        "meta device, so even the base config needs no memory for its weights.",
    )
    p.add_argument("--config", required=True, help="nano, tiny or base")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_info)

    t = subparsers.add_parser(
        "train",
        help="train a config on a nuScenes-format dataroot (stage 1, stage 2 or both)",
        description="The paper's two stages on temporal clips; resumable exactly with --resume.",
    )
    t.add_argument("--config", required=True, help="nano, tiny or base")
    t.add_argument(
        "--data", required=True, help="nuScenes-format dataroot (e.g. uniad world generate)"
    )
    t.add_argument("--out", required=True, help="output folder (checkpoints, log.jsonl, curves)")
    t.add_argument("--resume", action="store_true", help="continue from OUT/latest.pt")
    t.add_argument("--stage", choices=("1", "2", "both"), default=None, help="default: both")
    t.add_argument("--minutes", type=float, default=None, help="wall-clock cap of this run")
    t.add_argument("--steps", type=int, default=None, help="optimisation steps of each stage")
    t.add_argument("--steps1", type=int, default=None, help="steps of stage 1 (overrides --steps)")
    t.add_argument("--steps2", type=int, default=None, help="steps of stage 2 (overrides --steps)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--lr", type=float, default=None)
    t.add_argument("--queue-len", dest="queue_len", type=int, default=None, help="clip length")
    t.add_argument("--ckpt-minutes", dest="ckpt_minutes", type=float, default=None)
    t.add_argument("--log-every", dest="log_every", type=int, default=None)
    t.add_argument("--warmup-steps", dest="warmup_steps", type=int, default=None)
    t.add_argument("--backbone-lr-mult", dest="backbone_lr_mult", type=float, default=None)
    t.add_argument("--weight-decay", dest="weight_decay", type=float, default=None)
    t.add_argument("--grad-clip", dest="grad_clip", type=float, default=None)
    t.add_argument(
        "--stop-after",
        dest="stop_after",
        type=int,
        default=None,
        help="stop with a resumable checkpoint after this many steps of this run",
    )
    t.add_argument(
        "--birth-score",
        dest="birth_score",
        type=float,
        default=None,
        help="a matched detection becomes a training track only at this score, as the runtime "
        "births at TRACK_NEW_SCORE (default 0: every matched detection, as MOTR / UniAD)",
    )
    t.add_argument(
        "--active-dist",
        dest="active_dist",
        type=float,
        default=None,
        help="a training track ends once its predicted centre is this many metres off its "
        "instance (default 0: never; MOTR ends it at IoU <= 0.5)",
    )
    t.add_argument(
        "--background-dist",
        dest="background_dist",
        type=float,
        default=None,
        help="a training track whose predicted centre is this many metres or more off its "
        "instance is background in the classification loss (its score is taught to fall) and "
        "ends; its instance is matched anew (default 0: a track is its instance's positive "
        "wherever its box is, as MOTR / UniAD)",
    )
    t.add_argument(
        "--false-births",
        dest="false_births",
        type=float,
        default=None,
        help="every unmatched detection scoring at least this becomes a false training track "
        "(no instance), taught as background while it scores TRACK_OUTPUT_SCORE or more, as the "
        "runtime births and reports (default 0: only MOTR's fp_ratio false tracks)",
    )
    t.add_argument(
        "--stream",
        action="store_true",
        default=None,
        help="streaming training: each scene as back-to-back clips of --queue-len keyframes, the "
        "track slots and the BEV history carried from clip to clip (detached), so training tracks "
        "grow as old as the runtime's (default: independent clips, every one starting empty)",
    )
    t.add_argument(
        "--freeze-track",
        dest="freeze_track",
        action="store_true",
        default=None,
        help="stage 2 also freezes TrackFormer, the memory bank, QIM and MapFormer, training "
        "motion, occupancy and planning on stage 1's tracks as they are (default: as the paper, "
        "only the image and BEV encoders are frozen)",
    )
    t.add_argument("--cache-dir", dest="cache_dir", default=None, help="decoded-frame cache")
    t.add_argument(
        "--init",
        default=None,
        help="warm start from this checkpoint (tensors with the same name and shape; "
        "ignored with --resume)",
    )
    t.add_argument(
        "--plan-only",
        dest="plan_only",
        action="store_true",
        default=None,
        help="the paper's planning-only ablation: stage 2 trains a planner that sees only the "
        "BEV and the command (use with --stage 2 --init STAGE1_CKPT)",
    )
    t.set_defaults(func=_train)

"""Warm-start checkpoint for a config whose FPN takes one more, finer backbone map (run 11).

    .venv/bin/python scripts/widen_neck.py --checkpoint runs/nano10/final.pt --config nano \\
        --out runs/init_nano11.pt

The nano FPN went from C4 alone to C3 + C4 into one stride-8 level (``docs/TRAINING.md``,
run 11). Its lateral convolutions are indexed finest first, so the old C4 one (``lateral_convs.0``)
becomes ``lateral_convs.1``, and the new C3 one starts at zero: at step 0 the stride-8 output is
the 3x3 output conv on the nearest-upsampled C4 lateral, close to the old model, and training
learns how much C3 to add. Every other tensor is copied unchanged; the result is a
``{"model": state_dict}`` that ``uniad train --init`` loads (it checks names and shapes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NECK = "image_encoder.neck."


def widen(state: dict, own: dict) -> dict:
    """``state`` (a one-input neck) remapped onto ``own`` (the model's state dict, two inputs)."""
    import torch

    out = dict(state)
    for t in ("weight", "bias"):
        out[f"{NECK}lateral_convs.1.conv.{t}"] = out.pop(f"{NECK}lateral_convs.0.conv.{t}")
        out[f"{NECK}lateral_convs.0.conv.{t}"] = torch.zeros_like(
            own[f"{NECK}lateral_convs.0.conv.{t}"]
        )
    bad = sorted(k for k in own if k not in out or out[k].shape != own[k].shape)
    if bad:
        raise SystemExit(
            f"widen_neck: after the remap {len(bad)} tensors still do not fit the config "
            f"({', '.join(bad[:6])}); is the checkpoint's neck one input, the config's two?"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, type=Path, help="checkpoint with a C4-only neck")
    ap.add_argument("--config", default="nano", help="the config to build (its neck: C3 + C4)")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()

    import torch

    from uniad.model.config import CONFIGS
    from uniad.model.uniad import build_uniad

    own = build_uniad(CONFIGS[args.config]()).state_dict()
    blob = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    state = blob.get("model", blob)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": widen(state, own)}, args.out)
    print(f"wrote {args.out}: {len(own)} tensors for config {args.config}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Regenerate the README's example inputs: ``examples/calibration.json`` and ``examples/frame/``.

``calibration.json`` is ``uniad.conventions.default_rig`` at the example image size (the rig
the synthetic world renders with); ``frame/CAM_*.jpg`` and ``frame/meta.json`` are the first
keyframe of a one-scene synthetic world (seed 0), the JPEGs exactly as the world wrote them.

    .venv/bin/python examples/make_examples.py
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

IMAGE_SIZE_WH = (320, 180)
HERE = Path(__file__).resolve().parent


def main() -> None:
    from uniad.clients.replay import replay_frames
    from uniad.conventions import CAMERAS, default_rig
    from uniad.world.generate import generate_world

    rig = default_rig(IMAGE_SIZE_WH)
    (HERE / "calibration.json").write_text(
        json.dumps({"cameras": {c: rig[c].to_json() for c in CAMERAS}}, indent=1) + "\n"
    )
    with tempfile.TemporaryDirectory() as tmp:
        root = generate_world(
            Path(tmp) / "world", scenes=1, seed=0, image_size_wh=IMAGE_SIZE_WH, frames=2,
            workers=1, progress=False,
        )  # fmt: skip
        _, frames, _ = replay_frames(root, "scene-0000", 1)
        first = next(frames)
        out = HERE / "frame"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        for cam, data in first.images.items():
            (out / f"{cam}.jpg").write_bytes(data)
        (out / "meta.json").write_text(json.dumps(first.meta, indent=1) + "\n")
    print(f"wrote {HERE / 'calibration.json'} and {out}")


if __name__ == "__main__":
    main()

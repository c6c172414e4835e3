"""Benchmark of the world generator (not a test): time N scenes at given image sizes.

``uniad world bench --scenes 4 --frames 40 --workers 2 --sizes 224x128,1600x900 --out bench.json``
generates N scenes per size into a temporary folder, and reports seconds per scene and the
extrapolation to 100 scenes (linear in the number of scenes: scenes are independent and the pool
keeps the workers busy), with the machine it ran on.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any


def _machine() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "load_average_1_5_15": [round(v, 2) for v in load],
    }


def run_bench(
    scenes: int, frames: int, workers: int, sizes: list[tuple[int, int]], seed: int = 0
) -> dict[str, Any]:
    """Time ``scenes`` scenes of ``frames`` keyframes for each image size; return the figures."""
    from uniad.world.generate import generate_world

    out: dict[str, Any] = {
        "machine": _machine(),
        "scenes": scenes,
        "frames": frames,
        "workers": workers,
        "results": [],
    }
    for w, h in sizes:
        tmp = Path(tempfile.mkdtemp(prefix="world_bench_"))
        try:
            r0s, r0c = (
                resource.getrusage(resource.RUSAGE_SELF),
                resource.getrusage(resource.RUSAGE_CHILDREN),
            )
            t0 = time.perf_counter()
            generate_world(tmp, scenes, seed, (w, h), frames=frames, workers=workers, progress=True)
            dt = time.perf_counter() - t0
            r1s, r1c = (
                resource.getrusage(resource.RUSAGE_SELF),
                resource.getrusage(resource.RUSAGE_CHILDREN),
            )
            cpu = sum(
                getattr(b, f) - getattr(a, f)
                for a, b in ((r0s, r1s), (r0c, r1c))
                for f in ("ru_utime", "ru_stime")
            )
            size_mb = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file()) / 1e6
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        out["results"].append(
            {
                "image_size_wh": [w, h],
                "seconds": round(dt, 2),
                "seconds_per_scene": round(dt / scenes, 2),
                "extrapolated_100_scenes_min": round(dt / scenes * 100 / 60, 1),
                "cpu_seconds": round(cpu, 2),
                "cpu_seconds_per_scene": round(cpu / scenes, 2),
                # what 100 scenes take on ``workers`` otherwise idle cores (CPU time / workers)
                "extrapolated_100_scenes_idle_min": round(
                    cpu / scenes * 100 / max(workers, 1) / 60, 1
                ),
                "dataroot_mb": round(size_mb, 1),
                "dataroot_mb_per_scene": round(size_mb / scenes, 2),
            }
        )
    out["machine"]["load_average_after"] = _machine()["load_average_1_5_15"]
    return out


def main(args: Any) -> int:
    from uniad.world.generate import parse_image_size

    try:
        sizes = [parse_image_size(s) for s in args.sizes.split(",") if s]
    except ValueError as e:
        print(f"uniad world bench: error: {e}")
        return 2
    if args.scenes < 1:
        print("uniad world bench: error: --scenes must be >= 1")
        return 2
    res = run_bench(args.scenes, args.frames, args.workers, sizes, seed=args.seed)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0

"""OpenVINO's per-layer profile of an export's graphs on recorded runtime inputs (a diagnostic).

    .venv/bin/python tools/profile_openvino.py record --models models/uniad-nano \\
        --data data/val --out out/prof_nano
    /tmp/ov/bin/python tools/profile_openvino.py profile --models models/uniad-nano \\
        --inputs out/prof_nano [--graph map] [--top 15]

``record`` steps the runtime (the project's venv) through the first ``--frames`` keyframes of a
scene and saves every graph's inputs of the last frame, ``GRAPH.npz``: tracking state, agent and
map queries as a served stream has them. ``profile`` compiles each graph with OpenVINO's CPU
plugin, ``PERF_COUNT`` on, fp32, 2 threads (``--threads``), times ``--repeats`` inferences of the
recorded inputs and prints the time per (layer type, kernel) and the slowest layers. It needs the
``openvino`` Python package, which is not a project dependency (onnxruntime-openvino ships the
runtime libraries only); use a separate venv, ``python -m venv /tmp/ov && /tmp/ov/bin/pip
install openvino==2025.4.1 numpy``, so that two OpenVINO builds never share a process. The
layer times are what docs/BENCHMARKS.md and docs/MODEL.md quote as "OpenVINO's per-layer
profile"; for a random-weight config export it first (``uniad export --config base
--random-init --out DIR``).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np


def record(models: Path, data: Path, out: Path, frames: int, scene: str | None) -> list[str]:
    """Run ``frames`` keyframes of ``scene`` (default: the first) through the runtime; write
    ``out/GRAPH.npz`` with each graph's inputs of the last frame. Returns the graph names."""
    from uniad.dataset import NuScenesDataset
    from uniad.frame import scene_frames
    from uniad.graph_spec import GRAPHS
    from uniad.runtime.orchestrator import Runtime

    ds = NuScenesDataset(str(data))
    name = scene or ds.scene_names()[0]
    cal, frs = scene_frames(ds, name, frames)
    if not frs:
        raise SystemExit(f"profile_openvino: scene {name!r} of {data} has no keyframes")
    rt = Runtime(models, threads=2, overlap=False)
    state = rt.new_state(cal)
    trace: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for fr in frs:
        trace = {}
        state, _ = rt.step(state, fr, trace=trace)
    rt.close()
    out.mkdir(parents=True, exist_ok=True)
    graphs = [g for g in trace if g in GRAPHS]  # not the runtime's own stages (prepare, ...)
    for graph in graphs:
        np.savez(out / f"{graph}.npz", **trace[graph]["inputs"])
    return graphs


def profile(
    models: Path, inputs: Path, graphs: list[str] | None, threads: int, repeats: int, top: int
) -> None:
    """Print OpenVINO's per-layer times of each recorded graph (see the module docstring)."""
    manifest = json.loads((models / "manifest.json").read_text())
    names = graphs or list(manifest["graph_order"])
    for graph in names:
        if not (inputs / f"{graph}.npz").is_file():
            raise SystemExit(
                f"profile_openvino: {inputs / graph}.npz is missing; run `record` first"
            )
    try:
        import openvino as ov
    except ImportError:
        raise SystemExit(
            "profile_openvino profile: the `openvino` Python package is missing; install it in a "
            "separate venv (python -m venv /tmp/ov && /tmp/ov/bin/pip install openvino==2025.4.1 "
            "numpy) and run this subcommand with that venv's python"
        ) from None
    core = ov.Core()
    for graph in names:
        feed = dict(np.load(inputs / f"{graph}.npz"))
        config = {"PERF_COUNT": "YES", "INFERENCE_NUM_THREADS": threads}
        config["INFERENCE_PRECISION_HINT"] = "f32"
        compiled = core.compile_model(
            str(models / manifest["graphs"][graph]["file"]), "CPU", config
        )
        req = compiled.create_infer_request()
        req.infer(feed)  # first call: allocations
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            req.infer(feed)
            times.append((time.perf_counter() - t0) * 1000.0)
        layers = req.get_profiling_info()  # the last inference
        by_kind: dict[tuple[str, str], float] = collections.defaultdict(float)
        count: collections.Counter[tuple[str, str]] = collections.Counter()
        rows = []
        for p in layers:
            ms = p.real_time.total_seconds() * 1000.0
            by_kind[(p.node_type, p.exec_type)] += ms
            count[(p.node_type, p.exec_type)] += 1
            rows.append((ms, p.node_type, p.exec_type, p.node_name))
        total = sum(by_kind.values())
        print(f"== {graph}: median {np.median(times):.2f} ms over {repeats} inferences; "
              f"{len(layers)} layers, {total:.2f} ms of layer time in the last")  # fmt: skip
        for (kind, kernel), ms in sorted(by_kind.items(), key=lambda kv: -kv[1])[:top]:
            n = count[(kind, kernel)]
            print(f"  {kind:<18} {kernel:<26} n={n:<5} {ms:9.2f} ms {100 * ms / total:5.1f} %")
        print("  slowest layers:")
        for ms, kind, kernel, name in sorted(rows, reverse=True)[:top]:
            print(f"  {ms:9.3f} ms {kind:<18} {kernel:<26} {name[:100]}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="save every graph's runtime inputs (project venv)")
    r.add_argument("--models", type=Path, required=True, help="export directory")
    r.add_argument("--data", type=Path, required=True, help="dataroot (uniad world generate)")
    r.add_argument("--out", type=Path, required=True, help="folder for GRAPH.npz")
    r.add_argument("--frames", type=int, default=8, help="keyframes to step (default 8)")
    r.add_argument("--scene", help="scene name (default: the first)")
    p = sub.add_parser("profile", help="per-layer times (a venv with the openvino package)")
    p.add_argument("--models", type=Path, required=True, help="export directory")
    p.add_argument("--inputs", type=Path, required=True, help="the folder `record` wrote")
    p.add_argument("--graph", action="append", help="a graph to profile (repeatable; default all)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10, help="timed inferences (default 10)")
    p.add_argument("--top", type=int, default=15, help="rows per table (default 15)")
    args = ap.parse_args(argv)
    if args.cmd == "record":
        graphs = record(args.models, args.data, args.out, args.frames, args.scene)
        print(f"recorded the inputs of {', '.join(graphs)} in {args.out}")
    else:
        profile(args.models, args.inputs, args.graph, args.threads, args.repeats, args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())

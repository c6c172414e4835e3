"""``uniad bench``: per-module and end-to-end CPU latency, onnxruntime vs torch eager, in one run.

Both backends run through the same runtime orchestrator (``uniad.runtime.orchestrator.Runtime``; the torch
side swaps in ``uniad.export.torch_backend.TorchBackend``), on the keyframes of a real synthetic scene,
so tracking state and agent counts are what a served stream sees. Per-module times are the
runtime's own ``timing_ms`` stages. The service path starts the real server (``uniad serve``) in a
subprocess on 127.0.0.1 and measures HTTP multipart and zenoh clients at several concurrent
stream counts. This is a benchmark, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import gc
import json
import tempfile
from pathlib import Path
from typing import Any

from uniad.bench.compare import best_versus_best, compare_results
from uniad.bench.machine import cpu_info, grid_sample_ms, measure_peaks, peak_rss_mib
from uniad.bench.report import chart, fp32_floor, markdown
from uniad.bench.service_path import service_bench
from uniad.bench.timing import (
    graph_gflops,
    int8_bench,
    time_paired,
    time_runtime,
    time_sequential_and_overlapped,
)
from uniad.frame import scene_frames
from uniad.world.generate import open_scene


def run_bench(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp_ctx = tempfile.TemporaryDirectory(prefix="uniad-bench-")
    tmp = Path(tmp_ctx.name)
    threads = int(args.threads)
    from uniad.runtime.providers import check_precision, resolve_provider

    provider = resolve_provider(getattr(args, "provider", "auto"))
    precision = check_precision(provider, getattr(args, "precision", "auto"))
    report: dict[str, Any] = {
        "machine": cpu_info(),
        "threads": threads,
        "provider": provider,
        "precision": precision,
        # what uniad serve runs with this provider (Runtime's default)
        "served_overlapped": provider == "cpu",
    }

    model = cfg = None
    if args.config:
        from uniad.export.exporter import export_model
        from uniad.model.checkpoint import load_model

        model, cfg, _ = load_model(None, args.config, seed=args.seed)
        models_dir = tmp / f"uniad-{args.config}"
        export_model(model, cfg, models_dir, progress=True)
        report["weights"] = f"random init (seed {args.seed})"
    else:
        from uniad.runtime.manifest import bundled_models_dir

        models_dir = Path(args.models) if args.models else bundled_models_dir()
        report["weights"] = str(models_dir)

    from uniad.runtime.manifest import load_manifest
    from uniad.runtime.orchestrator import Runtime

    manifest = load_manifest(models_dir, verify_files=False)
    model_config = manifest["config"]
    report["config"] = model_config["name"]
    hi, wi = model_config["image_size_hw"]
    n = args.warmup + args.frames
    ds, scene = open_scene(args.data, args.scene, n, (int(wi), int(hi)), args.seed, tmp)
    cal, frames = scene_frames(ds, scene, n, continue_scenes=True)
    scenes = list(dict.fromkeys(f.scene for f in frames))
    report.update({"scene": scene, "scenes": scenes, "frames": args.frames, "warmup": args.warmup})
    if len(frames) <= args.warmup:
        raise SystemExit(
            f"uniad bench: scene {scene!r} has {len(frames)} keyframes, need > {args.warmup}"
        )

    print(
        f"onnxruntime ({provider} provider, {precision}, {threads} threads), {len(frames)} "
        f"frames of {scene} ..."
    )
    from uniad.graph_spec import GRAPHS
    from uniad.runtime.providers import graph_precisions

    report["graph_precision"] = graph_precisions(manifest, provider, precision, GRAPHS)
    served_results: list[dict[str, Any]] = []
    overlap = not getattr(args, "no_overlap", False)
    report["onnxruntime"], report["onnxruntime_overlapped"] = time_sequential_and_overlapped(
        models_dir,
        threads,
        cal,
        frames,
        args.warmup,
        f"onnxruntime {provider}",
        served_results,
        overlap,
        provider,
        precision,
    )
    report["peak_rss_mib_onnxruntime"] = round(peak_rss_mib(), 1)
    # what the other passes are compared with: the served pass where it is all fp32, else the
    # same export all in fp32 (auto with bf16 graphs: the fp32-over-fp32 ratio needs it)
    fp32_results = served_results
    report["onnxruntime_fp32"] = None
    if set(report["graph_precision"].values()) != {"fp32"}:
        fp32_results = []
        report["onnxruntime_fp32"], _ = time_sequential_and_overlapped(
            models_dir,
            threads,
            cal,
            frames,
            args.warmup,
            f"onnxruntime {provider} fp32",
            fp32_results,
            False,
            provider,
            "fp32",
        )
        report["onnxruntime"]["versus_fp32"] = compare_results(
            fp32_results, served_results, ("fp32", "served")
        )
    report["onnxruntime_cpu"] = None
    if provider != "cpu" and not getattr(args, "no_cpu_provider", False):
        # the CPU provider on the same export and frames, one graph after another
        cpu_results: list[dict[str, Any]] = []
        report["onnxruntime_cpu"], _ = time_sequential_and_overlapped(
            models_dir, threads, cal, frames, args.warmup, "onnxruntime cpu", cpu_results, False
        )
        report["onnxruntime_cpu"]["versus_" + provider] = compare_results(
            cpu_results, fp32_results, ("cpu", provider)
        )
    report["onnxruntime_bf16"] = None
    if getattr(args, "bf16", False) and set(report["graph_precision"].values()) == {"bf16"}:
        # the served pass is every graph in bf16 already (tiny, base): not timed twice
        report["onnxruntime_bf16"] = {**report["onnxruntime"], "same_as": "onnxruntime"}
        report["onnxruntime_bf16"]["versus_fp32"] = compare_results(
            fp32_results, served_results, ("fp32", "bf16")
        )
    elif getattr(args, "bf16", False):
        # OpenVINO's bf16 precision hint on the same export and frames, one graph after another
        resolve_provider("openvino")
        bf16_results: list[dict[str, Any]] = []
        report["onnxruntime_bf16"], _ = time_sequential_and_overlapped(
            models_dir,
            threads,
            cal,
            frames,
            args.warmup,
            "onnxruntime openvino bf16",
            bf16_results,
            False,
            "openvino",
            "bf16",
        )
        report["onnxruntime_bf16"]["versus_fp32"] = compare_results(
            fp32_results, bf16_results, ("fp32", "bf16")
        )
    if getattr(args, "int8", False):
        report.update(
            int8_bench(models_dir, tmp, cal, frames, args.warmup, threads, fp32_results, overlap)
        )

    report["gflops"] = {}
    if not args.no_torch:
        from uniad.export.torch_backend import TorchBackend

        if model is None:
            ckpt = Path(args.checkpoint) if args.checkpoint else models_dir / "checkpoint.pt"
            if not ckpt.is_file():
                raise SystemExit(
                    f"uniad bench: the torch comparison needs the checkpoint of {models_dir} "
                    f"({ckpt} is missing); pass --checkpoint CKPT or --no-torch"
                )
            backend = TorchBackend.from_checkpoint(ckpt, threads=threads)
            cfg_obj = None
        else:
            backend = TorchBackend.from_model(model, cfg, threads=threads)
            cfg_obj = cfg
        trt = Runtime(models_dir, threads=threads, backend=backend, overlap=False)
        print(f"torch eager ({threads} threads) ...")
        torch_results: list[dict[str, Any]] = []
        report["torch"] = time_runtime(trt, cal, frames, args.warmup, "torch", torch_results)
        report["paired"] = None
        if not getattr(args, "no_paired", False):
            # the sequential served onnxruntime pass again, frame by frame alternating with torch
            ort_rt = Runtime(
                models_dir, threads=threads, overlap=False, provider=provider, precision=precision
            )
            paired = time_paired(ort_rt, trt, cal, frames, args.warmup, "paired")
            ort_rt.close()
            del ort_rt
            gc.collect()
            report["paired"] = {
                "onnxruntime_end_to_end_ms": paired["a_end_to_end_ms"],
                "torch_end_to_end_ms": paired["b_end_to_end_ms"],
                "speedup_onnxruntime_over_torch": paired["ratio_of_p50"],
                "median_frame_speedup": paired["median_frame_ratio"],
            }
        trt.overlap = True
        report["torch_overlapped"] = (
            time_runtime(trt, cal, frames, args.warmup, "torch, overlapped") if overlap else None
        )
        trt.close()
        report["torch_bf16"] = None
        if getattr(args, "bf16", False):
            # the eager counterpart of the bf16 hint: the same modules under CPU autocast
            tb = Runtime(
                models_dir, threads=threads, backend=backend.with_precision("bf16"), overlap=False
            )
            print(f"torch eager bf16 autocast ({threads} threads) ...")
            torch_bf16_results: list[dict[str, Any]] = []
            report["torch_bf16"] = time_runtime(
                tb, cal, frames, args.warmup, "torch bf16", torch_bf16_results
            )
            report["torch_bf16"]["versus_fp32"] = compare_results(
                torch_results, torch_bf16_results, ("fp32", "bf16")
            )
            tb.close()
        from uniad.model.config import UniADConfig

        report["gflops"] = graph_gflops(backend, cfg_obj or UniADConfig.from_dict(model_config))
        o, t = (
            report["onnxruntime"]["end_to_end_ms"]["p50"],
            report["torch"]["end_to_end_ms"]["p50"],
        )
        report["speedup_onnxruntime_over_torch"] = round(t / o, 3) if o > 0 else None
        for key in ("fp32", "cpu", "bf16"):
            if report.get(f"onnxruntime_{key}"):
                c = report[f"onnxruntime_{key}"]["end_to_end_ms"]["p50"]
                report[f"speedup_onnxruntime_{key}_over_torch"] = round(t / c, 3) if c > 0 else None
        if report.get("torch_bf16") and report.get("onnxruntime_bf16"):
            tb_, ob_ = (
                report["torch_bf16"]["end_to_end_ms"]["p50"],
                report["onnxruntime_bf16"]["end_to_end_ms"]["p50"],
            )
            report["speedup_onnxruntime_bf16_over_torch_bf16"] = (
                round(tb_ / ob_, 3) if ob_ > 0 else None
            )
        report["best_versus_best"] = best_versus_best(report)
        if overlap:
            o2, t2 = (
                report["onnxruntime_overlapped"]["end_to_end_ms"]["p50"],
                report["torch_overlapped"]["end_to_end_ms"]["p50"],
            )
            su2 = round(t2 / o2, 3) if o2 > 0 else None
        else:
            su2 = None
        report["speedup_onnxruntime_over_torch_overlapped"] = su2
        if report.get("onnxruntime_int8"):
            q = report["onnxruntime_int8"]["end_to_end_ms"]["p50"]
            report["speedup_onnxruntime_int8_over_torch"] = round(t / q, 3) if q > 0 else None
    else:
        report["torch"] = report["torch_overlapped"] = report["torch_bf16"] = None
        report["best_versus_best"] = None
        report["speedup_onnxruntime_over_torch"] = None
        report["speedup_onnxruntime_over_torch_overlapped"] = None
    report["peak_rss_mib"] = round(peak_rss_mib(), 1)

    print("matmul peaks ...")
    report["peaks"] = measure_peaks(threads, provider)
    report["grid_sample_ms"] = grid_sample_ms(threads, provider=provider)
    report["fp32_floor"] = fp32_floor(report)

    report["service"] = {}
    if not args.no_service:
        streams = [int(x) for x in str(args.streams).split(",") if x.strip()]
        sizes = {f"{wi}x{hi}": (ds, scene)}
        if not args.no_full_size:
            sizes["1600x900"] = open_scene(
                None, None, args.service_frames, (1600, 900), args.seed, tmp
            )
        print(f"service path: streams {streams}, {args.service_frames} frames per stream ...")
        report["service"] = service_bench(
            models_dir, sizes, streams, args.service_frames, threads, provider, precision
        )

    (out / "bench.json").write_text(json.dumps(report, indent=2, allow_nan=False))
    md = markdown(report)
    (out / "bench.md").write_text(md)
    chart(report, out / "latency_breakdown.png")
    print(md)
    print(f"wrote {out / 'bench.json'}, {out / 'bench.md'}, {out / 'latency_breakdown.png'}")
    tmp_ctx.cleanup()
    return 0

"""``uniad bench``: per-module and end-to-end CPU latency, onnxruntime vs torch eager, in one run.

Both backends run through the same runtime orchestrator (``service.runtime.Runtime``; the torch
side swaps in ``export.torch_backend.TorchBackend``), on the keyframes of a real synthetic scene,
so tracking state and agent counts are what a served stream sees. Per-module times are the
runtime's own ``timing_ms`` stages. The service path starts the real server (``uniad serve``) in a
subprocess on 127.0.0.1 and measures HTTP multipart and zenoh clients at several concurrent
stream counts. This is a benchmark, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import gc
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from uniad.bench.machine import cpu_info, grid_sample_ms, measure_peaks, peak_rss_mib
from uniad.bench.report import chart, fp32_floor, markdown, percentiles
from uniad.frame import scene_frames
from uniad.world.generate import open_scene


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def time_runtime(
    rt: Any,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    desc: str,
    results: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Step a stream through ``frames``; percentiles of every timing stage after ``warmup``
    (``results``, when given, receives each timed frame's ``result_digest``). The heap is
    frozen after the warm-up (``service.runtime.freeze_heap``, as ``uniad serve`` does once
    loaded)."""
    from uniad.runtime.backend import freeze_heap

    state = rt.new_state(cal)
    stages: dict[str, list[float]] = {}
    e2e: list[float] = []
    tracks: list[int] = []
    for i, fr in enumerate(tqdm(frames, desc=desc, unit="frame", leave=False)):
        if i == warmup:
            freeze_heap()  # as `uniad serve` after loading: no full-collection pauses
        t0 = time.perf_counter()
        state, res = rt.step(state, fr)
        wall = (time.perf_counter() - t0) * 1000.0
        if i < warmup:
            continue
        e2e.append(wall)
        if results is not None:
            results.append(result_digest(res))
        tracks.append(len(res.get("tracks") or []))
        for k, v in (res.get("timing_ms") or {}).items():
            if k != "total":
                stages.setdefault(k, []).append(float(v))
    return {
        "end_to_end_ms": percentiles(e2e),
        "modules_ms": {k: percentiles(v) for k, v in stages.items()},
        "tracks_per_frame": {"min": min(tracks, default=0), "max": max(tracks, default=0)},
    }


def time_paired(
    rt_a: Any,
    rt_b: Any,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    desc: str,
    pause_s: float = 0.2,
) -> dict[str, Any]:
    """Step two runtimes through the same frames alternately (a then b on even frames, b then
    a on odd ones), each with its own stream state: the two end-to-end times of a frame are
    measured seconds apart, so a drift of the shared host's speed during the run reaches both
    sides alike. ``pause_s`` before every step lets the other side's worker threads go idle
    (OpenMP and TBB workers spin for a while after a parallel region). Returns both sides'
    percentiles, the ratio of their p50s (b over a) and the median of the per-frame ratios."""
    from uniad.runtime.backend import freeze_heap

    states = [rt_a.new_state(cal), rt_b.new_state(cal)]
    rts = (rt_a, rt_b)
    times: tuple[list[float], list[float]] = ([], [])
    for i, fr in enumerate(tqdm(frames, desc=desc, unit="frame", leave=False)):
        if i == warmup:
            freeze_heap()
        for j in (0, 1) if i % 2 == 0 else (1, 0):
            if pause_s > 0:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            states[j], _ = rts[j].step(states[j], fr)
            if i >= warmup:
                times[j].append((time.perf_counter() - t0) * 1000.0)
    a, b = percentiles(times[0]), percentiles(times[1])
    ratios = [tb / ta for ta, tb in zip(times[0], times[1], strict=True) if ta > 0]
    return {
        "a_end_to_end_ms": a,
        "b_end_to_end_ms": b,
        "ratio_of_p50": round(b["p50"] / a["p50"], 3) if a["p50"] and b["p50"] else None,
        "median_frame_ratio": round(statistics.median(ratios), 3) if ratios else None,
    }


def graph_gflops(backend: Any, cfg: Any) -> dict[str, float]:
    """FLOPs of every task graph (torch's FlopCounterMode on the graph modules), GFLOPs."""
    from torch.utils.flop_counter import FlopCounterMode

    from uniad.model.graphs import example_inputs

    out = {}
    for name, module in backend.graphs.items():
        inputs = example_inputs(cfg, name)
        # requires_grad off instead of torch.no_grad(): the counter's module tracker trips
        # over parameter views made under no_grad
        for p in module.parameters():
            p.requires_grad_(False)
        with FlopCounterMode(display=False) as fc:
            module(*inputs)
        out[name] = round(fc.get_total_flops() / 1e9, 3)
    return out


# --- service path ----------------------------------------------------------------------------
class _Server:
    """``uniad serve`` in a subprocess on loopback, stopped on exit."""

    def __init__(
        self,
        models_dir: Path,
        threads: int,
        streams: int,
        provider: str = "auto",
        precision: str = "fp32",
    ) -> None:
        self.port, self.zport = _free_port(), _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.zenoh = f"tcp/127.0.0.1:{self.zport}"
        cmd = [
            sys.executable,
            "-m",
            "uniad.cli",
            "serve",
            "--models",
            str(models_dir),
            "--port",
            str(self.port),
            "--zenoh-listen",
            self.zenoh,
            "--threads",
            str(threads),
            "--provider",
            provider,
            "--precision",
            precision,
            "--max-concurrent-streams",
            str(streams),
            "--log-level",
            "warning",
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def __enter__(self) -> _Server:
        import httpx

        deadline = time.time() + 120
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"uniad serve exited: {self.proc.stderr.read().decode()[-2000:]}"
                )
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise RuntimeError("uniad serve did not become ready within 120 s")

    def __exit__(self, *exc: object) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _service_run(
    server: _Server,
    transport: str,
    streams: int,
    frames: list[Any],
    cal: dict[str, Any],
    label: str,
) -> dict[str, Any]:
    """``streams`` clients, each sending ``frames`` in order on its own stream (closed loop)."""
    from uniad.clients.http_client import HttpClient
    from uniad.clients.zenoh_client import ZenohClient

    lat: list[float] = []
    decode: list[float] = []
    overhead: list[float] = []
    lost = [0]
    lock = threading.Lock()

    def client(k: int) -> None:
        sid = f"bench-{transport}-{label}-{streams}-{k}"
        c = HttpClient(server.url, sid) if transport == "http" else ZenohClient(server.zenoh, sid)
        try:
            c.register_stream(cal)
            for fr in frames:
                t0 = time.perf_counter()
                try:
                    res = c.send_frame(fr.images, fr.meta)
                except Exception:  # noqa: BLE001 - a lost frame is counted, not fatal
                    with lock:
                        lost[0] += 1
                    continue
                ms = (time.perf_counter() - t0) * 1000.0
                tm = res.get("timing_ms") or {}
                compute = float(tm.get("total", 0.0)) - float(tm.get("decode", 0.0))
                with lock:
                    lat.append(ms)
                    decode.append(float(tm.get("decode", 0.0)))
                    overhead.append(ms - compute - float(tm.get("queue", 0.0)))
        finally:
            c.close()

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(streams)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return {
        "transport": transport,
        "image_size": label,
        "streams": streams,
        "frames": streams * len(frames),
        "lost": lost[0],
        "latency_ms": percentiles(lat),
        "throughput_fps": round(len(lat) / wall, 3) if wall > 0 else None,
        "decode_ms_p50": percentiles(decode)["p50"],
        "overhead_ms_p50": percentiles(overhead)["p50"],
        "overhead_note": "client latency - (server total - decode) - queue: decode + transport + HTTP/zenoh + JSON",
    }


def service_bench(
    models_dir: Path,
    scenes: dict[str, tuple[Any, str]],
    streams: list[int],
    n: int,
    threads: int,
    provider: str = "auto",
    precision: str = "fp32",
) -> dict[str, Any]:
    from uniad.clients.replay import replay_frames

    runs = []
    with _Server(models_dir, threads, max(streams), provider, precision) as server:
        for label, (ds, name) in scenes.items():
            cal, it, _ = replay_frames(ds.dataroot, name, max_frames=n)
            frames = list(it)
            for transport in ("http", "zenoh"):
                for k in streams:
                    runs.append(_service_run(server, transport, k, frames, cal, label))
                    r = runs[-1]
                    print(
                        f"  {transport:5s} {label:9s} streams={k}: p50 {r['latency_ms']['p50']} ms, "
                        f"{r['throughput_fps']} fps, lost {r['lost']}"
                    )
    return {"runs": runs, "frames_per_stream": n}


# --- the command -----------------------------------------------------------------------------
def result_digest(res: dict[str, Any]) -> dict[str, np.ndarray]:
    """What ``compare_results`` reads of a runtime result, as arrays: the plan (Tp, 2) and the
    track centres (N, 2). Kept for every timed frame instead of the result itself, whose
    lists and dicts the garbage collector would walk on every full collection of the run
    (measured: a 12.5 ms postprocess p99 over 117 nano frames with whole results kept)."""
    tracks = res.get("tracks") or []
    return {
        "plan": np.asarray(res["plan"]["trajectory"], dtype=float).reshape(-1, 2),
        "centers": np.asarray([t["center"][:2] for t in tracks], dtype=float).reshape(-1, 2),
    }


def compare_results(
    a: list[dict[str, Any]],
    b: list[dict[str, Any]],
    names: tuple[str, str] = ("fp32", "int8"),
) -> dict[str, Any]:
    """How far results ``b`` are from ``a`` (``result_digest`` of the same frames): the plan,
    and for each track of ``a`` the distance to the nearest track of ``b`` in the same frame
    (ids may differ); ``names`` label the track counts (``tracks_<name>``)."""
    plan = 0.0
    na = nb = 0
    nearest: list[float] = []
    for ra, rb in zip(a, b, strict=True):
        plan = max(plan, float(np.abs(ra["plan"] - rb["plan"]).max()))
        ca, cb = ra["centers"], rb["centers"]
        na, nb = na + len(ca), nb + len(cb)
        if len(ca) and len(cb):
            d = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=-1).min(1)
            nearest.extend(float(x) for x in d)
    return {
        "plan_max_abs_m": round(plan, 4),
        f"tracks_{names[0]}": na,
        f"tracks_{names[1]}": nb,
        "track_nearest_median_m": round(float(np.median(nearest)), 4) if nearest else None,
    }


#: the passes ``best_versus_best`` chooses from: one graph after another, fp32 or bf16 (int8 has
#: no eager counterpart here, and the overlapped rows are not what uniad serve runs on openvino)
_BEST_CANDIDATES = {
    "onnxruntime": ("onnxruntime", "onnxruntime_fp32", "onnxruntime_cpu", "onnxruntime_bf16"),
    "torch": ("torch", "torch_bf16"),
}


def best_versus_best(report: dict[str, Any]) -> dict[str, Any] | None:
    """Each side at its fastest pass of this run (what a user who picks the fastest setting of
    each gets): ``{"onnxruntime": key, "torch": key, "onnxruntime_ms", "torch_ms", "speedup"}``
    from the end-to-end p50s, or None without a torch pass."""
    best: dict[str, tuple[str, float]] = {}
    for side, keys in _BEST_CANDIDATES.items():
        timed = [
            (k, float(report[k]["end_to_end_ms"]["p50"]))
            for k in keys
            if (report.get(k) or {}).get("end_to_end_ms")
        ]
        if not timed:
            return None
        best[side] = min(timed, key=lambda kv: kv[1])
    (ok, oms), (tk, tms) = best["onnxruntime"], best["torch"]
    return {
        "onnxruntime": ok,
        "torch": tk,
        "onnxruntime_ms": oms,
        "torch_ms": tms,
        "speedup": round(tms / oms, 3) if oms > 0 else None,
    }


def time_sequential_and_overlapped(
    models_dir: Path,
    threads: int,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    label: str,
    results: list[dict[str, Any]] | None = None,
    overlap: bool = True,
    provider: str = "cpu",
    precision: str = "fp32",
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Time an export twice, each with its own runtime: with the graphs one after another and
    ``threads`` for every graph (the per-module figures, comparable with eager), then as
    overlapped as ``uniad serve`` runs them on the cpu provider (``Runtime(models_dir,
    threads)``: independent graphs side by side, ``service.runtime.overlap_threads``; on
    openvino the service runs them one after another, the first pass). The sessions are freed after each pass (their arenas
    keep the peak activations; base's torch pass reached 20-22 GB RSS with them alive).
    ``provider`` / ``precision``: the execution provider of both passes (service.providers)."""
    from uniad.runtime.orchestrator import Runtime

    kw = {"provider": provider, "precision": precision}
    rt = Runtime(models_dir, threads=threads, overlap=False, **kw)
    seq = time_runtime(rt, cal, frames, warmup, label, results)
    rt.close()
    del rt
    gc.collect()
    ovl = None
    if overlap:
        rt = Runtime(models_dir, threads=threads, overlap=True, **kw)
        ovl = time_runtime(rt, cal, frames, warmup, f"{label}, overlapped")
        ovl["graph_threads"] = dict(rt.backend.graph_threads)
        rt.close()
        del rt
        gc.collect()
    return seq, ovl


def int8_bench(
    models_dir: Path,
    tmp: Path,
    cal: dict[str, Any],
    frames: list[Any],
    warmup: int,
    threads: int,
    fp32_results: list[dict[str, Any]],
    overlap: bool = True,
    calibration_frames: int = 4,
) -> dict[str, Any]:
    """Quantize the export (``export.quantize``, calibrated on the scene's first frames) and
    time it like the fp32 one on onnxruntime's CPU provider (its int8 kernels; OpenVINO ran
    the nano int8 graphs no faster than its fp32 ones); keys ``onnxruntime_int8`` (+
    ``_overlapped``)."""
    from uniad.export.quantize import SCHEMES, quantize_export

    qdir = tmp / "int8"
    calib = frames[: max(1, min(calibration_frames, len(frames)))]
    print(f"quantizing to int8 (calibration: {len(calib)} frames) ...")
    quantize_export(models_dir, qdir, cal, calib, threads=threads, describe_frames="bench scene")
    res: list[dict[str, Any]] = []
    seq, ovl = time_sequential_and_overlapped(
        qdir, threads, cal, frames, warmup, "onnxruntime int8", res, overlap
    )
    out: dict[str, Any] = {"onnxruntime_int8": seq, "onnxruntime_int8_overlapped": ovl}
    out["onnxruntime_int8"].update(
        {
            "schemes": dict(SCHEMES),
            "calibration_frames": len(calib),
            "versus_fp32": compare_results(fp32_results, res),
        }
    )
    return out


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

    (out / "uniad.bench.json").write_text(json.dumps(report, indent=2, allow_nan=False))
    md = markdown(report)
    (out / "uniad.bench.md").write_text(md)
    chart(report, out / "latency_breakdown.png")
    print(md)
    print(
        f"wrote {out / 'uniad.bench.json'}, {out / 'uniad.bench.md'}, {out / 'latency_breakdown.png'}"
    )
    tmp_ctx.cleanup()
    return 0

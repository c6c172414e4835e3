"""Percentiles, the markdown table and the latency breakdown chart of ``uniad bench``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def percentiles(samples_ms: list[float]) -> dict[str, float | None]:
    """p50 / p90 / p99 (and mean, n) of latency samples in milliseconds."""
    if not samples_ms:
        # None, not NaN: bench.json must stay valid JSON
        return {"p50": None, "p90": None, "p99": None, "mean": None, "n": 0}
    a = np.asarray(samples_ms, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "p50": round(float(p50), 3),
        "p90": round(float(p90), 3),
        "p99": round(float(p99), 3),
        "mean": round(float(a.mean()), 3),
        "n": int(a.size),
    }


def _fmt(x: Any, nd: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if np.isnan(x):
            return "-"
        return f"{x:.{nd}f}"
    return str(x)


def _stage(section: dict[str, Any] | None, name: str) -> dict[str, Any]:
    """A pass's percentiles of one stage (``"end_to_end"`` or a module); {} where absent."""
    section = section or {}
    if name == "end_to_end":
        return section.get("end_to_end_ms") or {}
    return (section.get("modules_ms") or {}).get(name) or {}


#: how the markdown names the passes ``uniad.bench.compare.best_versus_best`` picks from
#: (``onnxruntime``: the provider under test, named from the report)
_PASS_NAMES = {
    "onnxruntime_fp32": "onnxruntime all graphs fp32",
    "onnxruntime_cpu": "onnxruntime cpu fp32",
    "onnxruntime_bf16": "onnxruntime openvino bf16",
    "torch": "torch eager fp32",
    "torch_bf16": "torch eager bf16 autocast",
}


def _versus_text(d: dict[str, Any]) -> str:
    """``uniad.bench.compare.compare_results`` against fp32 as words: the plan and the track counts."""
    other = next((v for k, v in d.items() if k.startswith("tracks_") and k != "tracks_fp32"), None)
    return (
        f"plan max |difference| {_fmt(d.get('plan_max_abs_m'), 3)} m, tracks {other} "
        f"(fp32 {d.get('tracks_fp32')})"
    )


def _bf16_graphs_text(report: dict[str, Any]) -> str:
    """How the served pass ran its graphs (``uniad.runtime.providers.describe_graph_precision``)."""
    from uniad.runtime.providers import describe_graph_precision

    return describe_graph_precision(report.get("graph_precision"))


def _scenes_text(report: dict[str, Any]) -> str:
    """ "scene `A`", or for a stream that went on into more scenes "scenes `A`, `B` (one stream:
    a scene change resets it)"."""
    scenes = report.get("scenes") or [report.get("scene")]
    if len(scenes) == 1:
        return f"scene `{scenes[0]}`"
    names = ", ".join(f"`{s}`" for s in scenes)
    return f"scenes {names} (one stream: a scene change resets it, as served)"


def markdown(report: dict[str, Any]) -> str:
    """The report as markdown: machine, per-module and end-to-end tables, service path."""
    m = report["machine"]
    lines = [
        f"# uniad bench: config `{report['config']}`",
        "",
        f"Machine: {m.get('cpu')} ({m.get('logical_cores')} logical cores, {m.get('memory_gib')} GiB, "
        f"ISA {', '.join(m.get('isa', []))}); threads {report.get('threads')}; onnxruntime "
        f"execution provider `{report.get('provider', 'cpu')}`, precision "
        f"{report.get('precision', 'fp32')} ({_bf16_graphs_text(report)}); "
        f"{report.get('frames')} timed frames after {report.get('warmup')} warm-up frames of "
        + _scenes_text(report)
        + ".",
        "",
        "Matmul peaks measured on this machine: "
        + ", ".join(f"{k} {_fmt(v)}" for k, v in report.get("peaks", {}).items()),
        "",
        *(
            [
                "One bilinear grid sample of the nano temporal self-attention (values "
                "8 x 16 x 50 x 50, grid 8 x 4 x 2500): torch "
                f"{_fmt(gs.get('torch'), 2)} ms, onnxruntime cpu {_fmt(gs.get('onnxruntime'), 2)} ms"
                + "".join(
                    f", onnxruntime {k.removeprefix('onnxruntime_')} {_fmt(v, 2)} ms"
                    for k, v in gs.items()
                    if k.startswith("onnxruntime_")
                )
                + ".",
                "",
            ]
            if (gs := report.get("grid_sample_ms"))
            else []
        ),
    ]
    ort, tor = report.get("onnxruntime") or {}, report.get("torch") or {}
    cpu = report.get("onnxruntime_cpu") or {}
    prov = report.get("provider", "cpu")
    lines += [
        f"| module | GFLOPs | onnxruntime {prov} p50 / p90 / p99 ms | torch eager p50 / p90 / p99 ms "
        f"| speed-up | ORT GFLOP/s | % of {prov} peak (fp32, or bf16 for a bf16 graph) |"
        + (" onnxruntime cpu p50 ms | cpu speed-up |" if cpu else ""),
        "|---|---|---|---|---|---|---|" + ("---|---|" if cpu else ""),
    ]
    peaks = report.get("peaks", {})
    peak = peaks.get(f"ort_{prov}_fp32_gflops") or peaks.get("ort_fp32_gflops") or float("nan")
    # a graph served in bf16 is measured against the bf16 peak; end to end only if all are
    gp = report.get("graph_precision") or {}
    peak_bf16 = peaks.get(f"ort_{prov}_bf16_gflops") or float("nan")
    row_peak = {g: (peak_bf16 if p == "bf16" else peak) for g, p in gp.items()}
    if gp:
        row_peak["end_to_end"] = (
            peak if set(gp.values()) == {"fp32"} else peak_bf16 if set(gp.values()) == {"bf16"}
            else float("nan")
        )  # fmt: skip
    gfl = report.get("gflops", {})
    names = list((ort.get("modules_ms") or {}).keys()) or list((tor.get("modules_ms") or {}).keys())
    for name in [*names, "end_to_end"]:
        o, t, c = _stage(ort, name), _stage(tor, name), _stage(cpu, name)
        g = sum(v for v in gfl.values() if v) if name == "end_to_end" else gfl.get(name)
        o_p50 = (o or {}).get("p50") or 0.0
        t_p50 = (t or {}).get("p50") or 0.0
        su = (t_p50 / o_p50) if (o_p50 > 0 and t_p50 > 0) else None
        ach = (g / (o_p50 / 1000.0)) if (g and o_p50 > 0) else None
        lines.append(
            f"| {name} | {_fmt(g, 2)} | "
            + (f"{_fmt(o['p50'])} / {_fmt(o['p90'])} / {_fmt(o['p99'])}" if o else "-")
            + " | "
            + (f"{_fmt(t['p50'])} / {_fmt(t['p90'])} / {_fmt(t['p99'])}" if t else "-")
            + f" | {_fmt(su, 2)}x | {_fmt(ach)} | "
            + f"{_fmt(100 * ach / row_peak.get(name, peak) if ach else None)} |"
            + (_cpu_cells(c, t_p50) if cpu else "")
        )
    o2 = (report.get("onnxruntime_overlapped") or {}).get("end_to_end_ms")
    t2 = (report.get("torch_overlapped") or {}).get("end_to_end_ms")
    if o2 or t2:
        su2 = report.get("speedup_onnxruntime_over_torch_overlapped")
        lines.append(
            "| end_to_end, graphs overlapped | - | "
            + (f"{_fmt(o2['p50'])} / {_fmt(o2['p90'])} / {_fmt(o2['p99'])}" if o2 else "-")
            + " | "
            + (f"{_fmt(t2['p50'])} / {_fmt(t2['p90'])} / {_fmt(t2['p99'])}" if t2 else "-")
            + f" | {_fmt(su2, 2)}x | - | - |"
            + (" - | - |" if cpu else "")
        )
    lines += [
        "",
        "Modules: the graphs run one after another (`Runtime(overlap=False)`), every one with "
        "the same intra-op threads; the overlapped row runs `map` beside `track` and `planner` "
        "beside `occ` on a second thread, onnxruntime threads per graph "
        f"{_graph_threads(report)} (torch keeps its threads). `uniad serve` runs the "
        + (
            "overlapped way."
            if report.get("served_overlapped", True)
            else f"graphs one after another on the {prov} provider (the end_to_end row)."
        )
        + " Both sides freeze the heap after the warm-up (`gc.freeze`, as `uniad serve` does "
        "once loaded), so no full garbage collection lands in a timed frame.",
        "",
        f"onnxruntime over torch eager (end to end p50): {_fmt(report.get('speedup_onnxruntime_over_torch'), 2)}x "
        f"sequential, {_fmt(report.get('speedup_onnxruntime_over_torch_overlapped'), 2)}x overlapped; "
        f"peak RSS {_fmt(report.get('peak_rss_mib'))} MiB.",
    ]
    f32 = report.get("onnxruntime_fp32")
    if f32:
        e = f32.get("end_to_end_ms") or {}
        d = (report.get("onnxruntime") or {}).get("versus_fp32") or {}
        lines += [
            "",
            f"The same export with every graph in fp32 (the rows above run "
            f"{_bf16_graphs_text(report)}, the export's `graph_precision`), one graph after "
            f"another: p50 / p90 / p99 {_fmt(e.get('p50'))} / {_fmt(e.get('p90'))} / "
            f"{_fmt(e.get('p99'))} ms, "
            f"{_fmt(report.get('speedup_onnxruntime_fp32_over_torch'), 2)}x torch eager; the "
            f"rows' results against it: {_versus_text(d)}.",
        ]
    pr = report.get("paired")
    if pr:
        o, t = pr["onnxruntime_end_to_end_ms"], pr["torch_end_to_end_ms"]
        o1 = (report.get("onnxruntime") or {}).get("end_to_end_ms", {}).get("p50")
        t1 = (report.get("torch") or {}).get("end_to_end_ms", {}).get("p50")
        lines += [
            "",
            "Paired pass (a drift check: the same frames again, onnxruntime and torch eager "
            "alternating frame by frame, both runtimes alive): onnxruntime p50 / p90 / p99 "
            f"{_fmt(o['p50'])} / {_fmt(o['p90'])} / {_fmt(o['p99'])} ms, torch eager "
            f"{_fmt(t['p50'])} / {_fmt(t['p90'])} / {_fmt(t['p99'])} ms: "
            f"{_fmt(pr['speedup_onnxruntime_over_torch'], 2)}x (median of the per-frame ratios "
            f"{_fmt(pr['median_frame_speedup'], 2)}x); against their own passes above "
            f"({_fmt(o1)} and {_fmt(t1)} ms) each side is "
            f"{_fmt(_pct(o['p50'], o1))} % and {_fmt(_pct(t['p50'], t1))} % slower (negative: faster).",
        ]
    fl = report.get("fp32_floor") or fp32_floor(report)
    if fl:
        lines += [
            "",
            f"Floor at the machine's fp32 limit: every graph at {_fmt(fl['peak_gflops'])} GFLOP/s "
            "(the highest fp32 matmul rate measured above) and the other stages at their measured "
            f"onnxruntime p50 would take {_fmt(fl['end_to_end_ms'])} ms end to end (graphs "
            f"{_fmt(fl['graphs_ms'])} ms); torch eager's p50 over that floor: "
            f"{_fmt(fl.get('torch_over_floor'), 2)}x, the most any fp32 runtime could gain over "
            f"this eager run on this machine; onnxruntime {prov}"
            + (" with every graph fp32" if report.get("onnxruntime_fp32") else "")
            + f" is {_fmt(fl.get('onnxruntime_over_floor'), 2)}x the floor.",
        ]
    if cpu:
        d = cpu.get(f"versus_{prov}") or {}
        lines += [
            "",
            f"onnxruntime's CPU provider on the same export and frames (one graph after another): "
            f"{_fmt(report.get('speedup_onnxruntime_cpu_over_torch'), 2)}x torch eager; its "
            f"results against {prov}'s: plan max |difference| {_fmt(d.get('plan_max_abs_m'), 4)} m, "
            f"tracks {d.get(f'tracks_{prov}')} ({d.get('tracks_cpu')} on cpu).",
        ]
    bf = report.get("onnxruntime_bf16")
    if bf:
        d = bf.get("versus_fp32") or {}
        e = bf.get("end_to_end_ms") or {}
        lines += [
            "",
            "### openvino bf16 (`uniad bench --bf16`)",
            "",
            "| module | bf16 p50 ms | fp32 p50 ms | torch eager p50 ms | bf16 over torch "
            "| torch eager bf16 p50 ms | bf16 over torch bf16 |",
            "|---|---|---|---|---|---|---|",
        ]
        tb = report.get("torch_bf16") or {}
        for name in [*(bf.get("modules_ms") or {}), "end_to_end"]:
            b_ = (e if name == "end_to_end" else bf["modules_ms"][name]).get("p50")
            f_ = _stage(report.get("onnxruntime_fp32") or ort, name)
            tp = _stage(tor, name).get("p50")
            tbp = _stage(tb, name).get("p50")
            lines.append(
                f"| {name} | {_fmt(b_)} | {_fmt(f_.get('p50'))} | {_fmt(tp)} | "
                f"{_fmt(tp / b_ if tp and b_ else None, 2)}x | {_fmt(tbp)} | "
                f"{_fmt(tbp / b_ if tbp and b_ else None, 2)}x |"
            )
        lines += [
            "",
            f"bf16 against fp32 on the timed frames: plan max |difference| "
            f"{_fmt(d.get('plan_max_abs_m'), 3)} m, tracks {d.get('tracks_bf16')} (fp32 "
            f"{d.get('tracks_fp32')}), median distance from an fp32 track to the nearest bf16 "
            f"track {_fmt(d.get('track_nearest_median_m'), 3)} m.",
        ]
        if tb:
            dt = tb.get("versus_fp32") or {}
            lines += [
                "",
                'torch eager bf16 is the same modules under `torch.autocast("cpu", '
                "dtype=torch.bfloat16)` (matmuls and convolutions in bf16); against torch fp32: "
                f"plan max |difference| {_fmt(dt.get('plan_max_abs_m'), 3)} m, tracks "
                f"{dt.get('tracks_bf16')} (fp32 {dt.get('tracks_fp32')}).",
            ]
    bvb = report.get("best_versus_best")
    if bvb:
        main_pass = (
            f"onnxruntime {prov} {report.get('precision', 'fp32')} ({_bf16_graphs_text(report)})"
        )
        lines += [
            "",
            "Each side at its fastest pass of this run: "
            f"{_PASS_NAMES.get(bvb['onnxruntime'], main_pass)} "
            f"{_fmt(bvb['onnxruntime_ms'])} ms against {_PASS_NAMES.get(bvb['torch'])} "
            f"{_fmt(bvb['torch_ms'])} ms end to end (p50): {_fmt(bvb['speedup'], 2)}x"
            + "".join(
                f"; {_PASS_NAMES.get(k, main_pass)}'s results against fp32: {_versus_text(d)}"
                for k in dict.fromkeys((bvb["onnxruntime"], bvb["torch"]))
                if (d := (report.get(k) or {}).get("versus_fp32"))
            )
            + ".",
        ]
    lines += _int8_lines(report)
    svc = report.get("service") or {}
    if svc.get("runs"):
        lines += [
            "",
            "## Service path",
            "",
            "| transport | images | streams | frames | lost | p50 / p90 / p99 ms | throughput fps "
            "| decode ms p50 | decode+transport+JSON ms p50 |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in svc["runs"]:
            lat = r["latency_ms"]
            lines.append(
                f"| {r['transport']} | {r['image_size']} | {r['streams']} | {r['frames']} | {r['lost']} | "
                f"{_fmt(lat['p50'])} / {_fmt(lat['p90'])} / {_fmt(lat['p99'])} | {_fmt(r['throughput_fps'], 2)} | "
                f"{_fmt(r.get('decode_ms_p50'))} | {_fmt(r.get('overhead_ms_p50'))} |"
            )
        lines += [
            "",
            "decode+transport+JSON: the client's latency less the server's compute (its total "
            "less the image decode) and the queue wait; the decode column is the part of it "
            "spent decoding the six images.",
        ]
    return "\n".join(lines) + "\n"


def _pct(x: float | None, ref: float | None) -> float | None:
    """How much slower x is than ref, in percent (None when either is missing)."""
    return None if not x or not ref else 100.0 * (x / ref - 1.0)


def fp32_floor(report: dict[str, Any]) -> dict[str, float | None] | None:
    """End-to-end latency if every graph ran at the best measured fp32 matmul rate and the
    other stages (preprocessing, lifecycle, merge, optimizer, postprocessing) took their
    measured onnxruntime p50; and torch eager's / onnxruntime's p50 over it. None without
    FLOP counts, peaks or onnxruntime timings."""
    from uniad.bench.machine import fp32_peak

    peak = fp32_peak(report.get("peaks") or {})
    # the all-fp32 pass where the served one runs graphs in bf16 (``onnxruntime_fp32``)
    f32 = report.get("onnxruntime_fp32") or report.get("onnxruntime") or {}
    mods = f32.get("modules_ms") or {}
    gfl = report.get("gflops") or {}
    if not peak or not mods or not any(gfl.values()):
        return None
    graphs = sum(1000.0 * g / peak for g in gfl.values() if g)
    rest = sum((v or {}).get("p50") or 0.0 for k, v in mods.items() if not gfl.get(k))
    floor = graphs + rest
    t = ((report.get("torch") or {}).get("end_to_end_ms") or {}).get("p50")
    o = (f32.get("end_to_end_ms") or {}).get("p50")
    return {
        "peak_gflops": peak,
        "graphs_ms": round(graphs, 3),
        "other_stages_ms": round(rest, 3),
        "end_to_end_ms": round(floor, 3),
        "torch_over_floor": round(t / floor, 3) if t else None,
        "onnxruntime_over_floor": round(o / floor, 3) if o else None,
    }


def _cpu_cells(c: dict[str, Any] | None, t_p50: float) -> str:
    """The CPU-provider cells of a row: p50 and its speed-up over torch eager."""
    cp = (c or {}).get("p50") or 0.0
    return f" {_fmt(cp or None)} | {_fmt(t_p50 / cp if cp and t_p50 else None, 2)}x |"


def _graph_threads(report: dict[str, Any]) -> str:
    gt = (report.get("onnxruntime_overlapped") or {}).get("graph_threads") or {}
    return ", ".join(f"{g} {n}" for g, n in gt.items()) if gt else "as above"


def _int8_lines(report: dict[str, Any]) -> list[str]:
    """The int8 section (``uniad bench --int8``): per module against fp32 and torch eager."""
    q = report.get("onnxruntime_int8")
    if not q:
        return []
    # int8 runs on the CPU provider: compare with its fp32 figures where they were timed
    ort = report.get("onnxruntime_cpu") or report.get("onnxruntime") or {}
    tor = report.get("torch") or {}
    lines = [
        "",
        "### onnxruntime int8 (`uniad bench --int8`, CPU provider)",
        "",
        f"Quantized in this run by `export.quantize` ({q.get('schemes')}), calibrated on "
        f"{q.get('calibration_frames')} frames of the benchmark scene.",
        "",
        "| module | int8 p50 / p90 / p99 ms | over ORT cpu fp32 | over torch eager |",
        "|---|---|---|---|",
    ]
    names = list((q.get("modules_ms") or {}).keys())
    for name in [*names, "end_to_end"]:

        def get(rep: dict[str, Any], name: str = name) -> dict[str, Any] | None:
            if name == "end_to_end":
                return rep.get("end_to_end_ms")
            return (rep.get("modules_ms") or {}).get(name)

        i, o, t = get(q), get(ort), get(tor)
        ip = (i or {}).get("p50") or 0.0
        op_, tp = (o or {}).get("p50") or 0.0, (t or {}).get("p50") or 0.0
        lines.append(
            f"| {name} | "
            + (f"{_fmt(i['p50'])} / {_fmt(i['p90'])} / {_fmt(i['p99'])}" if i else "-")
            + f" | {_fmt(op_ / ip if ip and op_ else None, 2)}x"
            + f" | {_fmt(tp / ip if ip and tp else None, 2)}x |"
        )
    o2 = (report.get("onnxruntime_int8_overlapped") or {}).get("end_to_end_ms")
    if o2:
        lines.append(
            f"| end_to_end, graphs overlapped | {_fmt(o2['p50'])} / {_fmt(o2['p90'])} / "
            f"{_fmt(o2['p99'])} | - | - |"
        )
    d = q.get("versus_fp32") or {}
    lines += [
        "",
        f"int8 against fp32 on the timed frames: plan max |difference| {_fmt(d.get('plan_max_abs_m'), 3)} m, "
        f"tracks {d.get('tracks_int8')} (fp32 {d.get('tracks_fp32')}), median distance from an "
        f"fp32 track to the nearest int8 track {_fmt(d.get('track_nearest_median_m'), 3)} m.",
    ]
    return lines


def chart(report: dict[str, Any], path: Path) -> None:
    """Stacked bar chart of per-module p50 latency, onnxruntime vs torch eager."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.2))
    labels, bottoms = [], []
    series: dict[str, list[float]] = {}
    for backend in ("onnxruntime", "torch"):
        r = report.get(backend) or {}
        mods = r.get("modules_ms") or {}
        if not mods:
            continue
        labels.append(backend)
        for name in mods:
            series.setdefault(name, [])
        for name in series:
            series[name].append(float(mods.get(name, {}).get("p50") or 0.0))
    if not labels:
        plt.close(fig)
        return
    bottoms = [0.0] * len(labels)
    cmap = plt.get_cmap("tab10")
    for i, (name, vals) in enumerate(series.items()):
        vals = vals + [0.0] * (len(labels) - len(vals))
        ax.barh(labels, vals, left=bottoms, color=cmap(i % 10), label=name)
        bottoms = [b + v for b, v in zip(bottoms, vals, strict=True)]
    ax.set_xlabel("p50 latency per frame, ms")
    ax.set_title(
        f"uniad bench: {report['config']} on {report['machine'].get('cpu')}, {report.get('threads')} threads"
    )
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

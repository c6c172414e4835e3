"""metrics.md (the paper's main-table layout plus baselines) and the per-horizon PNG plots."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from uniad.conventions import MAP_CLASSES, STEP_S

_MAP_SHORT = {
    "lane_divider": "Lane",
    "road_boundary": "Boundary",
    "ped_crossing": "Crossing",
    "drivable_area": "Drivable",
}


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def markdown_report(metrics: dict[str, Any]) -> str:
    """The metrics as markdown: the main table (tracking | map | motion | occupancy | planning,
    one row, columns grouped as in the paper), the planning detail and the baselines."""
    t, mp, mo, oc, pl = (metrics[k] for k in ("tracking", "map", "motion", "occupancy", "planning"))
    b = metrics["baselines"]
    meta = metrics.get("meta", {})
    lines = ["# UniAD evaluation", ""]
    if meta:
        model = meta.get("model", {})
        lines += [
            f"Model `{model.get('name', '?')}` {model.get('version', '')} (config "
            f"`{meta.get('config')}`) on `{meta.get('data')}`, split `{meta.get('split')}`: "
            f"{len(meta.get('scenes', []))} scenes, {meta.get('frames')} keyframes, replayed "
            f"through the ONNX runtime ({meta.get('provider') or 'cpu'} provider, "
            f"{meta.get('precision') or 'fp32'}) at {_fmt(meta.get('frames_per_s'), 2)} frames/s.",
            "",
        ]
    header = (
        ["AMOTA↑", "AMOTP↓", "Recall↑", "IDS↓"]
        + [f"IoU-{_MAP_SHORT[c]}↑" for c in MAP_CLASSES]
        + ["minADE↓", "minFDE↓", "MR↓", "EPA↑"]
        + ["IoU-n↑", "IoU-f↑", "VPQ-n↑", "VPQ-f↑"]
        + ["avg L2↓", "avg Col.%↓"]
    )
    row = (
        [_fmt(t.get(k)) for k in ("amota", "amotp", "recall")]
        + [_fmt(t.get("ids"), 0)]
        + [_fmt(mp["iou"].get(c)) for c in MAP_CLASSES]
        + [_fmt(mo.get(k)) for k in ("min_ade", "min_fde", "miss_rate", "epa")]
        + [_fmt(oc.get(k)) for k in ("iou_near", "iou_far", "vpq_near", "vpq_far")]
        + [_fmt(pl["l2"]["avg"], 2), _fmt(pl["collision"]["avg"], 2)]
    )
    lines += [
        "## Main table",
        "",
        "Tracking (devkit) | Map | Motion (vehicles) | Occupancy | Planning",
        "",
        *_table(header, [row]),
        "",
        "## Planning",
        "",
        "L2 (m) and collision rate (%) at t (UniAD's convention); in brackets the ST-P3 "
        "convention (mean over 0.5 s .. t).",
        "",
    ]
    ph = ["planner", "L2 1s", "L2 2s", "L2 3s", "L2 avg", "Col 1s", "Col 2s", "Col 3s", "Col avg"]
    prow = []
    for name, p in (
        ("model (optimized)", pl),
        ("model (raw)", b["planning_raw"]),
        ("constant velocity", b["planning_constant_velocity"]),
    ):
        cells = [name]
        for key, stp3, d in (("l2", "l2_stp3", 2), ("collision", "collision_stp3", 2)):
            for h in ("1s", "2s", "3s", "avg"):
                extra = f" ({_fmt(p[stp3][h], d)})" if stp3 in p else ""
                cells.append(_fmt(p[key][h], d) + extra)
        prow.append(cells)
    lines += [*_table(ph, prow), "", "## Baselines", ""]
    mh = ["motion (vehicles)", "minADE↓", "minFDE↓", "MR↓", "EPA↑", "pedestrian minADE↓", "EPA↑"]
    mrows = []
    for name, m in (
        ("model", mo),
        ("constant velocity (model's tracks)", b["motion_constant_velocity"]),
        ("constant position (model's tracks)", b["motion_constant_position"]),
    ):
        ped = m.get("groups", {}).get("pedestrian", {})
        mrows.append(
            [name]
            + [_fmt(m.get(k)) for k in ("min_ade", "min_fde", "miss_rate", "epa")]
            + [_fmt(ped.get("min_ade")), _fmt(ped.get("epa"))]
        )
    oh = ["occupancy", "IoU-n↑", "IoU-f↑", "VPQ-n↑", "VPQ-f↑"]
    orows = [
        [name] + [_fmt(o.get(k)) for k in ("iou_near", "iou_far", "vpq_near", "vpq_far")]
        for name, o in (
            ("model", oc),
            ("constant velocity (model's boxes)", b["occupancy_constant_velocity"]),
        )
    ]
    lines += [*_table(mh, mrows), "", *_table(oh, orows), ""]
    if t.get("per_class"):
        ch = ["tracking class", "AMOTA↑", "AMOTP↓", "Recall↑", "IDS↓"]
        crows = [
            [c] + [_fmt(v.get(k)) for k in ("amota", "amotp", "recall")] + [_fmt(v.get("ids"), 0)]
            for c, v in t["per_class"].items()
        ]
        lines += ["## Tracking per class", "", *_table(ch, crows), ""]
    lines += ["`-`: undefined (no matched agent or no instance to score); see docs/METRICS.md.", ""]
    return "\n".join(lines)


def write_plots(metrics: dict[str, Any], out_dir: str | os.PathLike[str]) -> list[Path]:
    """PNG plots of the error per horizon: motion ADE per step, planning L2 and collision per
    step, each with its baselines. Returns the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    b = metrics["baselines"]
    written = []

    def plot(name: str, title: str, ylabel: str, series: dict[str, list[Any]]) -> None:
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        for label, ys in series.items():
            vals = [float("nan") if y is None else float(y) for y in ys]
            xs = [STEP_S * (i + 1) for i in range(len(vals))]
            ax.plot(xs, vals, marker="o", label=label)
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path)
        plt.close(fig)
        written.append(path)

    plot(
        "motion_ade_per_step.png",
        "Motion: displacement of the min-ADE mode per step (vehicles)",
        "displacement (m)",
        {
            "model": metrics["motion"]["ade_per_step"],
            "constant velocity": b["motion_constant_velocity"]["ade_per_step"],
            "constant position": b["motion_constant_position"]["ade_per_step"],
        },
    )
    plans = {
        "model (optimized)": metrics["planning"],
        "model (raw)": b["planning_raw"],
        "constant velocity": b["planning_constant_velocity"],
    }
    plot(
        "planning_l2_per_step.png",
        "Planning: L2 at each step",
        "L2 (m)",
        {k: p["l2_per_step"] for k, p in plans.items()},
    )
    plot(
        "planning_collision_per_step.png",
        "Planning: collision rate at each step",
        "collision rate (%)",
        {k: p["collision_per_step"] for k, p in plans.items()},
    )
    return written

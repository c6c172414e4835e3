"""Whether two backends computed the same results, and the fair "best against best" speed-up."""

from __future__ import annotations

from typing import Any

import numpy as np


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

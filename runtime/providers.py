"""onnxruntime execution providers the runtime can run the task graphs on (torch-free).

Two providers, picked by name (``uniad serve|eval|bench --provider``, ``UNIAD_PROVIDER``):

- ``cpu``: onnxruntime's own CPU kernels (``CPUExecutionProvider``).
- ``openvino``: onnxruntime's OpenVINO execution provider on the CPU
  (``OpenVINOExecutionProvider``, in the ``onnxruntime-openvino`` wheel that the project
  installs on x86-64 Linux). Same ONNX files, standard operators; OpenVINO compiles each graph
  when its session opens. Its GridSample, convolution and matmul kernels made the nano graphs
  about 2x faster than the CPU provider on the build machine (docs/BENCHMARKS.md).

``auto`` (the default) is ``openvino`` where onnxruntime offers it, else ``cpu``.

Precision: ``fp32`` everywhere; ``bf16`` only with ``openvino`` (OpenVINO's inference precision
hint: products and much of the element-wise work in bfloat16 on CPUs with AVX-512 BF16 / AMX).
bf16 changes the numbers: on the trained nano every graph in bf16 moves the held-out metrics
about as far as one grey level of image noise does (docs/RUNTIME.md); fp32 matches the CPU
provider to ~1e-5. ``auto`` (the default) runs each graph at the precision its export names
(manifest ``runtime`` ``graph_precision``, e.g. ``{"occ": "bf16", "planner": "bf16"}``: the
graphs measured to run faster in bf16; ``uniad.export.exporter.DEFAULT_BF16_GRAPHS``) where the
provider is ``openvino`` and the CPU has AMX bf16, and fp32 everywhere else
(``graph_precisions``).
"""

from __future__ import annotations

import json
from typing import Any

#: provider name -> onnxruntime execution provider
PROVIDERS = {"cpu": "CPUExecutionProvider", "openvino": "OpenVINOExecutionProvider"}
#: names accepted where a provider is chosen
PROVIDER_CHOICES = ("auto", *PROVIDERS)
PRECISIONS = ("fp32", "bf16", "auto")
#: the precisions one graph can run at
GRAPH_PRECISIONS = ("fp32", "bf16")


class ProviderError(ValueError):
    """An execution provider or precision that cannot be used here; the message says why."""


def add_provider_arguments(parser: Any, defaults: bool = True, note: str = "") -> None:
    """``--provider`` and ``--precision`` on an argparse parser (``uniad serve|eval|bench``).

    ``defaults=False`` leaves both None when not given (``uniad serve``: the environment then
    decides, ``UNIAD_PROVIDER`` / ``UNIAD_PRECISION``); ``note`` is appended to the help.
    """
    parser.add_argument(
        "--provider",
        choices=PROVIDER_CHOICES,
        default="auto" if defaults else None,
        help="onnxruntime execution provider (default auto: openvino where installed, else "
        "cpu)" + note,
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto" if defaults else None,
        help="auto (default): the graphs the export names in bf16 where openvino and AMX bf16 "
        "are here, the rest fp32; fp32; or bf16 (every graph) with openvino",
    )


def available_providers() -> list[str]:
    """The provider names this onnxruntime build offers, in ``PROVIDERS`` order."""
    import onnxruntime as ort

    have = set(ort.get_available_providers())
    return [name for name, ep in PROVIDERS.items() if ep in have]


def resolve_provider(name: str | None) -> str:
    """``auto`` / None -> the default provider; a named one is checked to be available."""
    name = (name or "auto").strip().lower()
    if name not in PROVIDER_CHOICES:
        raise ProviderError(
            f"unknown execution provider {name!r}; choose one of {', '.join(PROVIDER_CHOICES)}"
        )
    have = available_providers()
    if name == "auto":
        return "openvino" if "openvino" in have else "cpu"
    if name not in have:
        raise ProviderError(
            f"execution provider {name!r} ({PROVIDERS[name]}) is not in this onnxruntime "
            f"build (it offers {', '.join(have) or 'none'}); install the onnxruntime-openvino "
            "wheel (x86-64) in place of onnxruntime, or use --provider cpu"
        )
    return name


def default_provider(manifest: dict[str, Any], name: str | None) -> str:
    """The provider for one export: ``resolve_provider(name)``, except that ``auto`` keeps two
    kinds of export on the CPU provider: int8 ones (``uniad.export.quantize``), made for its int8
    kernels (OpenVINO ran the nano int8 graphs no faster than fp32 and with other rounding),
    and ``--simplify`` ones, which OpenVINO cannot run (below)."""
    auto = (name or "auto").strip().lower() == "auto"
    if auto and (manifest.get("precision") or {}).get("name") == "int8":
        return "cpu"
    if manifest.get("simplified"):
        if auto:
            return "cpu"
        if resolve_provider(name) == "openvino":
            raise ProviderError(
                "this export was simplified (uniad export --simplify), and onnxruntime-openvino "
                "1.24 fails on such graphs (an OpenVINO subgraph's 'output names mismatch' "
                "without constant folding, wrong occupancy with it); use --provider cpu, or "
                "export without --simplify for openvino"
            )
    return resolve_provider(name)


def disabled_optimizers(manifest: dict[str, Any]) -> list[str]:
    """onnxruntime graph optimizers to leave out for an export.

    onnxruntime 1.24 (the onnxruntime-openvino build) constant-folds the pads of the OccFormer
    downscale ``Pad`` nodes to zeros in graphs that onnxscript's optimizer already processed
    (``uniad export --simplify``): its occupancy logits then differed by 1.2 from the same graph
    unoptimised (1.32 got it right). onnxscript has folded the constants of such a graph
    already, so onnxruntime's ConstantFolding is skipped for it.
    """
    return ["ConstantFolding"] if manifest.get("simplified") else []


def check_precision(provider: str, precision: str | None) -> str:
    """The precision, lower-cased (None: ``auto``), if ``provider`` supports it."""
    p = (precision or "auto").strip().lower()
    if p not in PRECISIONS:
        raise ProviderError(f"unknown precision {precision!r}; choose one of {PRECISIONS}")
    if p == "auto":
        return p
    if p == "bf16" and provider != "openvino":
        raise ProviderError(
            f"precision bf16 needs the openvino provider (got {provider!r}); onnxruntime's CPU "
            "provider runs these graphs in fp32 only"
        )
    return p


def cpu_has_amx_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether the CPU advertises AMX bf16 tiles (``amx_bf16`` in /proc/cpuinfo; False where
    the file cannot be read, e.g. off Linux)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            return any(
                "amx_bf16" in line.split() for line in f if line.startswith(("flags", "Features"))
            )
    except OSError:
        return False


def graph_precisions(
    manifest: dict[str, Any],
    provider: str,
    precision: str,
    graphs: list[str] | tuple[str, ...],
    amx_bf16: bool | None = None,
) -> dict[str, str]:
    """Each graph's precision ("fp32" / "bf16") for ``precision`` ("fp32", "bf16", "auto").

    ``auto``: the manifest's ``runtime.graph_precision`` for the graphs it names, fp32 for the
    rest, and fp32 for all unless ``provider`` is openvino on a CPU with AMX bf16 (``amx_bf16``;
    None: read /proc/cpuinfo): the bf16 graphs were chosen by measuring on such a CPU.
    """
    p = check_precision(provider, precision)
    if p != "auto":
        return dict.fromkeys(graphs, p)
    named = (manifest.get("runtime") or {}).get("graph_precision") or {}
    if not isinstance(named, dict):
        raise ProviderError(
            f"manifest runtime.graph_precision must map graph names to {GRAPH_PRECISIONS}, got "
            f"{named!r}; re-export or fix the manifest"
        )
    bad = {g: v for g, v in named.items() if g not in graphs or v not in GRAPH_PRECISIONS}
    if bad:
        raise ProviderError(
            f"manifest runtime.graph_precision has {bad}: graphs are {list(graphs)}, "
            f"precisions {GRAPH_PRECISIONS}"
        )
    if amx_bf16 is None:
        amx_bf16 = cpu_has_amx_bf16()
    use = provider == "openvino" and amx_bf16
    return {g: (named.get(g, "fp32") if use else "fp32") for g in graphs}


def describe_graph_precision(graph_precision: dict[str, str] | None) -> str:
    """``{"occ": "bf16", ...}`` (``graph_precisions``) as words for logs and reports: "occ,
    planner in bf16, the other graphs fp32", "every graph fp32" or "every graph bf16"."""
    gp = graph_precision or {}
    bf = [g for g, p in gp.items() if p == "bf16"]
    if not bf:
        return "every graph fp32"
    if len(bf) == len(gp):
        return "every graph bf16"
    return f"{', '.join(bf)} in bf16, the other graphs fp32"


def session_providers(provider: str, threads: int | None, precision: str = "fp32") -> list[Any]:
    """The ``providers`` argument of ``onnxruntime.InferenceSession`` for one graph.

    ``threads``: the graph's intra-op threads (None: the provider's default, all cores). The
    CPU provider stays last, so a node OpenVINO cannot run falls back to it.
    """
    if provider == "cpu":
        return ["CPUExecutionProvider"]
    if provider != "openvino":
        raise ProviderError(f"unknown execution provider {provider!r}")
    opts: dict[str, str] = {"device_type": "CPU"}
    if threads is not None:
        opts["num_of_threads"] = str(int(threads))
    if check_precision(provider, precision) == "bf16":
        opts["load_config"] = json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "bf16"}})
    else:
        opts["precision"] = "FP32"
    return [(PROVIDERS["openvino"], opts), "CPUExecutionProvider"]

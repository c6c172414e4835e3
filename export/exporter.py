"""Per-task ONNX export: one standard-operator ONNX file per graph of ``uniad.graph_spec.GRAPHS``.

``export_model(model, cfg, out_dir)`` wraps the model's task graphs (``uniad.model.graphs``), exports
each with ``torch.onnx.export`` under the graph contract's input / output names, and checks
every file: ``onnx.checker`` (full check with shape inference), only operators of the standard
``ai.onnx`` domain (no custom ops), the graph's I/O names, shapes and dtypes equal to
``uniad.graph_spec``. It writes ONNX ``metadata_props`` into each file and ``manifest.json``
(``export/manifest.py``) beside them.

Exporter choice: the legacy TorchScript exporter (``dynamo=False``) is tried first because it
gives compact graphs with constant folding; when it fails on a graph, the ``torch.export``
based exporter (``dynamo=True``) is used for that graph and the manifest records which one
ran. Inputs that a graph does not use (the legacy exporter drops them) are put back as graph
inputs so every file takes exactly the inputs of the contract.
"""

from __future__ import annotations

import logging
import os
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import onnx
import torch
from onnx import TensorProto, helper
from tqdm import tqdm

from uniad.export.manifest import build_manifest, write_manifest
from uniad.graph_spec import GRAPHS, graph_specs

log = logging.getLogger(__name__)

#: Domains whose operators a file may use: the default ONNX domain only.
STANDARD_DOMAINS = ("", "ai.onnx")
_DTYPES = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64}


class ExportError(RuntimeError):
    """A graph that could not be exported or did not pass the checks (names the graph)."""


def _export_one(
    module: torch.nn.Module,
    args: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_names: list[str],
    opset: int,
) -> str:
    """Export ``module(*args)`` to ``path``; returns which exporter succeeded."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # deprecation notice of the legacy exporter, tracer
            torch.onnx.export(
                module,
                args,
                str(path),
                input_names=input_names,
                output_names=output_names,
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )
        return "torch.onnx (dynamo=False)"
    except Exception as legacy_error:  # noqa: BLE001 - fall back to the other exporter
        log.warning(
            "legacy ONNX export of %s failed (%s); trying dynamo=True", path.stem, legacy_error
        )
        try:
            prog = torch.onnx.export(
                module,
                args,
                input_names=input_names,
                output_names=output_names,
                opset_version=opset,
                dynamo=True,
                optimize=True,
            )
            prog.save(str(path))
        except Exception as e:  # noqa: BLE001
            raise ExportError(
                f"graph {path.stem!r}: both ONNX exporters failed; legacy: {legacy_error!r}; "
                f"dynamo: {e!r}"
            ) from e
        return "torch.onnx (dynamo=True)"


def non_standard_ops(model: onnx.ModelProto) -> list[str]:
    """``domain::op`` of every node (also inside subgraphs and functions) outside ai.onnx."""
    bad: list[str] = []

    def visit(graph: onnx.GraphProto) -> None:
        for node in graph.node:
            if node.domain not in STANDARD_DOMAINS:
                bad.append(f"{node.domain}::{node.op_type}")
            for attr in node.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    visit(attr.g)
                for g in attr.graphs:
                    visit(g)

    visit(model.graph)
    for f in model.functions:
        for node in f.node:
            if node.domain not in STANDARD_DOMAINS and node.domain != f.domain:
                bad.append(f"{node.domain}::{node.op_type}")
        if f.domain not in STANDARD_DOMAINS:
            bad.append(f"{f.domain}::{f.name} (local function)")
    return sorted(set(bad))


def _value_shape(v: onnx.ValueInfoProto) -> tuple[tuple[int | str, ...], int]:
    t = v.type.tensor_type
    dims = tuple(d.dim_value if d.HasField("dim_value") else d.dim_param for d in t.shape.dim)
    return dims, t.elem_type


def conform_io(
    model: onnx.ModelProto, spec: dict[str, list[tuple[str, tuple[int, ...], str]]]
) -> None:
    """Make the graph's inputs exactly the contract's (in order, re-adding unused ones) and
    check inputs and outputs against it; raises :class:`ExportError` on a mismatch."""
    g = model.graph
    name = g.name
    present = {i.name: i for i in g.input}
    inits = {i.name for i in g.initializer}
    new_inputs = []
    for n, shape, dtype in spec["inputs"]:
        if n in present:
            new_inputs.append(present[n])
        else:  # unused by the computation: keep it in the interface
            new_inputs.append(helper.make_tensor_value_info(n, _DTYPES[dtype], list(shape)))
    extra = [i.name for i in g.input if i.name not in {n for n, _, _ in spec["inputs"]} | inits]
    if extra:
        raise ExportError(f"graph {name!r} has inputs {extra} that the contract does not list")
    del g.input[:]
    g.input.extend(new_inputs)
    # The tracer leaves some dims symbolic (e.g. behind Where); the contract fixes them all.
    for values, kind in ((g.input, "inputs"), (g.output, "outputs")):
        for v, (_, shape, _) in zip(values, spec[kind], strict=False):
            _pin_shape(v, shape)
    for kind, values in (("inputs", list(g.input)), ("outputs", list(g.output))):
        got = [(v.name, *_value_shape(v)) for v in values]
        want = [(n, tuple(s), _DTYPES[d]) for n, s, d in spec[kind]]
        if got != want:
            raise ExportError(
                f"graph {name!r} {kind} {got} differ from uniad/graph_spec.py {want} "
                "(names, static shapes, dtypes); fix model/graphs.py"
            )


def _pin_shape(v: onnx.ValueInfoProto, shape: tuple[int, ...]) -> None:
    """Replace symbolic dims of ``v`` by the contract's static ``shape`` (static dims stay)."""
    t = v.type.tensor_type
    if len(t.shape.dim) != len(shape):
        return  # rank mismatch: reported by the comparison below
    for d, want in zip(t.shape.dim, shape, strict=True):
        if not d.HasField("dim_value"):
            d.Clear()
            d.dim_value = int(want)


def set_metadata(model: onnx.ModelProto, props: dict[str, str]) -> None:
    """Replace the file's ``metadata_props`` with ``props``."""
    del model.metadata_props[:]
    for k, v in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, str(v)


def _simplify(model: onnx.ModelProto) -> onnx.ModelProto:
    """Constant folding, dead-code elimination and common rewrites (onnxscript's optimizer)."""
    import onnxscript.optimizer

    return onnxscript.optimizer.optimize(model)


def export_model(
    model: torch.nn.Module,
    cfg: Any,
    out_dir: str | Path,
    *,
    opset: int = 17,
    simplify: bool = False,
    training: dict[str, Any] | None = None,
    source: dict[str, Any] | None = None,
    progress: bool = True,
    bf16_graphs: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Export every task graph of ``model`` (a ``uniad.model.uniad`` model, ``cfg`` its UniADConfig)
    to ``out_dir/<graph>.onnx`` and write ``out_dir/manifest.json``; returns the manifest.

    ``bf16_graphs``: the graphs the runtime's precision ``auto`` runs in bf16 (manifest
    ``runtime.graph_precision``; None: ``default_bf16_graphs(cfg.name)``, () for none).

    ``opset`` must be >= 17 (LayerNormalization, GridSample). ``simplify`` runs onnxscript's
    optimizer on each graph after export. Raises :class:`ExportError` naming the failing graph.
    """
    from uniad.model.graphs import build_graphs, example_inputs

    if opset < 17:
        raise ExportError(f"opset {opset} is too old; GridSample and LayerNormalization need >= 17")
    bf16 = check_bf16_graphs(default_bf16_graphs(cfg.name) if bf16_graphs is None else bf16_graphs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_dict = cfg.to_dict()
    specs = graph_specs(cfg_dict)
    model.eval()
    modules = build_graphs(model)
    missing = [g for g in GRAPHS if g not in modules]
    if missing:
        raise ExportError(f"model/graphs.py build_graphs() lacks graphs {missing}")
    files: dict[str, str] = {}
    exporters: dict[str, str] = {}
    bar = tqdm(GRAPHS, desc="export", unit="graph", disable=not progress)
    for name in bar:
        bar.set_postfix_str(name)
        module = modules[name].eval()
        args = tuple(example_inputs(cfg, name))
        spec = specs[name]
        path = out / f"{name}.onnx"
        with torch.inference_mode(False), torch.no_grad():
            exporters[name] = _export_one(
                module,
                args,
                path,
                [n for n, _, _ in spec["inputs"]],
                [n for n, _, _ in spec["outputs"]],
                opset,
            )
        proto = onnx.load(str(path))
        if simplify:
            proto = _simplify(proto)
        proto.graph.name = name
        conform_io(proto, spec)
        bad = non_standard_ops(proto)
        if bad:
            raise ExportError(
                f"graph {name!r} uses non-standard operators {bad}; only ai.onnx is allowed"
            )
        set_metadata(
            proto,
            {
                "uniad_model": f"uniad-{cfg_dict['name']}",
                "uniad_config": cfg_dict["name"],
                "uniad_graph": name,
                "uniad_exporter": exporters[name],
            },
        )
        _save_checked(proto, path)
        files[name] = path.name
    kinds = sorted(set(exporters.values()))
    manifest = build_manifest(
        out,
        cfg_dict,
        files,
        training=training,
        source=source,
        opset=opset,
        exporter=kinds[0]
        if len(kinds) == 1
        else ", ".join(f"{g}: {e}" for g, e in exporters.items()),
        extra={
            "torch_version": torch.__version__,
            "onnx_version": onnx.__version__,
            "simplified": bool(simplify),
        },  # fmt: skip
    )
    manifest["runtime"]["overlap_split_threads"] = overlap_split_threads(cfg)
    if bf16:
        manifest["runtime"]["graph_precision"] = dict.fromkeys(bf16, "bf16")
    write_manifest(out, manifest)
    return manifest


#: The graphs each config's export names for bf16 (``runtime.graph_precision``), which the
#: runtime's default precision ``auto`` runs in bf16 on OpenVINO with AMX bf16 (fp32 elsewhere).
#: Measured on the Intel Xeon build machine (AMX bf16; docs/RUNTIME.md, docs/BENCHMARKS.md): on the
#: trained nano every graph in bf16 moves the held-out metrics about as far as one grey level of
#: image noise does (motion minADE 0.846 in bf16, 0.811-0.856 with noise, 0.792 in fp32), so a
#: graph is named where bf16 is faster: nano's occ and planner (its other graphs are bound by
#: per-operator overhead and no faster), every graph of tiny and base (tiny 1075 -> 585 ms a
#: frame, base 25.0 -> 15.2 s).
DEFAULT_BF16_GRAPHS: dict[str, tuple[str, ...]] = {
    "nano": ("occ", "planner"),
    "tiny": GRAPHS,
    "base": GRAPHS,
}


def default_bf16_graphs(config_name: str) -> tuple[str, ...]:
    """The graphs an export of config ``config_name`` names for bf16 (none for other configs)."""
    return DEFAULT_BF16_GRAPHS.get(config_name, ())


def parse_bf16_graphs(text: str | None) -> tuple[str, ...] | None:
    """A ``--bf16-graphs`` value: None (not given: the config's default), "none" or "" (no
    graph) or comma-separated graph names (checked)."""
    if text is None:
        return None
    names = [g.strip() for g in text.split(",") if g.strip()]
    return () if names in ([], ["none"]) else check_bf16_graphs(names)


def check_bf16_graphs(graphs: Sequence[str]) -> tuple[str, ...]:
    """``graphs`` in ``GRAPHS`` order; raises :class:`ExportError` naming an unknown one."""
    unknown = sorted(set(graphs) - set(GRAPHS))
    if unknown:
        raise ExportError(f"bf16 graphs {unknown} are not graphs of the model; graphs: {GRAPHS}")
    return tuple(g for g in GRAPHS if g in set(graphs))


#: Below this many GFLOPs per frame a graph is bound by per-operator overhead, not arithmetic:
#: two such graphs side by side run faster on one thread each than on all threads each.
#: Measured on the build machine at 2 threads (docs/BENCHMARKS.md): nano's track + map (0.23 +
#: 0.34 GFLOPs) 11.1 ms at one thread each, 15.7 ms at two each; tiny's (21 + 33 GFLOPs) made
#: the overlapped frame 13 % slower at one thread each (1935 vs 1711 ms sequential).
OVERHEAD_BOUND_GFLOPS = 1.0


def overlap_split_threads(cfg: Any) -> bool:
    """Whether the runtime should split its threads between graphs that run side by side
    (``uniad.runtime.backend.overlap_threads``): when each of them is overhead-bound."""
    from uniad.model.flops import model_info

    mods = model_info(cfg)["modules"]
    return all(mods[m]["gflops"] < OVERHEAD_BOUND_GFLOPS for m in ("track", "map", "planner"))


def _save_checked(proto: onnx.ModelProto, path: Path) -> None:
    """Save, then ``onnx.checker.check_model`` (full check) on the saved file."""
    tmp = Path(tempfile.mkstemp(suffix=".onnx", dir=path.parent)[1])
    try:
        onnx.save(proto, str(tmp))
        try:
            onnx.checker.check_model(str(tmp), full_check=True)
        except onnx.checker.ValidationError as e:
            raise ExportError(f"graph {path.stem!r} fails onnx.checker: {e}") from e
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the files are served by other users too
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)

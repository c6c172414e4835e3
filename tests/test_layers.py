"""Imports run one way: every import of the product (module level and inside functions alike),
read with ``ast``, goes from a package to itself or to a lower layer, and no set of modules
imports itself in a circle.

Layers (docs/DESIGN.md "Layers"), lowest first; a package may import its own layer's modules
only where the table says so::

    0  uniad (the core: conventions, geometry, dataset, wire, frame, render, ...)
    1  uniad.world, uniad.runtime, uniad.model      (each only the core)
    2  uniad.export (model, runtime, world), uniad.service, uniad.clients, uniad.metrics (runtime)
    3  uniad.bench
    4  uniad.cli (the entry point; it names the packages' ``cli`` modules as strings)
"""

from __future__ import annotations

import ast
import re
import tomllib
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAPPING = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]

#: package -> the packages it may import (besides itself and the core, which all may import)
ALLOWED: dict[str, set[str]] = {
    "uniad": set(),
    "uniad.world": set(),
    "uniad.runtime": set(),
    "uniad.model": set(),
    "uniad.export": {"uniad.model", "uniad.runtime", "uniad.world"},
    "uniad.service": {"uniad.runtime"},
    "uniad.clients": {"uniad.runtime"},
    "uniad.metrics": {"uniad.runtime"},
    "uniad.bench": {
        "uniad.world",
        "uniad.runtime",
        "uniad.model",
        "uniad.export",
        "uniad.service",
        "uniad.clients",
        "uniad.metrics",
    },  # fmt: skip
    "uniad.cli": set(),
}
#: the torch-free packages: not even inside a function do they import torch (or the model)
TORCH_FREE = {"uniad", "uniad.world", "uniad.runtime", "uniad.service", "uniad.clients"}


def _modules() -> dict[str, Path]:
    """Installed module name -> source file, from pyproject's package-dir mapping."""
    out = {}
    for pkg, folder in MAPPING.items():
        base = ROOT / folder
        for path in base.rglob("*.py"):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


MODULES = _modules()


def _package(module: str) -> str:
    """The mapped package a module belongs to (``uniad`` for the core)."""
    best = "uniad"
    for pkg in MAPPING:
        if (module == pkg or module.startswith(pkg + ".")) and len(pkg) > len(best):
            best = pkg
    return best


def _imports(module: str, path: Path) -> list[tuple[int, str]]:
    """(line, imported module) of every import statement in a file, at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    pkg_parts = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            for a in node.names:  # ``from pkg import module``
                if f"{name}.{a.name}" in MODULES:
                    found.append((node.lineno, f"{name}.{a.name}"))
    return found


def test_the_mapping_covers_every_product_folder() -> None:
    folders = {Path(f).parts[0] for f in MAPPING.values()}
    assert {"uniad", "cli", "world", "model", "export", "runtime", "service", "clients"} <= folders
    assert {"metrics", "bench"} <= folders
    assert not (ROOT / "scripts").exists(), "release tools are CLI subcommands; probes in tools/"
    assert len(MODULES) > 80


def test_no_import_runs_up_or_sideways() -> None:
    bad = []
    for module, path in sorted(MODULES.items()):
        src = _package(module)
        for line, name in _imports(module, path):
            top = name.split(".")[0]
            if top in ("torch", "torchvision") and src in TORCH_FREE:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name} (torch-free package)")
            if top != "uniad":
                if top in {Path(f).parts[0] for f in MAPPING.values()} - {"uniad"}:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {name} (not in uniad.)")
                continue
            dst = _package(name)
            if dst in (src, "uniad") or dst in ALLOWED[src]:
                continue
            bad.append(f"{path.relative_to(ROOT)}:{line}: {src} imports {name} ({dst})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_the_cli_names_only_the_packages_cli_modules() -> None:
    text = MODULES["uniad.cli"].read_text()
    named = re.findall(r'"(uniad\.[a-z_.]+)"', text)
    assert named and all(n.endswith(".cli") and n in MODULES for n in named), named


def test_no_import_circle_between_modules() -> None:
    graph: dict[str, set[str]] = defaultdict(set)
    for module, path in MODULES.items():
        for _, name in _imports(module, path):
            while name and name not in MODULES:  # ``from a.b import C`` names module a.b
                name = name.rpartition(".")[0]
            if name and name != module:
                graph[module].add(name)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(MODULES):
        if v not in index:
            visit(v)
    assert not cycles, f"modules that import each other in a circle: {cycles}"


def test_no_sys_path_edits_outside_tests() -> None:
    hits = [
        f"{p.relative_to(ROOT)}"
        for p in ROOT.rglob("*.py")
        if not {".venv", "tests", ".git", "build"} & set(p.relative_to(ROOT).parts)
        and "sys.path" in p.read_text()
    ]
    assert not hits, f"sys.path edited in {hits}"

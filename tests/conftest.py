"""Shared pytest fixtures: each ``tests/fixtures/*.py`` module contributes fixtures by area."""

import importlib.util
import os
import pathlib
import sys

_FIXTURES = pathlib.Path(__file__).parent / "fixtures"
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

for _path in sorted(_FIXTURES.glob("*.py")):
    if _path.name.startswith("_"):
        continue
    _spec = importlib.util.spec_from_file_location(f"_uniad_fixtures_{_path.stem}", _path)
    _mod = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_mod)
    for _name in dir(_mod):
        _obj = getattr(_mod, _name)
        if (
            hasattr(_obj, "_pytestfixturefunction")
            or type(_obj).__name__ == "FixtureFunctionDefinition"
        ):
            globals()[_name] = _obj


#: The test files that take longest (measured with ``--durations``), run first: pytest-xdist
#: (``make test``: ``--dist loadfile --no-loadscope-reorder``) hands files to its workers in
#: collection order, so the longest start early and no worker waits alone at the end on one.
LONGEST_FIRST = (
    "tests/export/test_configs.py",
    "tests/service/test_cluster.py",
    "tests/model/test_train.py",
    "tests/bench/test_bench_smoke.py",
    "tests/runtime/test_runtime_manifest.py",
    "tests/export/test_exporter.py",
    "tests/service/test_hostile_load.py",
    "tests/export/test_official_convert.py",
    "tests/export/test_parity.py",
    "tests/service/test_zenoh.py",
    "tests/bench/test_bench_cluster.py",
)


def pytest_configure(config) -> None:
    # Several xdist workers share the cores: one OpenMP / BLAS thread each (torch, numpy's
    # BLAS), else each worker's spinning thread pools take the cores from the others (measured
    # on 2 cores, 2 workers: the suite took 773 s with the default threads, 484 s with one).
    # The workers inherit this environment; a value the user set is kept.
    if getattr(config.option, "numprocesses", None) and not os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_collection_modifyitems(config, items) -> None:
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}
    root = pathlib.Path(str(config.rootpath))

    def key(item) -> int:
        rel = pathlib.Path(str(item.path)).relative_to(root).as_posix()
        return rank.get(rel, len(LONGEST_FIRST))

    items.sort(key=key)  # stable: the order inside a file and among the others is kept

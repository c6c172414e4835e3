"""Shared pytest fixtures: each ``tests/fixtures/*.py`` module contributes fixtures by area."""

import importlib.util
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

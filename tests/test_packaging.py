"""``pip install .`` installs one top-level package, ``uniad``, with every package folder in it."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _package_folders() -> dict[str, Path]:
    """Installed package name -> folder, for every folder with an ``__init__.py``."""
    out = {}
    for pkg, folder in SETUPTOOLS["package-dir"].items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base)
            out[".".join([pkg, *rel.parts])] = init.parent
    return out


def test_every_package_folder_is_listed_for_setuptools() -> None:
    listed = set(SETUPTOOLS["packages"])
    found = set(_package_folders())
    assert found - listed == set(), (
        f"add to pyproject's [tool.setuptools] packages: {found - listed}"
    )
    assert listed - found == set(), f"listed but not a package folder: {listed - found}"


def test_the_wheel_has_one_top_level_package(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for folder in set(SETUPTOOLS["package-dir"].values()):
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         str(src), "-w", str(tmp_path / "wheel")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = (tmp_path / "wheel").glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"uniad"}, tops
    for pkg in _package_folders():
        assert pkg.replace(".", "/") + "/__init__.py" in names, f"the wheel lacks {pkg}"
    assert "uniad/data/nuscenes_rig.json" in names  # package data
    assert "uniad/service/static/viewer.html" in names
